/* The stages' runs over many samples, shared by filters.c and pipeline.c (not part of the cffi declarations). */
#ifndef TILTLINK_STAGES_H
#define TILTLINK_STAGES_H
#include "tilt.h"

/** @brief m samples (m, 3) through the cascade, section by section; y may not overlap x. */
void tl_cascade_run(tl_cascade *c, const double *x, double *y, int64_t m);

/** @brief m unit vectors (tl_motion_units') into the motion gate's ring and its window sum. */
void tl_motion_push_run(tl_motion *g, const double (*u)[3], const int *finite, int64_t m);

/** @brief The unit vectors u = m / |m| of m filtered samples, finite[k] = 1, or (0, 0, 0) and 0 when not finite. */
void tl_motion_units(const double *filtered, int64_t m, double (*u)[3], int *finite);

#endif
