/* tiltlink's per-sample and per-tick work: the one runtime implementation (kernel.h). */
#include "kernel.h"

#include <float.h>
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define TL_PI 3.14159265358979323846
#define TL_DEG_PER_RAD (180.0 / TL_PI)
#define TL_STANDARD_GRAVITY_M_S2 9.80665
#define TL_DT_TOLERANCE_S 1e-9 /* a tick interval this close to the last one keeps its F and Q */

/* ================================================================ the tilt math (Łuczak 2008) */

/** @brief Paper eq. 8: m_i = (U_i - a_i) / b_i, sensor frame, g. */
static inline void luczak_eq8_normalise(const double *u, const double *offset, const double *gain, double *m) {
    for (int i = 0; i < 3; i++) m[i] = (u[i] - offset[i]) / gain[i];
}

/** @brief The full model at the reference temperature: m = T diag(1/b) (U - a). */
static inline void calibration_matrix_model(const double *u, const tl_calibration *c, double *m) {
    double d[3];
    for (int j = 0; j < 3; j++) d[j] = u[j] - c->offset[j];
    for (int i = 0; i < 3; i++) {
        double acc = 0.0;
        for (int j = 0; j < 3; j++) acc += d[j] * (c->misalignment[i][j] / c->gain[j]);
        m[i] = acc;
    }
}

/** @brief The full model with temperature terms: m = T ((U - a(temp)) / (b s(temp))). */
static inline void calibration_temperature_model(const double *u, double temp_c, const tl_calibration *c, double *m) {
    double dt = temp_c - c->temp_ref_c, scaled[3];
    for (int j = 0; j < 3; j++) {
        double offset = 0.0, scale = 0.0;
        for (int k = 0; k < c->temp_terms; k++) {
            double power = pow(dt, (double)(k + 1));
            offset += power * c->offset_temp[j][k];
            scale += power * c->gain_temp[j][k];
        }
        scaled[j] = (u[j] - (c->offset[j] + offset)) / (c->gain[j] * (1.0 + scale));
    }
    for (int i = 0; i < 3; i++) {
        double acc = 0.0;
        for (int j = 0; j < 3; j++) acc += scaled[j] * c->misalignment[i][j];
        m[i] = acc;
    }
}

/** @brief The mount and trim: m_tilt = R m_sensor, as three multiply-adds per axis. */
static inline void mount_to_tilt(const double r[3][3], const double *m_sensor, double *m_tilt) {
    for (int i = 0; i < 3; i++) {
        double acc = m_sensor[0] * r[i][0];
        acc += m_sensor[1] * r[i][1];
        acc += m_sensor[2] * r[i][2];
        m_tilt[i] = acc;
    }
}

static inline int finite3(const double *m) { return isfinite(m[0]) && isfinite(m[1]) && isfinite(m[2]); }

static inline double norm3(const double *m) { return sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]); }

/** @brief Paper eq. 13: valid when 1 - dU < |m| < 1 + dU (strict); non-finite first. */
static inline int luczak_eq13_reason(const double *m, double norm, double delta_u) {
    if (!finite3(m)) return TL_NONFINITE;
    if (norm <= 1.0 - delta_u) return TL_NORM_LOW;
    if (norm >= 1.0 + delta_u) return TL_NORM_HIGH;
    return TL_VALID;
}

/** @brief Paper eq. 9-10: alpha2 = atan(mx / sqrt(my^2 + mz^2)), beta2 = atan(my / sqrt(mx^2 + mz^2)), rad. */
static inline void luczak_eq9_10(const double *m, double *alpha2, double *beta2) {
    *alpha2 = atan2(m[0], hypot(m[1], m[2]));
    *beta2 = atan2(m[1], hypot(m[0], m[2]));
}

/** @brief Paper eq. 11-12: the full-range angle from eq. 9 or 10's and the sign of mz (+180 at mz < 0, angle 0). */
static inline double luczak_eq11_12_full_range(double angle2, double mz) {
    if (mz >= 0.0) return angle2;
    return (angle2 >= 0 ? TL_PI : -TL_PI) - angle2;
}

/** @brief docs/design.md §5: aeronautical roll atan2(my, mz) in (-pi, pi]. */
static inline double mav_roll_rad(const double *m) {
    double roll = atan2(m[1], m[2]);
    return roll <= -TL_PI ? TL_PI : roll;
}

/** @brief docs/design.md §5: the zero-yaw quaternion (w, x, y, z) of roll and pitch. */
static inline void zero_yaw_quaternion(double roll_rad, double pitch_rad, double *q) {
    double cr = cos(roll_rad / 2), sr = sin(roll_rad / 2), cp = cos(pitch_rad / 2), sp = sin(pitch_rad / 2);
    q[0] = cr * cp;
    q[1] = sr * cp;
    q[2] = cr * sp;
    q[3] = -sr * sp;
}

/** @brief eq. 9-12 and the attitude of one m: pitch_deg, roll_deg, mav roll and pitch (rad), quaternion. */
static void tilt_attitude(const double *m, double *pitch_deg, double *roll_deg, double *roll_rad, double *pitch_rad,
                          double *q) {
    double alpha2, beta2;
    luczak_eq9_10(m, &alpha2, &beta2);
    *pitch_deg = luczak_eq11_12_full_range(alpha2, m[2]) * TL_DEG_PER_RAD;
    *roll_deg = luczak_eq11_12_full_range(beta2, m[2]) * TL_DEG_PER_RAD;
    *roll_rad = mav_roll_rad(m);
    *pitch_rad = alpha2;
    zero_yaw_quaternion(*roll_rad, alpha2, q);
}

