/* The tilt math (Łuczak 2008 eq. 8-13, docs/design.md §2-§5): one inline function per equation, named as in
 * the paper, with the calibration model, the mount, the attitude and lag compensation. Included by the kernel's
 * C files (not part of the cffi declarations); tilt.c runs these on arrays. */
#ifndef TILTLINK_TILT_H
#define TILTLINK_TILT_H
#include "kernel.h"

#include <math.h>
#include <stddef.h>

#define TL_PI 3.14159265358979323846
#define TL_DEG_PER_RAD (180.0 / TL_PI)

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

/** @brief sqrt(a^2 + b^2) as hypot gives it, for less: a square root where the squares neither overflow nor
 * underflow, else hypot (which also keeps hypot(inf, nan) = inf). */
static inline double root_sum_squares(double a, double b) {
    double r = sqrt(a * a + b * b);
    return (r < 0x1p500 && r > 0x1p-500) ? r : hypot(a, b);
}

/** @brief Paper eq. 9-10: alpha2 = atan(mx / sqrt(my^2 + mz^2)), beta2 = atan(my / sqrt(mx^2 + mz^2)), rad;
 * r_yz = sqrt(my^2 + mz^2), which the quaternion reuses. (atan2 of a non-negative second argument is the
 * paper's atan, and is defined at a zero root.) */
static inline void luczak_eq9_10(const double *m, double *alpha2, double *beta2, double *r_yz) {
    *r_yz = root_sum_squares(m[1], m[2]);
    *alpha2 = atan2(m[0], *r_yz);
    *beta2 = atan2(m[1], root_sum_squares(m[0], m[2]));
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

/** @brief The same quaternion from m itself, for roll = atan2(my, mz) and pitch = atan2(mx, r_yz): the half
 * angles' cosines and sines from the full angles' (cos = mz / r_yz, ...) by the half-angle formulas, the
 * larger of each pair by its square root and the other from sin x = 2 sin(x/2) cos(x/2) (no cancellation).
 * Where the angles are not those of a direction (my = mz = 0, or m not finite), from the angles. */
static inline void zero_yaw_quaternion_of(const double *m, double r_yz, double roll_rad, double pitch_rad, double *q) {
    double mx = m[0], my = m[1], mz = m[2], n = root_sum_squares(mx, r_yz);
    if (!(r_yz > 0.0) || !(n < INFINITY)) {
        zero_yaw_quaternion(roll_rad, pitch_rad, q);
        return;
    }
    double cr, sr, cp = sqrt((n + r_yz) / (2.0 * n)), sp = mx / (2.0 * n * cp); /* |pitch| <= 90: cos >= 0 */
    if (mz >= 0.0) {
        cr = sqrt((r_yz + mz) / (2.0 * r_yz));
        sr = my / (2.0 * r_yz * cr);
    } else { /* |roll| > 90: the sign of the half angle is roll's (+180 where atan2 gives -180, mav_roll_rad) */
        sr = sqrt((r_yz - mz) / (2.0 * r_yz));
        if (roll_rad < 0.0) sr = -sr;
        cr = my / (2.0 * r_yz * sr);
    }
    q[0] = cr * cp;
    q[1] = sr * cp;
    q[2] = cr * sp;
    q[3] = -sr * sp;
}

/** @brief eq. 9-12 and the attitude of one m: pitch_deg, roll_deg, mav roll and pitch (rad), quaternion. */
static inline void tilt_attitude(const double *m, double *pitch_deg, double *roll_deg, double *roll_rad, double *pitch_rad,
                                 double *q) {
    double alpha2, beta2, r_yz;
    luczak_eq9_10(m, &alpha2, &beta2, &r_yz);
    *pitch_deg = luczak_eq11_12_full_range(alpha2, m[2]) * TL_DEG_PER_RAD;
    *roll_deg = luczak_eq11_12_full_range(beta2, m[2]) * TL_DEG_PER_RAD;
    *roll_rad = mav_roll_rad(m);
    *pitch_rad = alpha2;
    zero_yaw_quaternion_of(m, r_yz, *roll_rad, alpha2, q);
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
static inline void predict_forward(double *m, const double *rate_frd, double tau_s, const tl_lag_settings *s) {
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

/** @brief The calibration model of one raw sample: eq. 8, or the full model (with temperature when known). */
static inline void calibrate_sample(const tl_calibration *c, const double *u, const double *temp_c, double *m_sensor) {
    if (temp_c != NULL && c->temp_terms > 0)
        calibration_temperature_model(u, *temp_c, c, m_sensor);
    else if (c->paper_eq8)
        luczak_eq8_normalise(u, c->offset, c->gain, m_sensor);
    else
        calibration_matrix_model(u, c, m_sensor);
}

/** @brief v = A v for a row-major 3 x 3 A (a trim change on a state vector). */
static inline void map3(const double *a, double *v) {
    double x = v[0], y = v[1], z = v[2];
    for (int i = 0; i < 3; i++) v[i] = a[3 * i] * x + a[3 * i + 1] * y + a[3 * i + 2] * z;
}

#endif
