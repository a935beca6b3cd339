/* The filter stages (kernel.h): the biquad cascade, VIBE, the rate Kalman filter, the tick followers and the
 * motion gate; each a settings struct, a state, a step or run, and a reset. */
#include "stages.h"

#include <string.h>

#define TL_STANDARD_GRAVITY_M_S2 9.80665
#define TL_DT_TOLERANCE_S 1e-9 /* a tick interval this close to the last one keeps its F and Q */
#define TL_UNIT_CHUNK 64       /* samples tl_motion_units takes a loop at a time */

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

void tl_cascade_step(tl_cascade *c, const double *x, double *y) {
    double in[3] = {x[0], x[1], x[2]}; /* y may be x */
    tl_cascade_run(c, in, y, 1);
}

/** @brief m samples (m, 3) through the cascade, section by section (sosfilt's order; the same sums per sample).
 * The three channels go side by side: three independent recursions the core overlaps. */
void tl_cascade_run(tl_cascade *c, const double *x, double *y, int64_t m) {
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

void tl_motion_units(const double *filtered, int64_t m, double (*u)[3], int *finite) {
    /* In chunks of plain loops (the compiler runs two samples a vector: square roots and divisions, each
     * still correctly rounded); then the non-finite ones zeroed. */
    for (int64_t start = 0; start < m; start += TL_UNIT_CHUNK) {
        int64_t n = m - start < TL_UNIT_CHUNK ? m - start : TL_UNIT_CHUNK;
        const double *f = filtered + 3 * start;
        double (*v)[3] = u + start, norm[TL_UNIT_CHUNK];
        for (int64_t k = 0; k < n; k++) norm[k] = sqrt(f[3 * k] * f[3 * k] + f[3 * k + 1] * f[3 * k + 1] + f[3 * k + 2] * f[3 * k + 2]);
        for (int64_t k = 0; k < n; k++)
            v[k][0] = f[3 * k] / norm[k], v[k][1] = f[3 * k + 1] / norm[k], v[k][2] = f[3 * k + 2] / norm[k];
    }
    for (int64_t k = 0; k < m; k++) {
        finite[k] = finite3(u[k]);
        if (!finite[k]) u[k][0] = u[k][1] = u[k][2] = 0.0;
    }
}

/** @brief m unit vectors into the ring and the window's running sum (the running state in registers). */
void tl_motion_push_run(tl_motion *g, const double (*u)[3], const int *finite, int64_t m) {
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
    int finite;
    tl_motion_units(filtered, 1, u, &finite);
    tl_motion_push_run(g, (const double(*)[3])u, &finite, 1);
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