/** @brief The body rate perpendicular to gravity, FRD: (dm/dt x m) / |m|^2, then FLU -> FRD. */
static inline void perpendicular_rate_frd(const double *m, const double *dm, double *rate) {
    double c0 = dm[1] * m[2] - dm[2] * m[1], c1 = dm[2] * m[0] - dm[0] * m[2], c2 = dm[0] * m[1] - dm[1] * m[0];
    double n2 = m[0] * m[0] + m[1] * m[1] + m[2] * m[2];
    if (!(n2 > 0)) n2 = 1.0;
    rate[0] = c0 / n2;
    rate[1] = c1 / n2 * -1.0;
    rate[2] = c2 / n2 * -1.0;
}

/** @brief Lag compensation: m turned forward by the rate over tau (Rodrigues), at most limit, deadband w0. */
static void predict_forward(double *m, const double *rate_frd, double tau_s, const tl_lag_settings *s) {
    double wx = rate_frd[0], wy = -rate_frd[1], wz = -rate_frd[2];
    double speed = sqrt(wx * wx + wy * wy + wz * wz), w0 = s->deadband_rad_s, shrunk = speed;
    if (w0 > 0) shrunk = speed > w0 ? speed - w0 * w0 / speed : 0.0;
    double theta = shrunk * tau_s;
    if (theta > s->limit_rad) theta = s->limit_rad;
    double safe = speed > 0 ? speed : 1.0, ax = wx / safe, ay = wy / safe, az = wz / safe;
    if (theta == 0.0 && isfinite(ax) && isfinite(ay) && isfinite(az) && finite3(m) && m[0] != 0.0 && m[1] != 0.0 &&
        m[2] != 0.0)
        return; /* cos 0 = 1, sin 0 = 0: m * 1 + (finite) * 0 is m itself for a finite, non-zero m */
    double c = cos(theta), sn = sin(theta), mx = m[0], my = m[1], mz = m[2];
    m[0] = mx * c + (my * az - mz * ay) * sn;
    m[1] = my * c + (mz * ax - mx * az) * sn;
    m[2] = mz * c + (mx * ay - my * ax) * sn;
}

/* ================================================================ the stages */

void tl_cascade_reset(tl_cascade *c) {
    c->started = 0;
    memset(c->z, 0, sizeof c->z);
}

void tl_cascade_start_settled(tl_cascade *c, const double *value) {
    for (int ch = 0; ch < 3; ch++) {
        for (int s = 0; s < c->settings.sections; s++) {
            c->z[ch][s][0] = c->settings.zi_unit[s][0] * value[ch];
            c->z[ch][s][1] = c->settings.zi_unit[s][1] * value[ch];
        }
        c->x_prev[ch] = c->x_last[ch] = c->y_last[ch] = value[ch];
    }
    c->started = 1;
}

static inline void cascade_step(tl_cascade *c, const double *x, double *y) {
    if (!c->started) tl_cascade_start_settled(c, x);
    int sections = c->settings.sections;
    for (int ch = 0; ch < 3; ch++) {
        double v = x[ch];
        for (int s = 0; s < sections; s++) {
            const double *k = c->settings.sos[s];
            double *z = c->z[ch][s];
            double out = k[0] * v + z[0];
            z[0] = k[1] * v - k[4] * out + z[1];
            z[1] = k[2] * v - k[5] * out;
            v = out;
        }
        c->x_prev[ch] = c->x_last[ch];
        c->x_last[ch] = x[ch];
        c->y_last[ch] = y[ch] = v;
    }
}

void tl_cascade_step(tl_cascade *c, const double *x, double *y) { cascade_step(c, x, y); }

/** @brief m samples (m, 3) through the cascade, section by section (sosfilt's order; the same sums per sample).
 * The three channels go side by side: three independent recursions the core overlaps. */
static void cascade_run(tl_cascade *c, const double *x, double *y, int64_t m) {
    if (m <= 0) return;
    if (!c->started) tl_cascade_start_settled(c, x);
    int sections = c->settings.sections;
    const double *in = x;
    for (int s = 0; s < sections; s++) {
        const double *k = c->settings.sos[s];
        double k0 = k[0], k1 = k[1], k2 = k[2], k4 = k[4], k5 = k[5];
        double a0 = c->z[0][s][0], a1 = c->z[0][s][1], b0 = c->z[1][s][0], b1 = c->z[1][s][1];
        double c0 = c->z[2][s][0], c1 = c->z[2][s][1];
        for (int64_t i = 0; i < m; i++) {
            double vx = in[3 * i], vy = in[3 * i + 1], vz = in[3 * i + 2];
            double ox = k0 * vx + a0, oy = k0 * vy + b0, oz = k0 * vz + c0;
            a0 = k1 * vx - k4 * ox + a1, b0 = k1 * vy - k4 * oy + b1, c0 = k1 * vz - k4 * oz + c1;
            a1 = k2 * vx - k5 * ox, b1 = k2 * vy - k5 * oy, c1 = k2 * vz - k5 * oz;
            y[3 * i] = ox, y[3 * i + 1] = oy, y[3 * i + 2] = oz;
        }
        c->z[0][s][0] = a0, c->z[0][s][1] = a1, c->z[1][s][0] = b0, c->z[1][s][1] = b1;
        c->z[2][s][0] = c0, c->z[2][s][1] = c1;
        in = y;
    }
    if (sections == 0) memcpy(y, x, (size_t)m * 3 * sizeof y[0]);
    for (int ch = 0; ch < 3; ch++) {
        c->x_prev[ch] = m > 1 ? x[3 * (m - 2) + ch] : c->x_last[ch];
        c->x_last[ch] = x[3 * (m - 1) + ch];
        c->y_last[ch] = y[3 * (m - 1) + ch];
    }
}

