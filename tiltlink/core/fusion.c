/* Gyro fusion (docs/design.md §8, kernel.h tl_fusion). */
#include "tilt.h"

/* The specific force low-passed in the gyro-propagated frame: n first-order stages kept as body-frame
 * vectors, each rotated by the bias-corrected gyro every sample; "up" is the last stage normalised.
 * The gyro bias is learnt at rest (a rest test) and in motion below a rate. tests/reference/gyro_fusion.py
 * is the reference, step by step. */

void tl_fusion_reset(tl_fusion *f) {
    f->started = 0;
    f->t_last_s = NAN;
    for (int i = 0; i < 3; i++) {
        f->bias_rad_s[i] = f->settings.initial_bias_rad_s[i];
        f->gyro_lp[i] = f->accel_lp[i] = 0.0;
        for (int k = 0; k < 4; k++) f->rest_pre[k][i] = 0.0;
        f->up[i] = f->rate_rad_s[i] = NAN;
    }
    f->rest_s = 0.0;
    f->rest_n = 0;
    f->check_s = 0.0;
    for (int i = 0; i < 3; i++) f->bias_back[0][i] = f->bias_back[1][i] = f->bias_rad_s[i];
    f->t_start_s = NAN;
    f->accel_s = 0.0;
    f->converged = 0;
    f->t_saturated_s = -INFINITY;
    f->t_accel_s = NAN;
    f->at_rest = 0;
    f->reason = TL_NOT_CONVERGED;
}

static inline int fusion_stages(const tl_fusion *f) {
    int n = f->settings.stages;
    return n < 1 ? 1 : (n > 8 ? 8 : n);
}

/** @brief The gravity direction: the last stage normalised (NaN before the start or at zero length). */
static void fusion_up(const tl_fusion *f, double *up) {
    const double *v = f->stage[fusion_stages(f) - 1];
    double n = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    for (int i = 0; i < 3; i++) up[i] = (f->started && n > 0) ? v[i] / n : NAN;
}

/** @brief The output: the gravity direction turned on by the bias-corrected rate over delay_s (Rodrigues). */
static void fusion_output(tl_fusion *f) {
    fusion_up(f, f->up);
    const double *o = f->rate_rad_s;
    double rate = sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]), angle = rate * f->settings.delay_s;
    if (!(angle > 0.0)) return;
    double kx = o[0] / rate, ky = o[1] / rate, kz = o[2] / rate, c = cos(angle), sn = sin(angle), *u = f->up;
    double cx = ky * u[2] - kz * u[1], cy = kz * u[0] - kx * u[2], cz = kx * u[1] - ky * u[0];
    double kd = (1.0 - c) * (kx * u[0] + ky * u[1] + kz * u[2]);
    double x = u[0] * c - sn * cx + kd * kx, y = u[1] * c - sn * cy + kd * ky, z = u[2] * c - sn * cz + kd * kz;
    u[0] = x, u[1] = y, u[2] = z;
}

/** @brief The validity after a sample: gyro saturated, not converged, accelerometer untrusted too long. */
static int fusion_reason(tl_fusion *f, double t, const double *w) {
    const tl_fusion_settings *s = &f->settings;
    if (fmax(fmax(fabs(w[0]), fabs(w[1])), fabs(w[2])) >= s->gyro_range_rad_s) f->t_saturated_s = t;
    if (t - f->t_saturated_s < s->settle_s) return TL_GYRO_SATURATED;
    if (!f->converged && f->accel_s >= s->settle_s) f->converged = 1;
    if (!f->converged) return TL_NOT_CONVERGED;
    if (t - f->t_accel_s > s->gyro_hold_s) return TL_ACCEL_UNTRUSTED;
    return TL_VALID;
}

static inline double square_distance3(const double *a, const double *b) {
    double d0 = a[0] - b[0], d1 = a[1] - b[1], d2 = a[2] - b[2];
    return d0 * d0 + d1 * d1 + d2 * d2;
}

/** @brief The rest test (first-order low-passes of the rate and the specific force, after a vibration
 * pre-filter of two stages of rest_filter_tau_s / 10), the bias at rest, and the first rest seeds the stages. */
