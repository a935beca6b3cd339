/* The stages' runs over many samples, shared by filters.c and pipeline.c (not part of the cffi declarations). */
#ifndef TILTLINK_STAGES_H
#define TILTLINK_STAGES_H
#include "tilt.h"

/** @brief m samples (m, 3) through the cascade, section by section; y may not overlap x. */
void tl_cascade_run(tl_cascade *c, const double *x, double *y, int64_t m);

/** @brief m unit vectors (motion_unit's) into the motion gate's ring and its window sum. */
void tl_motion_push_run(tl_motion *g, const double (*u)[3], const int *finite, int64_t m);

/** @brief The unit vector of one filtered sample (0, 0, 0 when not finite); 1 when finite. */
static inline int motion_unit(const double *filtered, double *u) {
    double norm = norm3(filtered);
    u[0] = filtered[0] / norm, u[1] = filtered[1] / norm, u[2] = filtered[2] / norm;
    if (finite3(u)) return 1;
    u[0] = u[1] = u[2] = 0.0;
    return 0;
}

#endif