void tl_cascade_change(tl_cascade *c, const tl_cascade_settings *settings) {
    /* New coefficients continuing the same past: each section's last two inputs and outputs (the
     * direct-form-I history, solved from the state) give the new state, so the output does not jump. */
    if (c->started) {
        for (int ch = 0; ch < 3; ch++) {
            double u_prev = c->x_prev[ch], u_now = c->x_last[ch];
            for (int s = 0; s < c->settings.sections; s++) {
                const double *o = c->settings.sos[s], *k = settings->sos[s];
                double z1 = c->z[ch][s][0], z2 = c->z[ch][s][1], y_now, y_prev;
                if (o[5] != 0.0) {
                    y_now = (o[2] * u_now - z2) / o[5];
                    y_prev = (o[1] * u_now + o[2] * u_prev - o[4] * y_now - z1) / o[5];
                } else if (o[4] != 0.0) { /* first order */
                    y_now = (o[1] * u_now - z1) / o[4];
                    y_prev = y_now;
                } else { /* a gain (the identity of a disabled notch) */
                    y_now = o[0] * u_now;
                    y_prev = o[0] * u_prev;
                }
                c->z[ch][s][0] = k[1] * u_now + k[2] * u_prev - k[4] * y_now - k[5] * y_prev;
                c->z[ch][s][1] = k[2] * u_now - k[5] * y_now;
                u_prev = y_prev;
                u_now = y_now;
            }
        }
    }
    c->settings = *settings;
}

static void map3(const double *a, double *v) {
    double x = v[0], y = v[1], z = v[2];
    for (int i = 0; i < 3; i++) v[i] = a[3 * i] * x + a[3 * i + 1] * y + a[3 * i + 2] * z;
}

void tl_cascade_transform(tl_cascade *c, const double *matrix) {
    /* The same linear filter on each channel: mapping the state is filtering the mapped input. */
    if (!c->started) return;
    for (int s = 0; s < c->settings.sections; s++) {
        for (int k = 0; k < 2; k++) {
            double v[3] = {c->z[0][s][k], c->z[1][s][k], c->z[2][s][k]};
            map3(matrix, v);
            for (int ch = 0; ch < 3; ch++) c->z[ch][s][k] = v[ch];
        }
    }
    map3(matrix, c->x_prev);
    map3(matrix, c->x_last);
    map3(matrix, c->y_last);
}

void tl_vibe_reset(tl_vibe *v) {
    v->started = 0;
    for (int i = 0; i < 3; i++) v->z_floor[i] = v->z_smooth[i] = v->level_m_s2[i] = 0.0;
}

void tl_vibe_step(tl_vibe *v, const double *x) {
    double fa = v->settings.floor_alpha, sa = v->settings.smooth_alpha;
    if (!v->started) { /* the floor starts on the first sample */
        for (int i = 0; i < 3; i++) v->z_floor[i] = (1.0 - fa) * x[i];
        v->started = 1;
    }
    for (int i = 0; i < 3; i++) {
        double floor = v->z_floor[i] + fa * x[i];
        v->z_floor[i] = x[i] * 0.0 - floor * (fa - 1.0);
        double d = (x[i] - floor) * TL_STANDARD_GRAVITY_M_S2, d2 = d * d;
        double mean2 = v->z_smooth[i] + sa * d2;
        v->z_smooth[i] = d2 * 0.0 - mean2 * (sa - 1.0);
        v->level_m_s2[i] = sqrt(mean2 < 0.0 ? 0.0 : mean2);
    }
}

void tl_rates_reset(tl_rates *r) {
    r->started = 0;
    r->have_dt = 0;
}

static void rates_set_dt(tl_rates *r, double dt) {
    if (r->have_dt && fabs(dt - r->dt_s) < TL_DT_TOLERANCE_S) return;
    double var = r->settings.process_var;
    r->have_dt = 1;
    r->dt_s = dt;
    r->q11 = 0.25 * pow(dt, 4.0) * var; /* Q_discrete_white_noise(dim=2, dt, var) */
    r->q12 = 0.5 * pow(dt, 3.0) * var;
    r->q22 = pow(dt, 2.0) * var;
}

void tl_rates_step(tl_rates *r, double dt_s, const double *z, int valid, double *rate_frd) {
    /* Kalman predict (x = F x, P = F P F' + Q) when dt > 0, and the update with a valid tick
     * (Joseph form, as filterpy's KalmanFilter); F = [[1, dt], [0, 1]] and H = [1, 0] per axis. */
    rate_frd[0] = rate_frd[1] = rate_frd[2] = 0.0;
    if (!r->started) {
        if (!valid) return;
        for (int i = 0; i < 3; i++) r->m[i] = z[i], r->v[i] = 0.0;
        r->p11 = r->settings.measurement_var;
        r->p12 = 0.0;
        r->p22 = 1.0;
        r->started = 1;
        return;
    }
    if (dt_s > 0) {
        rates_set_dt(r, dt_s);
        double f = r->dt_s, fp11 = r->p11 + f * r->p12, fp12 = r->p12 + f * r->p22;
        r->p11 = fp11 + fp12 * f + r->q11;
        r->p12 = fp12 + r->q12;
        r->p22 = r->p22 + r->q22;
        for (int i = 0; i < 3; i++) r->m[i] = r->m[i] + f * r->v[i];
    }
    if (valid) {
        double r2 = r->settings.measurement_var, p11 = r->p11, p12 = r->p12, p22 = r->p22;
        double s = p11 + r2, k1 = p11 / s, k2 = p12 / s;
        for (int i = 0; i < 3; i++) {
            double y = z[i] - r->m[i];
            r->m[i] = r->m[i] + k1 * y;
            r->v[i] = r->v[i] + k2 * y;
        }
        double a11 = 1.0 - k1, a21 = -k2, t11 = a11 * p11, t12 = a11 * p12;
        double t21 = a21 * p11 + p12, t22 = a21 * p12 + p22;
        r->p11 = t11 * a11 + k1 * r2 * k1;
        r->p12 = t11 * a21 + t12 + k1 * r2 * k2;
        r->p22 = t21 * a21 + t22 + k2 * r2 * k2;
    }
    perpendicular_rate_frd(r->m, r->v, rate_frd);
}