static void fusion_rest(tl_fusion *f, double dt, const double *a, const double *w, int accel_ok) {
    const tl_fusion_settings *s = &f->settings;
    double kr = fmin(1.0, dt / s->rest_filter_tau_s), kp = fmin(1.0, dt / (0.1 * s->rest_filter_tau_s));
    double *g1 = f->rest_pre[0], *g2 = f->rest_pre[1], *a1 = f->rest_pre[2], *a2 = f->rest_pre[3], *b = f->bias_rad_s;
    for (int j = 0; j < 3; j++) {
        g1[j] += kp * (w[j] - g1[j]);
        g2[j] += kp * (g1[j] - g2[j]);
        a1[j] += kp * (a[j] - a1[j]);
        a2[j] += kp * (a1[j] - a2[j]);
        f->gyro_lp[j] += kr * (g2[j] - f->gyro_lp[j]);
        f->accel_lp[j] += kr * (a2[j] - f->accel_lp[j]);
    }
    double limit_gyro = s->rest_gyro_rad_s * s->rest_gyro_rad_s, limit_accel = s->rest_accel_g * s->rest_accel_g;
    int still = square_distance3(f->gyro_lp, b) < limit_gyro && square_distance3(g2, f->gyro_lp) < limit_gyro &&
                square_distance3(a2, f->accel_lp) < limit_accel;
    f->rest_s = still ? f->rest_s + dt : 0.0;
    int was_at_rest = f->at_rest;
    f->at_rest = f->rest_s >= s->rest_min_s;
    f->rest_n = f->at_rest ? f->rest_n + 1 : 0;
    if (was_at_rest && !f->at_rest) /* the rest test passes for a while into a motion: take that back */
        for (int j = 0; j < 3; j++) b[j] = f->bias_back[0][j];
    if (f->at_rest) { /* a running mean, then a low-pass of time constant bias_tau_rest_s */
        if (!was_at_rest) {
            f->check_s = 0.0;
            for (int j = 0; j < 3; j++) f->bias_back[0][j] = f->bias_back[1][j] = b[j];
        }
        double kb = fmax(fmin(1.0, dt / s->bias_tau_rest_s), 1.0 / (double)f->rest_n);
        for (int j = 0; j < 3; j++) b[j] += kb * (w[j] - b[j]);
        f->check_s += dt;
        if (f->check_s >= 0.5 * s->rest_filter_tau_s) { /* a check: keep the bias of one and two checks ago */
            f->check_s = 0.0;
            for (int j = 0; j < 3; j++) f->bias_back[0][j] = f->bias_back[1][j], f->bias_back[1][j] = b[j];
        }
        if (!f->converged && accel_ok) { /* the first rest: every stage from the rest test's low-pass */
            for (int k = 0; k < fusion_stages(f); k++)
                for (int i = 0; i < 3; i++) f->stage[k][i] = f->accel_lp[i];
            f->converged = 1;
        }
    }
}

/** @brief Every stage turned by -|omega| dt about omega (Rodrigues, exact for a constant rate). */
static void fusion_propagate(tl_fusion *f, const double *omega, double rate, double dt) {
    double angle = rate * dt;
    if (!(angle > 0.0)) return;
    double kx = omega[0] / rate, ky = omega[1] / rate, kz = omega[2] / rate, c = cos(angle), sn = sin(angle);
    for (int k = 0; k < fusion_stages(f); k++) {
        double *v = f->stage[k];
        double cx = ky * v[2] - kz * v[1], cy = kz * v[0] - kx * v[2], cz = kx * v[1] - ky * v[0];
        double kd = (1.0 - c) * (kx * v[0] + ky * v[1] + kz * v[2]);
        double x = v[0] * c - sn * cx + kd * kx, y = v[1] * c - sn * cy + kd * ky, z = v[2] * c - sn * cz + kd * kz;
        v[0] = x, v[1] = y, v[2] = z;
    }
}

/** @brief The accelerometer through the cascade (the same weight every sample), and the bias in motion. */
static void fusion_correct(tl_fusion *f, double dt, const double *a, double rate) {
    const tl_fusion_settings *s = &f->settings;
    double before[3], after[3], *b = f->bias_rad_s;
    fusion_up(f, before);
    double k = fmin(1.0, dt * (double)fusion_stages(f) / (f->at_rest ? s->tau_rest_s : s->tau_s));
    const double *x = a;
    for (int n = 0; n < fusion_stages(f); n++) {
        double *v = f->stage[n];
        for (int i = 0; i < 3; i++) v[i] += k * (x[i] - v[i]);
        x = v;
    }
    if (s->bias_tau_motion_s > 0 && f->converged && !f->at_rest && rate < s->bias_motion_max_rate_rad_s) {
        fusion_up(f, after); /* the correction's rotation over this step, into the bias */
        double kb = 1.0 / s->bias_tau_motion_s;
        b[0] += kb * (before[1] * after[2] - before[2] * after[1]);
        b[1] += kb * (before[2] * after[0] - before[0] * after[2]);
        b[2] += kb * (before[0] * after[1] - before[1] * after[0]);
    }
}

