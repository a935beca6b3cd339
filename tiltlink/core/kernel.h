/* tiltlink's per-sample and per-tick work (docs/design.md §6): one C implementation.
 *
 * Every stage has the same shape: a settings struct (coefficients, units in the names), a state
 * struct, a process function for one sample or tick, and a reset. Python designs the coefficients
 * and owns the tl_pipeline struct; tl_pipeline_process runs a block.
 * This header is also the cffi cdef (lines starting with '#' are dropped there), so array sizes
 * are literal numbers: 3 axes, TL_MAX_SECTIONS = 40, TL_MAX_TEMP_TERMS = 4, TL_MAX_FUSION_STAGES = 8.
 */
#ifndef TILTLINK_KERNEL_H
#define TILTLINK_KERNEL_H
#include <stdint.h>

/* Validity reasons, in the order they are checked (tiltlink.samples.REASONS). A new reason is one
 * entry here (before TL_REASONS), one check in tick_reason, one name in Python's list. */
enum {
    TL_VALID = 0,
    TL_NONFINITE = 1,
    TL_CLIPPED = 2,
    TL_NORM_LOW = 3,
    TL_NORM_HIGH = 4,
    TL_STARTING = 5,        /* no filtered sample yet (the start-up rule), or the motion window not yet full */
    TL_MOVING = 6,          /* the motion gate (beyond the paper, docs/design.md §3) */
    TL_GYRO_SATURATED = 7,  /* the fused estimator (tl_fusion): the gyro reached its full scale */
    TL_NOT_CONVERGED = 8,   /* ... no rest seen yet and not settle_s since start */
    TL_ACCEL_UNTRUSTED = 9, /* ... no usable accelerometer sample for longer than gyro_hold_s */
    TL_AIRBORNE = 10,       /* accel-only tick while the autopilot says the vehicle flies (ticks.airborne) */
    TL_REASONS = 11
};

/* Columns of a tick row (tl_output.tick_float). */
enum {
    TL_TICK_M = 0,          /* mx, my, mz: filtered (and lag-compensated) m, tilt frame, g */
    TL_TICK_PITCH_DEG = 3,  /* eq. 11 alpha3 */
    TL_TICK_ROLL_DEG = 4,   /* eq. 12 beta3 */
    TL_TICK_MAV_ROLL = 5,   /* docs/design.md §5 phi, rad */
    TL_TICK_MAV_PITCH = 6,  /* eq. 9 alpha2 = theta, rad */
    TL_TICK_QUAT = 7,       /* w, x, y, z */
    TL_TICK_RATE = 11,      /* FRD body rate perpendicular to gravity, rad/s */
    TL_TICK_NORM = 14,      /* |m| before the lag compensation (eq. 13) */
    TL_TICK_FLOATS = 15
};

/* ---- calibration: eq. 8 or the full model m = T ((U - a(temp)) / (b s(temp))) ---- */
typedef struct {
    double offset[3];             /* a, driver unit */
    double gain[3];               /* b, driver unit per g */
    double misalignment[3][3];    /* T, dimensionless */
    double temp_ref_c;
    int temp_terms;               /* K: columns of the temperature polynomials (0: none) */
    double offset_temp[3][4];     /* c[i][k]: coefficient of (temp - ref)^(k+1), driver unit */
    double gain_temp[3][4];       /* d[i][k]: the same for s - 1 */
    int paper_eq8;                /* T == I: eq. 8 without the matrix */
} tl_calibration;

/* ---- a cascade of biquads (transposed direct form II per section, as scipy's sosfilt) ---- */
typedef struct {
    int sections;                 /* 0: the cascade is a pass-through */
    double sos[40][6];            /* b0 b1 b2 a0 a1 a2 per section, a0 = 1 */
    double zi_unit[40][2];        /* the state settled on a unit input (sosfilt_zi) */
} tl_cascade_settings;