void tl_follower_reset(tl_follower *f) { f->started = 0; }

void tl_follower_step(tl_follower *f, const double *x, double *y, int channels) {
    double alpha = f->alpha;
    if (alpha == 0.0) { /* off */
        for (int i = 0; i < channels; i++) y[i] = x[i];
        return;
    }
    if (!f->started) {
        for (int i = 0; i < channels; i++) f->z[i] = (1.0 - alpha) * x[i];
        f->started = 1;
    }
    for (int i = 0; i < channels; i++) {
        y[i] = f->z[i] + alpha * x[i];
        f->z[i] = x[i] * 0.0 - y[i] * (alpha - 1.0);
    }
}

/* ================================================================ gyro fusion (docs/design.md §8) */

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

/* ================================================================ the motion gate (beyond the paper) */

void tl_motion_reset(tl_motion *g) {
    g->head = g->finite_run = g->since_resum = 0;
    g->filled = 0;
    g->sum[0] = g->sum[1] = g->sum[2] = 0.0;
    if (g->ring != NULL) memset(g->ring, 0, (size_t)g->capacity * 3 * sizeof g->ring[0]);
}

/** @brief The window's sum recomputed from the ring, oldest first (bounds the running sum's drift). */
static void motion_resum(tl_motion *g) {
    int64_t n = g->settings.window, cap = g->capacity, first = g->head - n;
    if (first < 0) first += cap;
    double s0 = 0.0, s1 = 0.0, s2 = 0.0; /* in registers: the ring cannot alias them */
    for (int64_t k = 0, slot = first; k < n; k++) {
        const double *v = g->ring + 3 * slot;
        s0 += v[0], s1 += v[1], s2 += v[2];
        if (++slot == cap) slot = 0;
    }
    g->sum[0] = s0, g->sum[1] = s1, g->sum[2] = s2;
    g->since_resum = 0;
}

/** @brief The unit vector of one filtered sample (0, 0, 0 when not finite); 1 when finite. */
static inline int motion_unit(const double *filtered, double *u) {
    double norm = norm3(filtered);
    u[0] = filtered[0] / norm, u[1] = filtered[1] / norm, u[2] = filtered[2] / norm;
    if (finite3(u)) return 1;
    u[0] = u[1] = u[2] = 0.0;
    return 0;
}

/** @brief m unit vectors into the ring and the window's running sum (the running state in registers). */
static void motion_push_run(tl_motion *g, const double (*u)[3], const int *finite, int64_t m) {
    int64_t n = g->settings.window, cap = g->capacity, head = g->head, run = g->finite_run, since = g->since_resum;
    double s0 = g->sum[0], s1 = g->sum[1], s2 = g->sum[2], *ring = g->ring;
    for (int64_t k = 0; k < m; k++) {
        run = finite[k] ? run + 1 : 0;
        int64_t back = head - n;
        if (back < 0) back += cap;
        double *slot = ring + 3 * head, *leaving = ring + 3 * back;
        double o0 = leaving[0], o1 = leaving[1], o2 = leaving[2]; /* before the write: the same slot if cap == n */
        slot[0] = u[k][0], slot[1] = u[k][1], slot[2] = u[k][2];
        s0 += u[k][0] - o0, s1 += u[k][1] - o1, s2 += u[k][2] - o2;
        head = head + 1 < cap ? head + 1 : 0;
        if (++since >= n) {
            g->head = head;
            motion_resum(g);
            s0 = g->sum[0], s1 = g->sum[1], s2 = g->sum[2], since = 0;
        }
        if (run >= n) g->filled = 1;
    }
    g->sum[0] = s0, g->sum[1] = s1, g->sum[2] = s2;
    g->head = head, g->finite_run = run, g->since_resum = since;
}

void tl_motion_step(tl_motion *g, const double *filtered) {
    if (g->ring == NULL) return;
    double u[1][3];
    int finite = motion_unit(filtered, u[0]);
    motion_push_run(g, (const double(*)[3])u, &finite, 1);
}

double tl_motion_deg(const tl_motion *g) {
    /* degrees(arcsin(sqrt(1 - |mean u|^2))): the RMS angle about the mean direction (NaN: window not full) */
    int64_t n = g->settings.window;
    if (g->ring == NULL || g->finite_run < n) return NAN;
    double mean[3] = {g->sum[0] / (double)n, g->sum[1] / (double)n, g->sum[2] / (double)n};
    double spread = 1.0 - (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]);
    spread = spread < 0.0 ? 0.0 : (spread > 1.0 ? 1.0 : spread);
    return asin(sqrt(spread)) * TL_DEG_PER_RAD;
}

