/* The tilt math on arrays of samples (tiltlink.core.tilt, tiltlink.calibration): tilt.h's functions, one call a block. */
#include "tilt.h"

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