typedef struct {
    tl_cascade_settings settings;
    int started;
    double z[3][40][2];
    double x_prev[3];             /* the last two inputs: the direct-form-I history for a change */
    double x_last[3];
    double y_last[3];
} tl_cascade;

/* ---- VIBE (ArduPilot): sample minus a 5 Hz floor, squared, 2 Hz smoothing, square root ---- */
typedef struct {
    double floor_alpha;           /* first-order low-pass gains dt / (dt + 1 / (2 pi fc)) */
    double smooth_alpha;
} tl_vibe_settings;

typedef struct {
    tl_vibe_settings settings;
    int enabled;
    int started;
    double z_floor[3];
    double z_smooth[3];
    double level_m_s2[3];         /* after the last sample */
} tl_vibe;

/* ---- the rate Kalman filter: constant velocity on m, the same 2-state filter on each axis ---- */
typedef struct {
    double process_var;           /* process_noise^2 */
    double measurement_var;       /* measurement_noise^2 */
} tl_rates_settings;

typedef struct {
    tl_rates_settings settings;
    int started;
    int have_dt;
    double dt_s;                  /* the tick interval F and Q were made for */
    double q11, q12, q22;
    double m[3], v[3];            /* state: m and dm/dt, tilt frame */
    double p11, p12, p22;         /* covariance, the same 2 x 2 block on each axis */
} tl_rates;

/* ---- a first-order low-pass over ticks (lag compensation's rate and delay followers) ---- */
typedef struct {
    double alpha;                 /* 0: off (the input as is) */
    int started;
    double z[3];
} tl_follower;

/* ---- lag compensation ---- */
typedef struct {
    int enabled;
    double limit_rad;
    double deadband_rad_s;
    int64_t settle_ns;            /* valid ticks this long before predicting */
} tl_lag_settings;

/* ---- gyro fusion: the specific force low-passed in the gyro-propagated frame (docs/design.md §8) ---- */
typedef struct {
    int stages;                   /* first-order stages of the low-pass, 1..8 */
    double tau_s;                 /* time scale of the low-pass, s (each stage tau_s / stages) */
    double tau_rest_s;            /* ... while at rest, s */
    double rest_gyro_rad_s;       /* rest: rate and rate spread below this, rad/s */
    double rest_accel_g;          /* rest: specific-force spread below this, g */
    double rest_filter_tau_s;     /* time constant of the rest test's low-passes, s */
    double rest_min_s;            /* rest must last this long before the bias is learnt, s */
    double bias_tau_rest_s;       /* time constant of the bias at rest, s */
    double bias_tau_motion_s;     /* time constant of the bias in motion, s (0: off) */
    double bias_motion_max_rate_rad_s; /* the bias is learnt in motion only below this rate, rad/s */
    double gyro_range_rad_s;      /* the gyro's full scale, rad/s */
    double accel_range_g;         /* the accelerometer's full scale, g */
    double settle_s;              /* convergence time after start or saturation, s */
    double gyro_hold_s;           /* longest gyro-only stretch still valid, s */
    double initial_bias_rad_s[3]; /* tilt frame */
    double delay_s;               /* the samples' age: the output is turned on by the rate over this long, s */
} tl_fusion_settings;

typedef struct {
    tl_fusion_settings settings;
    int started;
    double stage[8][3];           /* the low-pass stages, tilt frame, g */
    double t_last_s;
    double bias_rad_s[3];         /* tilt frame */
    double gyro_lp[3];            /* the rest test's low-passes */
    double accel_lp[3];
    double rest_pre[4][3];        /* the rest test's vibration pre-filter: gyro stage 1, 2; accel stage 1, 2 */
    double rest_s;                /* how long the rest test has passed */
    int64_t rest_n;               /* samples since rest was declared */
    double bias_back[2][3];       /* the bias at the last check but one, and at the last (tilt frame) */
    double check_s;               /* time at rest since the last check, s */
    double t_start_s;
    double accel_s;               /* time corrected by the accelerometer since the start, s */
    int converged;
    double t_saturated_s;
    double t_accel_s;             /* the last usable accelerometer sample */
    int at_rest;
    /* after the last sample */
    double up[3];                 /* gravity direction ("up", unit), tilt frame */
    double rate_rad_s[3];         /* bias-corrected rate, tilt frame */
    int reason;                   /* TL_VALID, TL_NONFINITE, TL_GYRO_SATURATED, TL_NOT_CONVERGED, TL_ACCEL_UNTRUSTED */
} tl_fusion;
/* ---- the motion gate (beyond the paper, docs/design.md §3): the spread of the filtered unit vectors ----
 * u = m / |m| of each filtered sample goes into a ring; the window's sum is kept running and
 * recomputed from the ring every `window` samples (no drift over hours). Non-finite u is stored as 0
 * and closes the window until `window` finite samples follow. The ring is the caller's memory. */