void tl_motion_resize(tl_motion *g, double *ring, int64_t capacity, int64_t window) {
    /* A new window keeps the last (old window - 1) samples, as the reference's history does; a bigger
     * ring (zeroed, capacity >= window) takes them over. */
    int64_t keep = g->settings.window - 1;
    if (g->finite_run > keep) g->finite_run = keep;
    if (ring != g->ring) {
        int64_t cap = g->capacity;
        if (keep > capacity) keep = capacity;
        for (int64_t k = 0; k < keep; k++)
            memcpy(ring + 3 * k, g->ring + 3 * ((g->head - keep + k + cap) % cap), 3 * sizeof ring[0]);
        g->ring = ring;
        g->capacity = capacity;
        g->head = keep % capacity;
    }
    g->settings.window = window;
    motion_resum(g);
}

void tl_motion_transform(tl_motion *g, const double *matrix) {
    /* A new trim: the stored directions turn with the samples (zeros stay zeros). */
    if (g->ring == NULL) return;
    for (int64_t k = 0; k < g->capacity; k++) map3(matrix, g->ring + 3 * k);
    motion_resum(g);
}

/* ================================================================ the pipeline */

#define TL_NEVER (INT64_MIN / 2)

void tl_pipeline_reset(tl_pipeline *p) {
    tl_cascade_reset(&p->notch);
    tl_cascade_reset(&p->lowpass);
    tl_vibe_reset(&p->vibe);
    tl_vibe_reset(&p->notched_vibe);
    tl_rates_reset(&p->rates);
    tl_follower_reset(&p->rate_follower);
    tl_follower_reset(&p->delay_follower);
    p->filter_samples = 0;
    p->filter_started = 0;
    p->start_count = 0;
    p->have_hold = 0;
    p->last_nonfinite_ns = TL_NEVER;
    p->last_clip_ns = TL_NEVER;
    p->last_tick_index = -1;
    p->have_last_tick = 0;
    p->have_last_invalid = 0;
    p->have_last_valid = 0;
    p->clip_total = 0;
    for (int i = 0; i < 3; i++) p->clip_count[i] = 0;
    tl_fusion_reset(&p->fusion);
    tl_motion_reset(&p->motion);
    p->fusion_in_use = 0;
    p->have_fusion_epoch = 0;
}

static inline int64_t floor_div(int64_t a, int64_t b) {
    int64_t q = a / b;
    return (a % b != 0 && ((a < 0) != (b < 0))) ? q - 1 : q;
}

/** @brief The first sample time of the tick after ``index``: a sample at or after it starts a new tick.
 * (Tick index = floor((t - origin) / period), so index > last exactly when t >= this; one compare a sample
 * instead of a 64-bit division.) */
static inline int64_t tick_start_after(const tl_pipeline *p, int64_t index) {
    return p->ticks.origin_ns + (index + 1) * p->ticks.period_ns;
}

int64_t tl_pipeline_tick_bound(const tl_pipeline *p, const int64_t *t_mono_ns, int64_t n) {
    int64_t top = p->last_tick_index, next = tick_start_after(p, top);
    for (int64_t j = 0; j < n; j++) {
        if (t_mono_ns[j] >= next) {
            top = floor_div(t_mono_ns[j] - p->ticks.origin_ns, p->ticks.period_ns);
            next = tick_start_after(p, top);
        }
    }
    int64_t bound = top - p->last_tick_index;
    return bound < n ? bound : n;
}

/* What a tick reads of the intake, as after the tick's own sample (a run's intake goes ahead of its ticks). */
typedef struct {
    int64_t last_nonfinite_ns;
    int64_t last_clip_ns;
    int filter_started;
} intake_view;

/** @brief The rejection reason of a tick: airborne, else eq. 13, then the clip and non-finite holdoffs. */
static int tick_reason(const tl_pipeline *p, const intake_view *in, const double *m, double norm, int64_t t,
                       int64_t window_start) {
    if (p->ticks.airborne) return TL_AIRBORNE; /* in flight the accelerometer measures thrust, not gravity */
    int reason = luczak_eq13_reason(m, norm, p->ticks.delta_u);
    if (t - in->last_clip_ns < p->ticks.clip_holdoff_ns && reason != TL_NONFINITE) reason = TL_CLIPPED;
    if (in->last_nonfinite_ns > window_start) reason = TL_NONFINITE;
    return reason;
}

/** @brief After eq. 13 and the holdoffs: `starting` and the motion gate's `moving` (docs/design.md §3).
 *
 * Precedence: nonfinite (a raw sample since the previous tick) > starting (no filtered sample yet) >
 * clipped > norm_low, norm_high > starting (gate on, its window not yet full once) > moving > valid. */
static int motion_gate_reason(const tl_pipeline *p, const intake_view *in, int reason, double motion_deg,
                              int64_t window_start) {
    const tl_motion *g = &p->motion;
    if (in->last_nonfinite_ns > window_start) return reason;
    if (!in->filter_started) return TL_STARTING;
    if (reason != TL_VALID || !g->settings.enabled) return reason;
    if (!g->filled) return TL_STARTING;
    return motion_deg < g->settings.max_deg ? TL_VALID : TL_MOVING;
}

/** @brief Lag compensation's settling: 1 for a valid tick after lag.settle_ns of valid ticks, else 0. */
static double valid_long_enough(tl_pipeline *p, int valid, int64_t t) {
    if (!p->have_last_invalid) {
        p->have_last_invalid = 1;
        p->last_invalid_tick_ns = t;
    }
    if (!valid && t > p->last_invalid_tick_ns) p->last_invalid_tick_ns = t;
    return (valid && t - p->last_invalid_tick_ns >= p->lag.settle_ns) ? 1.0 : 0.0;
}

