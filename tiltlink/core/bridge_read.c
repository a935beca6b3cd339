/* The serial bridge's read in one call (kernel.h): the bytes parsed (binary_frames.c, decimal_text.c), scaled, and,
 * when the read continues the last one without an event, its device times unwrapped and mapped to host ns
 * (clock_map.c). A read with an event (a repeat, a loss, a restart, a jump) or during the rate probe is left to
 * drivers/serial_stamps.py, sample by sample, on the arrays written here. */
#include "kernel.h"

#include <math.h>
#include <stddef.h>

#define TL_SEQ_MODULUS INT64_C(65536)
#define TL_T_US_MODULUS INT64_C(4294967296)

/** @brief The samples of the parsed table (n rows of b->columns) into the output columns, scaled. */
static void ascii_columns(const tl_bridge *b, const double *table, int64_t n, int64_t *t_us, double *raw,
                          double *gyro, double *temp_c) {
    int64_t w = b->columns;
    for (int64_t j = 0; j < n; j++) {
        const double *row = table + j * w;
        if (b->t_us_column >= 0) t_us[j] = (int64_t)row[b->t_us_column] % TL_T_US_MODULUS; /* [0, 2^53) integers */
        for (int a = 0; a < 3; a++) raw[3 * j + a] = row[b->xyz_columns[a]] * b->scale;
        if (b->gyro_columns[0] >= 0)
            for (int a = 0; a < 3; a++) gyro[3 * j + a] = row[b->gyro_columns[a]] * b->gyro_scale;
        if (b->temp_column >= 0) temp_c[j] = row[b->temp_column];
    }
}

/** @brief serial_stamps.BridgeStamps' steady read: TL_BRIDGE_TIMED with t_ns written, TL_BRIDGE_FIT when the
 * clock must refit before mapping device_s, TL_BRIDGE_EVENTS when a sample is not a plain next one. */
static int steady_times(tl_bridge *b, tl_clock_map *clock, const int64_t *seq, const int64_t *t_us, int64_t n,
                        int64_t host_ns, double rate, double *device_s, double *scratch, int64_t *t_ns) {
    if ((!b->binary && b->t_us_column < 0) || !b->has_last_t_us || b->probing || !b->steady_path)
        return TL_BRIDGE_EVENTS;
    int64_t largest = 0;
    if (b->binary) { /* the counter steps by one frame each time */
        if (!b->has_last_seq || tl_counter_steps(seq, n, b->last_seq, TL_SEQ_MODULUS, NULL, &largest) != 1 ||
            largest != 1)
            return TL_BRIDGE_EVENTS;
    }
    int64_t *unwrapped = t_ns; /* written over by the mapping, once device_s holds them */
    int64_t low = tl_counter_steps(t_us, n, b->last_t_us, TL_T_US_MODULUS, unwrapped, &largest);
    double elapsed_us = b->has_last_read ? (double)(host_ns - b->last_read_ns) / 1e3 : INFINITY;
    if ((double)largest > elapsed_us + b->jump_margin_us || largest >= TL_T_US_MODULUS / 2) return TL_BRIDGE_EVENTS;
    if (!b->binary) { /* no repeated line, no lost one (at most 1.5 sample periods a step) */
        if (low == 0 || rate <= 0 || rint((double)largest / (1e6 / rate)) > 1) return TL_BRIDGE_EVENTS;
    } else {
        b->last_seq = seq[n - 1];
    }
    b->has_last_read = 1;
    b->last_read_ns = host_ns;
    b->last_t_us = unwrapped[n - 1];
    for (int64_t j = 0; j < n; j++) device_s[j] = (double)unwrapped[j] / 1e6;
    if (tl_clock_observe(clock, device_s[n - 1], host_ns)) return TL_BRIDGE_FIT;
    tl_clock_to_host_ns(clock, device_s, n, 0, 0, scratch, t_ns);
    return TL_BRIDGE_TIMED;
}

int64_t tl_bridge_read(tl_bridge *b, tl_clock_map *clock, const uint8_t *buf, int64_t len, int64_t host_ns,
                       double rate, int64_t most, int64_t max_comments, int64_t *ints, double *floats,
                       int64_t *counts) {
    int64_t *seq = ints, *t_us = ints + most, *t_ns = ints + 2 * most, *comments = ints + 3 * most;
    double *raw = floats, *gyro = floats + 3 * most, *temp_c = floats + 6 * most, *device_s = floats + 7 * most;
    double *scratch = floats + 8 * most, *table = floats + 9 * most;
    int64_t n;
    for (int k = 0; k < TL_BRIDGE_COUNTS; k++) counts[k] = 0;
    if (b->binary) {
        n = tl_parse_binary_frames(buf, len, most, seq, t_us, raw, temp_c, gyro, counts);
        if (n < 0) return -1;
        for (int64_t k = 0; k < 3 * n; k++) raw[k] *= b->scale;
        if (counts[4])
            for (int64_t k = 0; k < 3 * n; k++) gyro[k] *= b->gyro_scale;
    } else {
        int64_t parsed[3];
        n = tl_parse_ascii_lines((const char *)buf, len, b->columns, b->t_us_column, table, most, comments,
                                 max_comments, parsed);
        if (n < 0) return -1;
        ascii_columns(b, table, n, t_us, raw, gyro, temp_c);
        counts[0] = parsed[2];
        counts[5] = parsed[0];
        counts[6] = parsed[1];
    }
    counts[7] = n > 0 ? steady_times(b, clock, seq, t_us, n, host_ns, rate, device_s, scratch, t_ns) : TL_BRIDGE_EVENTS;
    return n;
}