typedef struct {
    int enabled;                  /* 0: the statistic is kept, the gate never rejects */
    int64_t window;               /* n = round(motion_window_s fs), 1..capacity */
    double max_deg;               /* a tick is `moving` unless motion_deg < max_deg */
} tl_motion_settings;

typedef struct {
    tl_motion_settings settings;
    double *ring;                 /* (capacity, 3) unit vectors */
    int64_t capacity;
    int64_t head;                 /* the next slot written */
    int64_t finite_run;           /* finite samples since the last non-finite one (or the reset) */
    int64_t since_resum;
    int filled;                   /* the window has been full of finite samples since the reset */
    double sum[3];                /* the sum of the window's last `window` ring entries */
} tl_motion;

/* ---- the tick grid and the validity of a tick ---- */
typedef struct {
    int64_t period_ns;
    int64_t origin_ns;
    double delta_u;               /* eq. 13 */
    int64_t clip_holdoff_ns;      /* a clipped sample rejects ticks this long */
    int airborne;                 /* 1: the vehicle flies, accel-only ticks are TL_AIRBORNE (fused ones exempt) */
} tl_tick_settings;

typedef struct {
    tl_calibration calibration;
    double mount[3][3];           /* m_tilt = R m_sensor (mount and trim) */
    tl_cascade notch;             /* the tracked notches (0 sections: off) */
    tl_cascade lowpass;
    tl_vibe vibe;                 /* VIBE of the unfiltered samples (the report) */
    tl_vibe notched_vibe;         /* VIBE after the notches (the adaptive cutoff) */
    tl_rates rates;
    tl_follower rate_follower;
    tl_follower delay_follower;
    tl_lag_settings lag;
    tl_tick_settings ticks;
    double delay_s;               /* the filter chain's group delay at DC now */
    int64_t analysis_hop;         /* filter samples between analyses (0: none) */
    int64_t analysis_first;       /* the first analysis after this many filter samples */
    int start_samples;            /* the filter starts settled on the median of this many finite samples (1..5) */
    /* state */
    int64_t filter_samples;       /* samples the filter has taken (non-finite ones held) */
    int filter_started;
    int start_count;
    double start_run[5][3];       /* the first finite tilt-frame samples, until the filter starts */
    int have_hold;
    double hold[3];               /* last finite tilt-frame sample */
    int64_t last_nonfinite_ns;
    int64_t last_clip_ns;
    int64_t last_tick_index;
    int have_last_tick;
    int64_t last_tick_ns;
    int have_last_invalid;
    int64_t last_invalid_tick_ns;
    /* diagnostics */
    int64_t clip_count[3];        /* samples at or beyond the rails, per sensor axis */
    int64_t clip_total;           /* samples with any axis there */
    int have_last_valid;
    double last_valid_pitch_deg;
    double last_valid_roll_deg;
    /* gyro fusion (docs/design.md §8): per sample when a block carries gyro samples */
    tl_fusion fusion;
    int fusion_in_use;            /* this block's ticks come from the fused estimate */
    int have_fusion_epoch;
    int64_t fusion_epoch_ns;      /* the fused estimator's clock is seconds since this sample */
    tl_motion motion;             /* the motion gate (beyond the paper) */
} tl_pipeline;