/** @brief A fused tick: m becomes the fused gravity direction, rate the bias-corrected gyro (FRD); its reason. */
static int pipeline_fusion_tick(const tl_pipeline *p, double *m, double *rate_frd) {
    const tl_fusion *f = &p->fusion;
    for (int i = 0; i < 3; i++) m[i] = f->up[i];
    rate_frd[0] = f->rate_rad_s[0]; /* FLU -> FRD */
    rate_frd[1] = -f->rate_rad_s[1];
    rate_frd[2] = -f->rate_rad_s[2];
    return f->reason;
}

/** @brief One output tick from the filtered sample at time t (the intake `in` as after that sample). */
static void pipeline_tick(tl_pipeline *p, const intake_view *in, int64_t t, const double *filtered, tl_output *out) {
    int first = !p->have_last_tick;
    int64_t previous = first ? t : p->last_tick_ns, window_start = first ? t - 1 : previous;
    double *row = out->tick_float + out->ticks * TL_TICK_FLOATS, m[3] = {filtered[0], filtered[1], filtered[2]};
    double norm = norm3(m);
    double motion_deg = tl_motion_deg(&p->motion);
    int reason = motion_gate_reason(p, in, tick_reason(p, in, m, norm, t, window_start), motion_deg, window_start);
    int valid = reason == TL_VALID;
    double *rate = row + TL_TICK_RATE;
    tl_rates_step(&p->rates, (double)(t - previous) / 1e9, m, valid, rate);
    if (p->lag.enabled) {
        double delay, smoothed[3];
        tl_follower_step(&p->delay_follower, &p->delay_s, &delay, 1);
        double tau = delay * valid_long_enough(p, valid, t);
        tl_follower_step(&p->rate_follower, rate, smoothed, 3);
        predict_forward(m, smoothed, tau, &p->lag);
    }
    if (p->fusion_in_use) reason = pipeline_fusion_tick(p, m, rate), valid = reason == TL_VALID;
    tilt_attitude(m, row + TL_TICK_PITCH_DEG, row + TL_TICK_ROLL_DEG, row + TL_TICK_MAV_ROLL, row + TL_TICK_MAV_PITCH,
                  row + TL_TICK_QUAT);
    for (int i = 0; i < 3; i++) row[TL_TICK_M + i] = m[i];
    row[TL_TICK_NORM] = norm;
    p->have_last_tick = 1;
    p->last_tick_ns = t;
    if (valid) {
        p->have_last_valid = 1;
        p->last_valid_pitch_deg = row[TL_TICK_PITCH_DEG];
        p->last_valid_roll_deg = row[TL_TICK_ROLL_DEG];
    }
    out->tick_t_ns[out->ticks] = t;
    out->tick_reason[out->ticks] = (int8_t)reason;
    if (out->tick_motion_deg != NULL) out->tick_motion_deg[out->ticks] = motion_deg;
    out->reason_count[reason]++;
    out->ticks++;
}

/** @brief The calibration model of one raw sample: eq. 8, or the full model (with temperature when known). */
static inline void calibrate_sample(const tl_calibration *c, const double *u, const double *temp_c, double *m_sensor) {
    if (temp_c != NULL && c->temp_terms > 0)
        calibration_temperature_model(u, *temp_c, c, m_sensor);
    else if (c->paper_eq8)
        luczak_eq8_normalise(u, c->offset, c->gain, m_sensor);
    else
        calibration_matrix_model(u, c, m_sensor);
}

/** @brief Calibration and mount of one raw sample: m in the tilt frame, g. */
static void pipeline_tilt_sample(const tl_pipeline *p, const double *u, const double *temp_c, double *m_tilt) {
    double m_sensor[3];
    calibrate_sample(&p->calibration, u, temp_c, m_sensor);
    mount_to_tilt(p->mount, m_sensor, m_tilt);
}

/** @brief Samples j..end-1 calibrated and mounted into m_tilt (eq. 8 with its constants in registers, when it applies). */
static void pipeline_tilt_run(const tl_pipeline *p, const tl_block *b, int64_t j, int64_t end, double *m_tilt) {
    const tl_calibration *c = &p->calibration;
    if (!c->paper_eq8 || (b->temp_c != NULL && c->temp_terms > 0)) {
        for (int64_t k = j; k < end; k++)
            pipeline_tilt_sample(p, b->accel_raw + 3 * k, b->temp_c ? b->temp_c + k : NULL, m_tilt + 3 * k);
        return;
    }
    double offset[3], gain[3], r[3][3]; /* copies: the stores to m_tilt cannot alias them */
    memcpy(offset, c->offset, sizeof offset);
    memcpy(gain, c->gain, sizeof gain);
    memcpy(r, p->mount, sizeof r);
    for (int64_t k = j; k < end; k++) {
        double m_sensor[3];
        luczak_eq8_normalise(b->accel_raw + 3 * k, offset, gain, m_sensor);
        mount_to_tilt((const double(*)[3])r, m_sensor, m_tilt + 3 * k);
    }
}

/** @brief 1 when axis i of the raw sample u is finite and at or beyond its rail (no branch). */
static inline int sample_clipped(const tl_block *b, const double *u, int i) {
    return isfinite(u[i]) & ((u[i] <= b->range_low[i]) | (u[i] >= b->range_high[i]));
}

/** @brief Clip counts and the time of the last clipped sample (a finite axis at or beyond its rail). */
static void pipeline_count_clips(tl_pipeline *p, const tl_block *b, const double *u, int64_t t) {
    int c0 = sample_clipped(b, u, 0), c1 = sample_clipped(b, u, 1), c2 = sample_clipped(b, u, 2);
    if (c0 | c1 | c2) { /* rare: one branch a sample */
        p->clip_count[0] += c0, p->clip_count[1] += c1, p->clip_count[2] += c2;
        p->clip_total++;
        if (t > p->last_clip_ns) p->last_clip_ns = t;
    }
}

