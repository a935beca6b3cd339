/* The serial bridge's binary frames to numbers, a whole read in one call (kernel.h): sync search,
 * resync after noise, length, CRC-16/CCITT-FALSE, every frame kind (drivers/PROTOCOL.md). */
#include "kernel.h"

#include <math.h>
#include <string.h>

/* ================================================================ binary frames (the serial bridge's, PROTOCOL.md) */

/** @brief CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0) of n bytes; "123456789" -> 0x29B1. */
uint16_t tl_crc16_ccitt_false(const uint8_t *data, int64_t n) {
    uint16_t crc = 0xFFFF;
    for (int64_t i = 0; i < n; i++) { /* a byte at a time: x^16 + x^12 + x^5 + 1 as shifts of the top nibble */
        uint16_t x = (uint16_t)((crc >> 8) ^ data[i]);
        x ^= x >> 4;
        crc = (uint16_t)((crc << 8) ^ (x << 12) ^ (x << 5) ^ x);
    }
    return crc;
}

/** @brief A frame's payload length -> 1 with a temperature, 2 with a gyro, 4 with 32-bit axes; -1 unknown. */
static int binary_frame_kind(int length) {
    switch (length) {
        case 12: return 0;
        case 14: return 1;
        case 18: return 4;
        case 20: return 5;
        case 19: return 2;
        case 21: return 3;
        case 25: return 6;
        case 27: return 7;
        default: return -1;
    }
}

#define TL_GYRO_FRAME_TYPE 0x47 /* 'G': a gyro frame's first payload byte */

enum { CANDIDATE_NONE, CANDIDATE_PENDING, CANDIDATE_VALID, CANDIDATE_BAD };

static int64_t read_le(const uint8_t *p, int bytes) {
    uint64_t v = 0;
    for (int i = bytes - 1; i >= 0; i--) v = (v << 8) | p[i];
    return (int64_t)v;
}

/** @brief What the sync pattern at buf[k] starts: no frame (an unknown length, or an odd one without the
 * type byte), an incomplete one (*end past len), a frame whose CRC holds, or one whose CRC fails. */
static int candidate_at(const uint8_t *buf, int64_t len, int64_t k, int64_t *end) {
    if (k + 2 >= len) return CANDIDATE_PENDING; /* no length byte yet */
    int length = buf[k + 2], kind = binary_frame_kind(length);
    if (kind < 0 || ((kind & 2) && k + 3 < len && buf[k + 3] != TL_GYRO_FRAME_TYPE)) return CANDIDATE_NONE;
    *end = k + 5 + length;
    if (*end > len) return CANDIDATE_PENDING;
    uint16_t received = (uint16_t)read_le(buf + k + 3 + length, 2);
    return tl_crc16_ccitt_false(buf + k + 2, length + 1) == received ? CANDIDATE_VALID : CANDIDATE_BAD;
}

static int sync_at(const uint8_t *buf, int64_t len, int64_t k) {
    return k + 1 < len && buf[k] == 0xA5 && buf[k + 1] == 0x5A;
}

/** @brief The fields of the valid frame at `frame` (sync bytes first) into row j; temp_c, gyro NaN if it has none. */
static void frame_fields(const uint8_t *frame, int64_t j, int64_t *seq, int64_t *t_us, double *raw, double *temp_c,
                         double *gyro, int64_t *counts) {
    int kind = binary_frame_kind(frame[2]), with_gyro = kind & 2, width = (kind & 4) ? 4 : 2;
    const uint8_t *p = frame + 3 + (with_gyro ? 1 : 0);
    seq[j] = read_le(p, 2);
    t_us[j] = read_le(p + 2, 4);
    for (int a = 0; a < 3; a++) {
        int64_t v = read_le(p + 6 + a * width, width);
        raw[3 * j + a] = (double)(width == 2 ? (int16_t)v : (int32_t)v);
    }
    p += 6 + 3 * width;
    for (int a = 0; a < 3; a++) gyro[3 * j + a] = with_gyro ? (double)(int16_t)read_le(p + 2 * a, 2) : NAN;
    if (with_gyro) p += 6;
    temp_c[j] = (kind & 1) ? (double)(int16_t)read_le(p, 2) / 100.0 : NAN;
    counts[3] += (kind & 1) != 0;
    counts[4] += with_gyro != 0;
}