typedef struct {
    int64_t n;
    const int64_t *t_mono_ns;     /* (n,) */
    const double *accel_raw;      /* (n, 3) driver unit, sensor frame */
    const double *temp_c;         /* (n,) or NULL */
    double range_low[3];
    double range_high[3];
    const double *gyro_rad_s;     /* (n, 3) rad/s, sensor frame, or NULL (accel-only) */
} tl_block;

typedef struct {
    double *m_tilt;               /* (n, 3) normalised and mounted, before the filter */
    double *filtered;             /* (n, 3) after the low-pass (NaN before the first finite sample) */
    double *filter_input;         /* (n, 3) the samples the filter took (held), or NULL */
    int64_t *tick_t_ns;           /* (max_ticks,) */
    int8_t *tick_reason;          /* (max_ticks,) */
    double *tick_float;           /* (max_ticks, TL_TICK_FLOATS) */
    int64_t max_ticks;
    /* written by tl_pipeline_process (ticks, filter_inputs and reason_count zeroed by a call with start 0) */
    int64_t consumed;             /* block samples processed (up to an analysis) */
    int64_t ticks;
    int64_t filter_inputs;
    int analysis_due;
    int64_t reason_count[11];     /* TL_REASONS */
    double *tick_motion_deg;      /* (max_ticks,) the motion gate's statistic at each tick, or NULL */
} tl_output;

/* The pipeline */
void tl_pipeline_reset(tl_pipeline *p);
int64_t tl_pipeline_tick_bound(const tl_pipeline *p, const int64_t *t_mono_ns, int64_t n);
void tl_pipeline_process(tl_pipeline *p, const tl_block *block, int64_t start, tl_output *out);
void tl_pipeline_transform(tl_pipeline *p, const double *matrix);

/* The stages, one shape each */
void tl_cascade_reset(tl_cascade *c);
void tl_cascade_step(tl_cascade *c, const double *x, double *y);
void tl_cascade_start_settled(tl_cascade *c, const double *value);
void tl_cascade_change(tl_cascade *c, const tl_cascade_settings *settings);
void tl_cascade_transform(tl_cascade *c, const double *matrix);
void tl_vibe_reset(tl_vibe *v);
void tl_vibe_step(tl_vibe *v, const double *x);
void tl_rates_reset(tl_rates *r);
void tl_rates_step(tl_rates *r, double dt_s, const double *z, int valid, double *rate_frd);
void tl_follower_reset(tl_follower *f);
void tl_follower_step(tl_follower *f, const double *x, double *y, int channels);
void tl_fusion_reset(tl_fusion *f);
int tl_fusion_step(tl_fusion *f, double t_s, const double *accel_g, const double *gyro_rad_s, int trusted);
void tl_fusion_transform(tl_fusion *f, const double *matrix);
void tl_fusion_process(tl_fusion *f, const double *t_s, const double *accel_g, const double *gyro_rad_s,
                       const int8_t *trusted, int64_t n, double *up, double *rate_rad_s, int8_t *reason);
void tl_motion_reset(tl_motion *g);
void tl_motion_step(tl_motion *g, const double *filtered);
double tl_motion_deg(const tl_motion *g);
void tl_motion_resize(tl_motion *g, double *ring, int64_t capacity, int64_t window);
void tl_motion_transform(tl_motion *g, const double *matrix);

/* The tilt math on arrays of samples (tiltlink.tilt, tiltlink.calibration) */
void tl_calibrate(const tl_calibration *calibration, const double *accel_raw, const double *temp_c, int64_t n,
                  double *m_sensor);
void tl_quaternion(const double *roll_rad, const double *pitch_rad, int64_t n, double *quaternion);
void tl_tilt_angles(const double *m_tilt, int64_t n, double *pitch_deg, double *roll_deg,
                    double *mav_roll_rad, double *mav_pitch_rad, double *quaternion);