/** @brief The fused estimator's sample: the gyro mounted with the accelerometer; the accelerometer trusted unless
 * clipped or airborne (in flight it reads the thrust, not gravity: the gyro holds the tilt, for gyro_hold_s). */
static void pipeline_fusion_sample(tl_pipeline *p, const tl_block *b, int64_t j, const double *m_tilt) {
    const double *u = b->accel_raw + 3 * j, *gyro = b->gyro_rad_s + 3 * j;
    int64_t t = b->t_mono_ns[j];
    double w_tilt[3];
    mount_to_tilt(p->mount, gyro, w_tilt);
    int clipped = 0;
    for (int i = 0; i < 3; i++) clipped |= sample_clipped(b, u, i);
    if (!p->have_fusion_epoch) {
        p->have_fusion_epoch = 1;
        p->fusion_epoch_ns = t;
    }
    tl_fusion_step(&p->fusion, (double)(t - p->fusion_epoch_ns) / 1e9, m_tilt, w_tilt, !clipped && !p->ticks.airborne);
}

static int compare_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/** @brief Start-up: the filter starts settled on the per-axis median of the first start_samples finite samples. */
static void pipeline_start_filter(tl_pipeline *p, const double *m_tilt) {
    int need = p->start_samples < 1 ? 1 : (p->start_samples > 5 ? 5 : p->start_samples);
    for (int i = 0; i < 3; i++) p->start_run[p->start_count][i] = m_tilt[i];
    if (++p->start_count < need) return;
    double median[3], axis[5];
    for (int i = 0; i < 3; i++) {
        for (int k = 0; k < need; k++) axis[k] = p->start_run[k][i];
        qsort(axis, (size_t)need, sizeof axis[0], compare_double);
        median[i] = need % 2 ? axis[need / 2] : (axis[need / 2 - 1] + axis[need / 2]) / 2;
    }
    tl_cascade_start_settled(&p->notch, median);
    tl_cascade_start_settled(&p->lowpass, median);
    p->filter_started = 1;
}

/** @brief Calibration, hold, clips, fusion and the filter's start of sample j (m_tilt written); 1 if it is filtered. */
static inline int pipeline_sample_intake(tl_pipeline *p, const tl_block *b, int64_t j, const double *m_tilt) {
    const double *u = b->accel_raw + 3 * j;
    int64_t t = b->t_mono_ns[j];
    if (finite3(m_tilt)) {
        for (int i = 0; i < 3; i++) p->hold[i] = m_tilt[i];
        p->have_hold = 1;
    } else if (t > p->last_nonfinite_ns) {
        p->last_nonfinite_ns = t;
    }
    pipeline_count_clips(p, b, u, t);
    if (b->gyro_rad_s != NULL) pipeline_fusion_sample(p, b, j, m_tilt);
    if (!p->filter_started && finite3(m_tilt)) pipeline_start_filter(p, m_tilt);
    return p->filter_started;
}

/** @brief m held samples (m, 3) through VIBE, the notches, the notched VIBE and the low-pass, stage by stage. */
static void pipeline_filter_run(tl_pipeline *p, const double (*held)[3], double (*notched)[3], double *filtered, int64_t m) {
    if (m <= 0) return;
    if (p->vibe.enabled)
        for (int64_t k = 0; k < m; k++) tl_vibe_step(&p->vibe, held[k]);
    int64_t through = 0; /* samples the notch cascade takes */
    if (p->notch.settings.sections > 0)
        through = m;
    else if (!p->notch.started) /* no notch: started on the first sample, then a pass-through (its history is
                                 * only read by a change, which starts it settled) */
        through = 1;
    cascade_run(&p->notch, held[0], notched[0], through);
    if (through < m) memcpy(notched[through], held[through], (size_t)(m - through) * sizeof held[0]);
    if (p->notched_vibe.enabled)
        for (int64_t k = 0; k < m; k++) tl_vibe_step(&p->notched_vibe, notched[k]);
    cascade_run(&p->lowpass, notched[0], filtered, m);
}

#define TL_RUN 64 /* samples each stage takes before the next stage takes them */

/** @brief The ticks among samples j..end-1 (filtered), each after the motion gate has taken the samples up to it. */
static void pipeline_ticks_run(tl_pipeline *p, const tl_block *b, int64_t j, int64_t end, const intake_view *views,
                               tl_output *out) {
    double unit[TL_RUN][3];
    int finite[TL_RUN];
    int gate = p->motion.ring != NULL;
    if (gate)
        for (int64_t k = j; k < end; k++) finite[k - j] = motion_unit(out->filtered + 3 * k, unit[k - j]);
    int64_t next_tick = tick_start_after(p, p->last_tick_index);
    for (int64_t k = j; k < end;) {
        int64_t stop = k; /* the next sample that starts a tick, or end */
        while (stop < end && b->t_mono_ns[stop] < next_tick) stop++;
        int64_t upto = stop < end ? stop + 1 : end;
        if (gate) motion_push_run(&p->motion, (const double(*)[3])unit + (k - j), finite + (k - j), upto - k);
        if (stop < end && out->ticks < out->max_ticks) {
            int64_t t = b->t_mono_ns[stop];
            p->last_tick_index = floor_div(t - p->ticks.origin_ns, p->ticks.period_ns);
            next_tick = tick_start_after(p, p->last_tick_index);
            pipeline_tick(p, views + (stop - j), t, out->filtered + 3 * stop, out);
        }
        k = upto;
    }
}