/** @brief Every valid binary frame in buf (drivers/PROTOCOL.md), in order, and what is left for the next read.
 *
 * Every A5 5A is a candidate. One with a known length (the type byte 'G' for an odd one) and the
 * bytes for it is a frame when its CRC holds, a bad frame when not. A frame is taken unless it
 * starts inside an earlier frame whose CRC held (taken or not); a bad frame overlapping a taken
 * one was a false sync, not a bad frame. The read stops before an incomplete candidate after the
 * last frame taken, or before a lone A5 at the end; a bad frame reaching past that point is kept
 * with it, to be judged with the next bytes. Writes each frame's fields (temp_c and gyro NaN in
 * frames without them) and counts: [0] the bytes consumed, [1] the noise bytes among them (in no
 * frame taken), [2] the bad frames among them, [3] frames with a temperature, [4] with a gyro.
 * Returns the frames, or -1 when more than max_frames (len / 17 + 1 is always enough).
 */
int64_t tl_parse_binary_frames(const uint8_t *buf, int64_t len, int64_t max_frames, int64_t *seq, int64_t *t_us,
                               double *raw, double *temp_c, double *gyro, int64_t *counts) {
    int64_t frames = 0, kept_bytes = 0, bad = 0, valid_end = -1, last_end = 0, first_pending = -1;
    int64_t open_bad[32]; /* ends of bad frames a later frame may yet overlap (sync patterns are >= 2 bytes apart) */
    int n_open = 0;
    for (int k = 0; k < 5; k++) counts[k] = 0;
    for (int64_t k = 0; k + 1 < len; k++) {
        const uint8_t *next = memchr(buf + k, 0xA5, (size_t)(len - 1 - k));
        if (next == NULL) break;
        k = next - buf;
        if (buf[k + 1] != 0x5A) continue;
        int w = 0;
        for (int q = 0; q < n_open; q++) {
            if (open_bad[q] <= k)
                bad++; /* no frame can overlap it any more */
            else
                open_bad[w++] = open_bad[q];
        }
        n_open = w;
        int64_t end = 0;
        switch (candidate_at(buf, len, k, &end)) {
            case CANDIDATE_VALID:
                if (k >= valid_end) {
                    if (frames >= max_frames) return -1;
                    frame_fields(buf + k, frames++, seq, t_us, raw, temp_c, gyro, counts);
                    kept_bytes += end - k;
                    last_end = end;
                    n_open = 0; /* the open bad frames all overlap this one: false syncs */
                    first_pending = -1;
                }
                if (end > valid_end) valid_end = end;
                break;
            case CANDIDATE_BAD:
                if (k >= last_end) open_bad[n_open++] = end; /* else inside the last frame taken: a false sync */
                break;
            case CANDIDATE_PENDING:
                if (k >= last_end && first_pending < 0) first_pending = k;
                break;
            default:
                break;
        }
    }
    bad += n_open;
    int64_t consumed = first_pending >= 0 ? first_pending
                       : (len > 0 && buf[len - 1] == 0xA5 && len - 1 >= last_end) ? len - 1
                                                                                   : len;
    /* A bad frame reaching past the cut is kept too, and so is one reaching past that one's start. */
    for (int64_t k = consumed - 1; k >= last_end; k--) {
        int64_t end = 0;
        if (sync_at(buf, len, k) && candidate_at(buf, len, k, &end) == CANDIDATE_BAD && end > consumed) consumed = k;
    }
    for (int64_t k = consumed; k + 1 < len; k++) { /* bad frames kept for the next read count with it */
        int64_t end = 0;
        if (sync_at(buf, len, k) && candidate_at(buf, len, k, &end) == CANDIDATE_BAD) bad--;
    }
    counts[0] = consumed;
    counts[1] = consumed - kept_bytes;
    counts[2] = bad;
    return frames;
}