void tl_predict_forward(double *m_tilt, const double *rate_frd, const double *tau_s, int64_t n,
                        const tl_lag_settings *settings);
void tl_tilt_reasons(const double *m_tilt, int64_t n, double delta_u, int8_t *reason);

/* The serial driver's binary frames and ascii lines (drivers/PROTOCOL.md) and counters, a whole read in one call */
uint16_t tl_crc16_ccitt_false(const uint8_t *data, int64_t n);
int64_t tl_parse_binary_frames(const uint8_t *buf, int64_t len, int64_t max_frames, int64_t *seq, int64_t *t_us,
                               double *raw, double *temp_c, double *gyro, int64_t *counts);
int64_t tl_parse_ascii_lines(const char *buf, int64_t len, int64_t columns, int64_t t_us_column, double *values,
                             int64_t max_rows, int64_t *comments, int64_t max_comments, int64_t *counts);
int64_t tl_counter_steps(const int64_t *values, int64_t n, int64_t last, int64_t modulus, int64_t *unwrapped,
                         int64_t *largest);

/* Decimal text lines, a whole read in one call: the CSV driver's plain rows (drivers/csv_decimal.py) */
int64_t tl_parse_decimal_lines(const char *buf, int64_t len, int64_t columns, double *values, int64_t max_rows);

/* The replay output rows (docs/design.md §7): time_s, then the values as Python's repr, a label text at label_at */
int64_t tl_format_rows(const int64_t *t_ns, const double *values, int64_t rows, int64_t columns, int64_t label_at,
                       const int64_t *label, const char *labels, int64_t label_width, char *out, int64_t capacity);

/* drivers/timing.py's ClockMap: a read event's bookkeeping and the mapping to host ns (the fit stays in numpy) */
typedef struct {
    double bin_s;
    int64_t bins;                 /* the window's bins; the buffers hold 2 * bins + 1 (the ring twice over, the open bin) */
    double *device_buf, *host_buf;
    int64_t head, count;          /* the closed bins' events: [head, head + count) */
    int has_current;
    double current_d, current_h;  /* the open bin's least delayed event, s since the first */
    int64_t current_bin;
    int has_host0, has_last_ns, has_last_device, has_last_emitted;
    int64_t host0_ns, last_ns;
    double device0_s, last_device_s, last_emitted_s;
    double slew, skew, offset_s;
} tl_clock_map;

int tl_clock_observe(tl_clock_map *clock, double device_s, int64_t host_ns);
void tl_clock_to_host_ns(tl_clock_map *clock, const double *device_s, int64_t n, int has_not_after,
                         int64_t not_after_ns, double *scratch, int64_t *t);

/* The serial bridge's read in one call: parsed, scaled and, without an event, timed (drivers/serial_stamps.py) */
typedef struct {
    int binary, probing, steady_path; /* steady_path 0: every read sample by sample (the tests' oracle) */
    int has_last_t_us, has_last_seq, has_last_read;
    int64_t last_t_us, last_seq, last_read_ns; /* unwrapped t_us, the sequence counter, the host time of that read */
    double jump_margin_us;                     /* a t_us step beyond the host time elapsed plus this: a clock jump */
    int64_t columns, t_us_column, temp_column; /* ascii: the fields a line has, where t_us and temp_c are (-1: none) */
    int64_t xyz_columns[3], gyro_columns[3];   /* gyro_columns[0] -1: none */
    double scale, gyro_scale;                  /* into the driver unit, into rad/s */
} tl_bridge;

enum { TL_BRIDGE_TIMED = 0, TL_BRIDGE_FIT = 1, TL_BRIDGE_EVENTS = 2 };
#define TL_BRIDGE_COUNTS 8

int64_t tl_bridge_read(tl_bridge *b, tl_clock_map *clock, const uint8_t *buf, int64_t len, int64_t host_ns,
                       double rate, int64_t most, int64_t max_comments, int64_t *ints, double *floats,
                       int64_t *counts);

#endif