void tl_pipeline_process(tl_pipeline *p, const tl_block *b, int64_t start, tl_output *out) {
    /* Samples start..n-1: each through calibration, mount, hold, VIBE, notches, low-pass, the motion
     * gate and the tick grid; returns early after a sample that completes an analysis window
     * (out->analysis_due). The samples go in runs, each stage taking the whole run before the next
     * (a stage's state is its own); a tick sees the intake as after its sample (intake_view). With a
     * gyro a run ends at a tick's sample, since the fused tick reads the fusion's state there. */
    out->analysis_due = 0;
    p->fusion_in_use = b->gyro_rad_s != NULL;
    int64_t j = start;
    double held[TL_RUN][3], notched[TL_RUN][3];
    intake_view views[TL_RUN];
    while (j < b->n) {
        int64_t end = b->n - j < TL_RUN ? b->n : j + TL_RUN;
        if (p->fusion_in_use) {
            int64_t next_tick = tick_start_after(p, p->last_tick_index), k = j;
            while (k < end)
                if (b->t_mono_ns[k++] >= next_tick) break;
            end = k;
        }
        pipeline_tilt_run(p, b, j, end, out->m_tilt);
        int64_t first_filtered = end;
        for (int64_t k = j; k < end; k++) {
            int filtered = pipeline_sample_intake(p, b, k, out->m_tilt + 3 * k);
            intake_view *view = views + (k - j);
            view->last_nonfinite_ns = p->last_nonfinite_ns;
            view->last_clip_ns = p->last_clip_ns;
            view->filter_started = p->filter_started;
            if (!filtered) continue;
            if (first_filtered == end) first_filtered = k;
            memcpy(held[k - j], p->hold, sizeof p->hold); /* non-finite samples repeat the last finite one */
            if (out->filter_input != NULL) memcpy(out->filter_input + 3 * out->filter_inputs++, p->hold, sizeof p->hold);
            p->filter_samples++;
            if (p->analysis_hop > 0 && p->filter_samples >= p->analysis_first &&
                p->filter_samples % p->analysis_hop == 0) {
                out->analysis_due = 1;
                end = k + 1;
                break;
            }
        }
        for (int64_t k = j; k < first_filtered; k++) out->filtered[3 * k] = out->filtered[3 * k + 1] = out->filtered[3 * k + 2] = NAN;
        pipeline_filter_run(p, (const double(*)[3])held + (first_filtered - j), notched, out->filtered + 3 * first_filtered,
                            end - first_filtered);
        pipeline_ticks_run(p, b, j, end, views, out);
        j = end;
        if (out->analysis_due) break;
    }
    out->consumed = j;
}

void tl_pipeline_transform(tl_pipeline *p, const double *matrix) {
    /* A new trim (R_new R_old'): every linear state follows the rotated samples; the caller sets the mount. */
    tl_cascade_transform(&p->notch, matrix);
    tl_cascade_transform(&p->lowpass, matrix);
    if (p->vibe.started) map3(matrix, p->vibe.z_floor);
    if (p->notched_vibe.started) map3(matrix, p->notched_vibe.z_floor);
    map3(matrix, p->rates.m);
    map3(matrix, p->rates.v);
    if (p->rate_follower.started) { /* FRD rates: the same rotation seen through FRD = diag(1, -1, -1) FLU */
        double frd[9];
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < 3; k++) frd[3 * i + k] = matrix[3 * i + k] * (i == 0 ? 1.0 : -1.0) * (k == 0 ? 1.0 : -1.0);
        map3(frd, p->rate_follower.z);
    }
    if (p->have_hold) map3(matrix, p->hold);
    for (int k = 0; k < p->start_count && !p->filter_started; k++) map3(matrix, p->start_run[k]);
    tl_motion_transform(&p->motion, matrix);
    if (p->fusion.started) tl_fusion_transform(&p->fusion, matrix);
}

/* ================================================================ the tilt math on arrays */

void tl_tilt_angles(const double *m_tilt, int64_t n, double *pitch_deg, double *roll_deg, double *mav_roll,
                    double *mav_pitch, double *quaternion) {
    for (int64_t j = 0; j < n; j++)
        tilt_attitude(m_tilt + 3 * j, pitch_deg + j, roll_deg + j, mav_roll + j, mav_pitch + j, quaternion + 4 * j);
}

void tl_tilt_reasons(const double *m_tilt, int64_t n, double delta_u, int8_t *reason) {
    for (int64_t j = 0; j < n; j++) reason[j] = (int8_t)luczak_eq13_reason(m_tilt + 3 * j, norm3(m_tilt + 3 * j), delta_u);
}

void tl_predict_forward(double *m_tilt, const double *rate_frd, const double *tau_s, int64_t n,
                        const tl_lag_settings *settings) {
    for (int64_t j = 0; j < n; j++) predict_forward(m_tilt + 3 * j, rate_frd + 3 * j, tau_s[j], settings);
}

void tl_calibrate(const tl_calibration *calibration, const double *accel_raw, const double *temp_c, int64_t n,
                  double *m_sensor) {
    for (int64_t j = 0; j < n; j++)
        calibrate_sample(calibration, accel_raw + 3 * j, temp_c ? temp_c + j : NULL, m_sensor + 3 * j);
}

void tl_quaternion(const double *roll_rad, const double *pitch_rad, int64_t n, double *quaternion) {
    for (int64_t j = 0; j < n; j++) zero_yaw_quaternion(roll_rad[j], pitch_rad[j], quaternion + 4 * j);
}
