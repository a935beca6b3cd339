/* drivers/timing.py's ClockMap in C (kernel.h): a read event's bookkeeping and the mapping of device seconds
 * to host monotonic ns. The fit itself (least squares over the bins) stays in numpy, run when observe asks. */
#include "kernel.h"

#include <math.h>

/** @brief Python's float floor division a // b (b > 0), as float_floor_div computes it. */
static double floor_divide(double a, double b) {
    double mod = fmod(a, b);
    double div = (a - mod) / b;
    if (mod != 0.0 && (b < 0.0) != (mod < 0.0)) div -= 1.0;
    double whole = floor(div);
    if (div - whole > 0.5) whole += 1.0;
    return div != 0.0 ? whole : copysign(0.0, a / b);
}

/** @brief A closed bin's least delayed event into the window, stored twice over (the oldest leaves when full). */
static void close_bin(tl_clock_map *clock, double d, double h) {
    int64_t bins = clock->bins, slot;
    if (clock->count < bins) {
        slot = (clock->head + clock->count) % bins;
        clock->count++;
    } else {
        slot = clock->head;
        clock->head = (clock->head + 1) % bins;
    }
    clock->device_buf[slot] = clock->device_buf[slot + bins] = d;
    clock->host_buf[slot] = clock->host_buf[slot + bins] = h;
}

/** @brief ClockMap.observe's bookkeeping for one read event; returns 1 when the fit must run (a bin closed, or
 * fewer than 3 closed), else lowers the offset to a read that beats the fit and returns 0. */
int tl_clock_observe(tl_clock_map *clock, double device_s, int64_t host_ns) {
    if (!clock->has_host0) {
        clock->has_host0 = 1;
        clock->host0_ns = host_ns;
        clock->device0_s = device_s;
    }
    double d = device_s - clock->device0_s;
    double h = (double)(host_ns - clock->host0_ns) / 1e9;
    int64_t index = (int64_t)floor_divide(h, clock->bin_s);
    int closed = 0;
    if (index != clock->current_bin) {
        if (clock->has_current) {
            close_bin(clock, clock->current_d, clock->current_h);
            closed = 1;
        }
        clock->has_current = 1;
        clock->current_d = d;
        clock->current_h = h;
        clock->current_bin = index;
    } else if (h - d < clock->current_h - clock->current_d) {
        clock->current_d = d;
        clock->current_h = h;
    }
    if (closed || clock->count < 3) return 1; /* refit once per bin (at start-up, on every read) */
    double beaten = h - clock->skew * d;      /* between refits, only a read that beats the fit lowers the offset */
    if (beaten < clock->offset_s) clock->offset_s = beaten;
    return 0;
}

/** @brief ClockMap.to_host_ns: n device seconds to host ns in t, slewed onto the times handed out, strictly
 * increasing across calls, moved back to end at not_after_ns if later (scratch: n doubles). */
void tl_clock_to_host_ns(tl_clock_map *clock, const double *device_s, int64_t n, int has_not_after,
                         int64_t not_after_ns, double *scratch, int64_t *t) {
    if (n <= 0) return;
    double skew = clock->skew, *pure = scratch, lowest = INFINITY;
    for (int64_t i = 0; i < n; i++) {
        double d = device_s[i] - clock->device0_s;
        scratch[i] = d;
        if (!isnan(lowest) && (isnan(d) || d < lowest)) lowest = d; /* np.minimum.reduce: NaN wins */
    }
    double d0 = scratch[0], d_last = scratch[n - 1];
    if (clock->has_last_device && clock->has_last_emitted) {
        double last = clock->last_device_s;
        double carry = clock->last_emitted_s + skew * (d0 - last) - (skew * d0 + clock->offset_s);
        if (fabs(carry) - clock->slew * (skew * (lowest - last)) > 0.0) {
            double sign = carry > 0 ? 1.0 : carry < 0 ? -1.0 : 0.0;
            for (int64_t i = 0; i < n; i++) {
                double d = scratch[i], decay = fabs(carry) - clock->slew * (skew * (d - last));
                decay = decay > 0.0 || isnan(decay) ? decay : 0.0; /* np.maximum(x, 0.0): NaN wins */
                pure[i] = skew * d + clock->offset_s + sign * decay;
            }
        } else {
            for (int64_t i = 0; i < n; i++) pure[i] = skew * scratch[i] + clock->offset_s;
        }
    } else {
        for (int64_t i = 0; i < n; i++) pure[i] = skew * scratch[i] + clock->offset_s;
    }
    clock->has_last_emitted = 1;
    clock->last_emitted_s = pure[n - 1];
    for (int64_t i = 0; i < n; i++) t[i] = (int64_t)rint(pure[i] * 1e9) + clock->host0_ns;
    if (has_not_after && t[n - 1] > not_after_ns) { /* the block moved back: its last sample at the read */
        int64_t back = t[n - 1] - not_after_ns;
        for (int64_t i = 0; i < n; i++) t[i] -= back;
        clock->last_emitted_s = (double)(t[n - 1] - clock->host0_ns) / 1e9; /* the next block slews on from there */
    }
    /* Strictly increasing, within the block and after the last sample handed out: t - i made non-decreasing
     * from last_ns + 1 on. */
    int64_t floor_ns = clock->has_last_ns ? clock->last_ns + 1 : INT64_MIN, running = INT64_MIN;
    for (int64_t i = 0; i < n; i++) {
        int64_t v = t[i] - i;
        if (i == 0 && v < floor_ns) v = floor_ns;
        if (v > running) running = v;
        t[i] = running + i;
    }
    clock->has_last_device = 1;
    clock->last_device_s = d_last;
    clock->has_last_ns = 1;
    clock->last_ns = t[n - 1];
}