int tl_fusion_step(tl_fusion *f, double t, const double *a, const double *w, int trusted) {
    /* One sample at t (s): a specific force (g) and w the measured rate (rad/s), both in the tilt frame;
     * trusted: the caller's say on the accelerometer (not clipped). Sets up, rate_rad_s and reason. */
    const tl_fusion_settings *s = &f->settings;
    double *b = f->bias_rad_s;
    if (!(isfinite(t) && finite3(a) && finite3(w))) {
        fusion_up(f, f->up);
        f->rate_rad_s[0] = f->rate_rad_s[1] = f->rate_rad_s[2] = NAN;
        return f->reason = TL_NONFINITE;
    }
    int accel_ok = trusted && fmax(fmax(fabs(a[0]), fabs(a[1])), fabs(a[2])) < s->accel_range_g;
    for (int i = 0; i < 3; i++) f->rate_rad_s[i] = w[i] - b[i];
    if (!f->started) { /* the first usable sample sets every stage */
        if (!accel_ok) {
            fusion_up(f, f->up);
            return f->reason = TL_NOT_CONVERGED;
        }
        for (int k = 0; k < fusion_stages(f); k++)
            for (int i = 0; i < 3; i++) f->stage[k][i] = a[i];
        for (int i = 0; i < 3; i++) {
            f->gyro_lp[i] = f->rest_pre[0][i] = f->rest_pre[1][i] = w[i];
            f->accel_lp[i] = f->rest_pre[2][i] = f->rest_pre[3][i] = a[i];
        }
        f->t_last_s = f->t_start_s = f->t_accel_s = t;
        f->at_rest = 0;
        f->started = 1;
        fusion_output(f);
        return f->reason = fusion_reason(f, t, w);
    }
    double dt = t - f->t_last_s;
    f->t_last_s = t;
    if (!(dt > 0)) { /* repeated or backwards time: nothing to integrate */
        fusion_output(f);
        return f->reason = fusion_reason(f, t, w);
    }
    fusion_rest(f, dt, a, w, accel_ok);
    double omega[3] = {w[0] - b[0], w[1] - b[1], w[2] - b[2]};
    double rate = sqrt(omega[0] * omega[0] + omega[1] * omega[1] + omega[2] * omega[2]);
    fusion_propagate(f, omega, rate, dt);
    if (accel_ok) {
        f->t_accel_s = t;
        f->accel_s += dt;
        fusion_correct(f, dt, a, rate);
    }
    for (int i = 0; i < 3; i++) f->rate_rad_s[i] = omega[i];
    fusion_output(f);
    return f->reason = fusion_reason(f, t, w);
}

void tl_fusion_transform(tl_fusion *f, const double *matrix) {
    /* A new trim: every tilt-frame vector of the state follows the rotated samples. */
    for (int k = 0; k < fusion_stages(f); k++) map3(matrix, f->stage[k]);
    map3(matrix, f->bias_rad_s);
    map3(matrix, f->gyro_lp);
    map3(matrix, f->accel_lp);
    for (int k = 0; k < 4; k++) map3(matrix, f->rest_pre[k]);
    map3(matrix, f->bias_back[0]);
    map3(matrix, f->bias_back[1]);
    map3(matrix, f->up);
    map3(matrix, f->rate_rad_s);
}

void tl_fusion_process(tl_fusion *f, const double *t_s, const double *accel_g, const double *gyro_rad_s,
                       const int8_t *trusted, int64_t n, double *up, double *rate_rad_s, int8_t *reason) {
    for (int64_t j = 0; j < n; j++) {
        reason[j] = (int8_t)tl_fusion_step(f, t_s[j], accel_g + 3 * j, gyro_rad_s + 3 * j, trusted ? trusted[j] : 1);
        for (int i = 0; i < 3; i++) up[3 * j + i] = f->up[i], rate_rad_s[3 * j + i] = f->rate_rad_s[i];
    }
}
