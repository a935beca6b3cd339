/* The pipeline (docs/design.md §6): a block of raw samples through the stages and the tick grid (kernel.h). */
#include "stages.h"

#include <stdlib.h>
#include <string.h>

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
    /* A sample starts a tick when it is at or after the start of the tick after the last one, so the ticks
     * reach the tick index of the latest sample time, and no further: one max a sample, no branch. */
    if (n <= 0) return 0;
    int64_t latest = t_mono_ns[0];
    for (int64_t j = 1; j < n; j++) latest = t_mono_ns[j] > latest ? t_mono_ns[j] : latest;
    int64_t bound = floor_div(latest - p->ticks.origin_ns, p->ticks.period_ns) - p->last_tick_index;
    return bound < 0 ? 0 : (bound < n ? bound : n);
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

/** @brief Calibration and mount of raw sample k: m in the tilt frame, g. */
static void pipeline_tilt_sample(const tl_pipeline *p, const tl_block *b, int64_t k, double *m_tilt) {
    double m_sensor[3];
    calibrate_sample(&p->calibration, b->accel_raw + 3 * k, b->temp_c ? b->temp_c + k : NULL, m_sensor);
    mount_to_tilt(p->mount, m_sensor, m_tilt);
}

/** @brief Samples j..end-1 calibrated and mounted into m_tilt (eq. 8 with its constants in registers, when it applies). */
static void pipeline_tilt_run(const tl_pipeline *p, const tl_block *b, int64_t j, int64_t end, double *m_tilt) {
    const tl_calibration *c = &p->calibration;
    if (!c->paper_eq8 || (b->temp_c != NULL && c->temp_terms > 0)) {
        for (int64_t k = j; k < end; k++)
            pipeline_tilt_sample(p, b, k, m_tilt + 3 * k);
        return;
    }
    double offset[3], gain[3], r[3][3]; /* copies: the stores to m_tilt cannot alias them */
    memcpy(offset, c->offset, sizeof offset);
    memcpy(gain, c->gain, sizeof gain);
    memcpy(r, p->mount, sizeof r);
    for (int64_t k = j; k < end; k++) /* a plain loop: two samples a vector */
        luczak_eq8_normalise(b->accel_raw + 3 * k, offset, gain, m_tilt + 3 * k);
    for (int64_t k = j; k < end; k++) {
        double m_sensor[3] = {m_tilt[3 * k], m_tilt[3 * k + 1], m_tilt[3 * k + 2]};
        mount_to_tilt((const double(*)[3])r, m_sensor, m_tilt + 3 * k);
    }
}

/** @brief 1 when axis i of the raw sample u is finite and at or beyond its rail (no branch). */
static inline int sample_clipped(const double *low, const double *high, const double *u, int i) {
    return isfinite(u[i]) & ((u[i] <= low[i]) | (u[i] >= high[i]));
}

/** @brief Clip counts and *last_clip_ns, the time of the last clipped sample (a finite axis at or beyond its
 * rail); whether it was. */
static inline int pipeline_count_clips(tl_pipeline *p, const double *low, const double *high, const double *u,
                                       int64_t t, int64_t *last_clip_ns) {
    int c0 = sample_clipped(low, high, u, 0), c1 = sample_clipped(low, high, u, 1), c2 = sample_clipped(low, high, u, 2);
    if (c0 | c1 | c2) { /* rare: one branch a sample */
        p->clip_count[0] += c0, p->clip_count[1] += c1, p->clip_count[2] += c2;
        p->clip_total++;
        if (t > *last_clip_ns) *last_clip_ns = t;
    }
    return c0 | c1 | c2;
}

/** @brief The fused estimator's sample: the gyro mounted with the accelerometer; the accelerometer trusted unless
 * clipped or airborne (in flight it reads the thrust, not gravity: the gyro holds the tilt, for gyro_hold_s). */
static void pipeline_fusion_sample(tl_pipeline *p, const tl_block *b, int64_t j, const double *m_tilt, int clipped) {
    const double *gyro = b->gyro_rad_s + 3 * j;
    int64_t t = b->t_mono_ns[j];
    double w_tilt[3];
    mount_to_tilt(p->mount, gyro, w_tilt);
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

/** @brief The intake of samples j..end-1 (m_tilt): the hold, the clips, the fusion and the filter's start; what
 * each tick may read of it (views), and the samples the filter takes (held: non-finite ones repeat the last
 * finite one) from *first_filtered on. Returns the run's end: after the sample that completes an analysis
 * window (out->analysis_due), else end. The intake's state is in locals for the run, stored back after it. */
static int64_t pipeline_intake_run(tl_pipeline *p, const tl_block *b, int64_t j, int64_t end, intake_view *views,
                                   double (*held)[3], int64_t *first_filtered, tl_output *out) {
    double low[3], high[3], hold[3]; /* the rails and the hold as locals: no reload a sample */
    memcpy(low, b->range_low, sizeof low);
    memcpy(high, b->range_high, sizeof high);
    memcpy(hold, p->hold, sizeof hold);
    int64_t last_nonfinite = p->last_nonfinite_ns, last_clip = p->last_clip_ns, samples = p->filter_samples;
    int64_t hop = p->analysis_hop, first = end;
    int started = p->filter_started, have_hold = p->have_hold;
    for (int64_t k = j; k < end; k++) {
        const double *m = out->m_tilt + 3 * k;
        int64_t t = b->t_mono_ns[k];
        int finite = finite3(m);
        if (finite) {
            hold[0] = m[0], hold[1] = m[1], hold[2] = m[2];
            have_hold = 1;
        } else if (t > last_nonfinite) {
            last_nonfinite = t;
        }
        int clipped = pipeline_count_clips(p, low, high, b->accel_raw + 3 * k, t, &last_clip);
        if (b->gyro_rad_s != NULL) pipeline_fusion_sample(p, b, k, m, clipped);
        if (!started && finite) {
            pipeline_start_filter(p, m);
            started = p->filter_started;
        }
        intake_view *view = views + (k - j);
        view->last_nonfinite_ns = last_nonfinite;
        view->last_clip_ns = last_clip;
        view->filter_started = started;
        if (!started) continue;
        if (first == end) first = k;
        held[k - j][0] = hold[0], held[k - j][1] = hold[1], held[k - j][2] = hold[2];
        if (out->filter_input != NULL) memcpy(out->filter_input + 3 * out->filter_inputs++, hold, sizeof hold);
        samples++;
        if (hop > 0 && samples >= p->analysis_first && samples % hop == 0) {
            out->analysis_due = 1;
            end = k + 1;
            break;
        }
    }
    memcpy(p->hold, hold, sizeof hold);
    p->have_hold = have_hold;
    p->last_nonfinite_ns = last_nonfinite, p->last_clip_ns = last_clip, p->filter_samples = samples;
    *first_filtered = first;
    return end;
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
    tl_cascade_run(&p->notch, held[0], notched[0], through);
    if (through < m) memcpy(notched[through], held[through], (size_t)(m - through) * sizeof held[0]);
    if (p->notched_vibe.enabled)
        for (int64_t k = 0; k < m; k++) tl_vibe_step(&p->notched_vibe, notched[k]);
    tl_cascade_run(&p->lowpass, notched[0], filtered, m);
}

#define TL_RUN 64 /* samples each stage takes before the next stage takes them */

/** @brief The ticks among samples j..end-1 (filtered), each after the motion gate has taken the samples up to it. */
static void pipeline_ticks_run(tl_pipeline *p, const tl_block *b, int64_t j, int64_t end, const intake_view *views,
                               tl_output *out) {
    double unit[TL_RUN][3];
    int finite[TL_RUN];
    int gate = p->motion.ring != NULL;
    if (gate)
        tl_motion_units(out->filtered + 3 * j, end - j, unit, finite);
    int64_t next_tick = tick_start_after(p, p->last_tick_index);
    for (int64_t k = j; k < end;) {
        int64_t stop = k; /* the next sample that starts a tick, or end */
        while (stop < end && b->t_mono_ns[stop] < next_tick) stop++;
        int64_t upto = stop < end ? stop + 1 : end;
        if (gate) tl_motion_push_run(&p->motion, (const double(*)[3])unit + (k - j), finite + (k - j), upto - k);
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
    if (start == 0) { /* a new block: its counts start at zero (a call after an analysis adds to them) */
        out->ticks = out->filter_inputs = 0;
        memset(out->reason_count, 0, sizeof out->reason_count);
    }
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
        int64_t first_filtered;
        end = pipeline_intake_run(p, b, j, end, views, held, &first_filtered, out);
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
