/* Bytes to numbers and back, a whole read or block in one call (kernel.h): the drivers' decimal
 * text lines (CSV, serial ascii), the serial bridge's binary frames and wrapping counters
 * (drivers/PROTOCOL.md), and the replay's output rows (docs/design.md §7). No tilt math here. */
#include "kernel.h"

#include <float.h>
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ================================================================ decimal text (the CSV and serial ascii drivers) */

#define TL_FIELD_CHARS 400 /* the CSV form: a longer field is left to the caller's general path */
#define TL_EXACT_DOUBLE_ARITHMETIC (FLT_EVAL_METHOD == 0) /* no x87 extended precision: a division rounds once */
#define TL_EXPONENT_CAP INT64_C(1000000000000) /* |exponent| beyond it: 0 or inf all the same (no overflow) */

static const double TL_POW10[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8,  1e9,  1e10, 1e11,
                                    1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/** @brief The double nearest digits[0..n) * 10^(exponent - fraction), exactly as Python's float() of the text.
 *
 * digits: ASCII '0'-'9' and at most one '.'; fraction: the digits after the '.'; mantissa: their
 * value when it fits 19 significant digits, else UINT64_MAX. Clinger's fast path (M <= 2^53 and
 * 10^k, k <= 22, are exact doubles, so one rounded product or quotient is nearest), else strtod
 * (correctly rounded, glibc) of the digits with an exponent and no '.': the locale plays no part.
 */
static double decimal_value(const char *digits, int64_t n, int64_t fraction, int64_t exponent, uint64_t mantissa) {
    int64_t power = exponent - fraction;
    if (TL_EXACT_DOUBLE_ARITHMETIC && mantissa <= (UINT64_C(1) << 53)) {
        if (power <= 0 && power >= -22) return (double)mantissa / TL_POW10[-power];
        if (power > 0 && power <= 22) return (double)mantissa * TL_POW10[power];
    }
    char stack[TL_FIELD_CHARS + 32];
    char *text = n + 32 <= (int64_t)sizeof stack ? stack : malloc((size_t)n + 32);
    if (text == NULL) return NAN; /* out of memory for a field of megabytes: not a number */
    int64_t m = 0;
    for (int64_t k = 0; k < n; k++)
        if (digits[k] != '.') text[m++] = digits[k];
    snprintf(text + m, 32, "e%" PRId64, power);
    double value = strtod(text, NULL);
    if (text != stack) free(text);
    return value;
}

static int lower_equal(const char *buf, int64_t end, int64_t i, const char *word) {
    for (; *word; word++, i++)
        if (i >= end || (buf[i] | 0x20) != *word) return 0;
    return 1;
}

/** @brief One number at buf[i..end): its value in *value and the index after it, or -1 when there is none.
 *
 * An optional sign, then digits with at most one '.' and at least one digit ("5.", ".5"). The CSV form
 * (general = 0) ends there and is at most TL_FIELD_CHARS long; the serial ascii form (general = 1,
 * drivers/PROTOCOL.md) also takes an exponent ("1.2e-3") and nan, inf, infinity in any case.
 */
static int64_t scan_number(const char *buf, int64_t i, int64_t end, int general, double *value) {
    int negative = 0;
    if (i < end && (buf[i] == '-' || buf[i] == '+')) negative = buf[i++] == '-';
    if (general && i < end && ((buf[i] | 0x20) == 'n' || (buf[i] | 0x20) == 'i')) {
        int64_t after = -1;
        if (lower_equal(buf, end, i, "nan")) {
            *value = negative ? -NAN : NAN;
            after = i + 3;
        } else if (lower_equal(buf, end, i, "inf")) {
            *value = negative ? -INFINITY : INFINITY;
            after = lower_equal(buf, end, i, "infinity") ? i + 8 : i + 3;
        }
        return after;
    }
    int64_t start = i, dot = -1;
    uint64_t mantissa = 0;
    int significant = 0; /* digits from the first non-zero one, counted up to 19 */
    for (; i < end; i++) {
        unsigned digit = (unsigned char)buf[i] - '0';
        if (digit <= 9) {
            if (significant < 19) {
                mantissa = 10 * mantissa + digit;
                significant += mantissa != 0;
            } else {
                mantissa = UINT64_MAX; /* a 20th digit: more than a 64-bit word holds, so not the fast path */
            }
        } else if (buf[i] == '.' && dot < 0) {
            dot = i;
        } else {
            break;
        }
    }
    int64_t n = i - start, exponent = 0;
    if (n == (dot >= 0) || (!general && n > TL_FIELD_CHARS)) return -1; /* no digit, or too long */
    if (general && i < end && (buf[i] | 0x20) == 'e') {
        int64_t k = i + 1;
        int exponent_negative = 0;
        if (k < end && (buf[k] == '-' || buf[k] == '+')) exponent_negative = buf[k++] == '-';
        int64_t first = k;
        for (; k < end && (unsigned)((unsigned char)buf[k] - '0') <= 9; k++)
            if (exponent < TL_EXPONENT_CAP) exponent = 10 * exponent + (buf[k] - '0');
        if (k == first) return -1; /* "1e": an exponent without digits is not a number */
        if (exponent_negative) exponent = -exponent;
        i = k;
    }
    double magnitude = decimal_value(buf + start, n, dot >= 0 ? start + n - dot - 1 : 0, exponent, mantissa);
    *value = negative ? -magnitude : magnitude;
    return i;
}

/** @brief Lines of `columns` comma-separated decimals into values, row-major: each exactly Python's float() of its field.
 *
 * A field is scan_number's CSV form. buf holds whole lines, each ending in '\n' (a '\r' just before it
 * is allowed). Returns the rows, or -1 when any line is anything else (a space, an exponent, nan, an
 * empty field, a wrong field count, more than max_rows lines): the caller then takes another path.
 */
int64_t tl_parse_decimal_lines(const char *buf, int64_t len, int64_t columns, double *values, int64_t max_rows) {
    int64_t rows = 0, i = 0;
    while (i < len) {
        if (rows >= max_rows) return -1;
        for (int64_t c = 0; c < columns; c++) {
            i = scan_number(buf, i, len, 0, &values[rows * columns + c]);
            if (i < 0) return -1;
            if (i < len && buf[i] == '\r') i++; /* only just before the line end (checked below) */
            char expected = c + 1 < columns ? ',' : '\n';
            if (i >= len || buf[i] != expected || (buf[i - 1] == '\r' && expected != '\n')) return -1;
            i++;
        }
        rows++;
    }
    return rows;
}

static int blank(char c) { return c == ' ' || c == '\t'; }

/** @brief The serial bridge's ascii lines (drivers/PROTOCOL.md): samples, comments and bad lines, a whole read.
 *
 * Takes the complete lines of buf (up to its last '\n'), each stripped of spaces, tabs and '\r' at
 * both ends: empty ones are skipped, one starting with '#' is a comment (its stripped span into
 * comments, two indices each), one of `columns` fields, each a number (scan_number's ascii form)
 * with spaces or tabs around it, is a row of values; any other is a bad line, and so is a row
 * whose column t_us_column (if >= 0) is not a sample time, an integer in [0, 2^53). counts: [0]
 * bad lines, [1] comments, [2] the bytes taken (to the last line end). Returns the rows, or -1
 * when max_rows or max_comments is too small.
 */
int64_t tl_parse_ascii_lines(const char *buf, int64_t len, int64_t columns, int64_t t_us_column, double *values,
                             int64_t max_rows, int64_t *comments, int64_t max_comments, int64_t *counts) {
    int64_t rows = 0, bad = 0, notes = 0, s = 0;
    for (;;) {
        const char *newline = memchr(buf + s, '\n', (size_t)(len - s));
        if (newline == NULL) break;
        int64_t e = newline - buf, a = s, b = e;
        s = e + 1;
        while (a < b && (blank(buf[a]) || buf[a] == '\r')) a++;
        while (b > a && (blank(buf[b - 1]) || buf[b - 1] == '\r')) b--;
        if (a == b) continue;
        if (buf[a] == '#') {
            if (notes >= max_comments) return -1;
            comments[2 * notes] = a;
            comments[2 * notes + 1] = b;
            notes++;
            continue;
        }
        if (rows >= max_rows) return -1;
        int64_t i = a, c = 0;
        for (; c < columns; c++) {
            while (i < b && blank(buf[i])) i++;
            i = scan_number(buf, i, b, 1, &values[rows * columns + c]);
            if (i < 0) break;
            while (i < b && blank(buf[i])) i++;
            if (c + 1 < columns) {
                if (i >= b || buf[i] != ',') break;
                i++;
            } else if (i != b) {
                break;
            }
        }
        double t = c == columns && t_us_column >= 0 ? values[rows * columns + t_us_column] : 0.0;
        if (c == columns && t >= 0.0 && t < 9007199254740992.0 && t == floor(t)) /* NaN fails every test */
            rows++;
        else
            bad++;
    }
    counts[0] = bad;
    counts[1] = notes;
    counts[2] = s;
    return rows;
}

/** @brief A wrapping counter's steps from the unwrapped `last`, each modulo `modulus` (forward only):
 * unwrapped[j] = last + the steps up to j. Returns the smallest step, *largest the largest (n >= 1). */
int64_t tl_counter_steps(const int64_t *values, int64_t n, int64_t last, int64_t modulus, int64_t *unwrapped,
                         int64_t *largest) {
    int64_t previous = last, total = last, low = INT64_MAX, high = INT64_MIN;
    for (int64_t j = 0; j < n; j++) {
        int64_t step = ((values[j] - previous) % modulus + modulus) % modulus;
        previous = values[j];
        total += step;
        if (unwrapped) unwrapped[j] = total;
        if (step < low) low = step;
        if (step > high) high = step;
    }
    *largest = high;
    return low;
}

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

/* ================================================================ float text (the replay output CSV) */

/* 128-bit unsigned integers as two halves (C99 has no wider type everywhere: 32-bit ARM) */
typedef struct {
    uint64_t hi, lo;
} u128;

/** @brief a b, both 64 bits, exactly. */
static u128 mul_64x64(uint64_t a, uint64_t b) {
    uint64_t a0 = a & 0xffffffffu, a1 = a >> 32, b0 = b & 0xffffffffu, b1 = b >> 32;
    uint64_t p00 = a0 * b0, p01 = a0 * b1, p10 = a1 * b0, p11 = a1 * b1;
    uint64_t middle = (p00 >> 32) + (p01 & 0xffffffffu) + (p10 & 0xffffffffu);
    u128 r = {p11 + (p01 >> 32) + (p10 >> 32) + (middle >> 32), (middle << 32) | (p00 & 0xffffffffu)};
    return r;
}

/** @brief a b for a product below 2^128. */
static u128 mul_64x128(uint64_t a, u128 b) {
    u128 r = mul_64x64(a, b.lo);
    r.hi += a * b.hi;
    return r;
}

/** @brief x >> s for 1 <= s <= 127, where the result fits 64 bits. */
static uint64_t shift_right(u128 x, int s) {
    return s >= 64 ? x.hi >> (s - 64) : (x.lo >> s) | (x.hi << (64 - s));
}

/** @brief Whether any of the low s bits of x is set (1 <= s <= 127). */
static int low_bits_set(u128 x, int s) {
    if (s < 64) return (x.lo & ((UINT64_C(1) << s) - 1)) != 0;
    return x.lo != 0 || (s > 64 && (x.hi & ((UINT64_C(1) << (s - 64)) - 1)) != 0);
}

/** @brief Bit s of x (0 <= s <= 127). */
static int bit_set(u128 x, int s) {
    return (int)((s >= 64 ? x.hi >> (s - 64) : x.lo >> s) & 1);
}

/** @brief The shortest digits that read back as x (x > 0, finite), the nearest of them to x; 0 when x is not taken.
 *
 * Exact integer arithmetic on x = m 2^e scaled by 10^j = 5^j 2^j into [10^17, 10^18): taken for
 * 1e-14 <= x < 1e16 (4m 5^j fits 128 bits). The decimals that read back as x are those within half
 * the gap to each neighbouring double, the ends included when m is even.
 */
static int shortest_digits_exact(double x, uint64_t *digits, int *decpt) {
    if (!(x >= 1e-14 && x < 1e16)) return 0;
    uint64_t bits;
    memcpy(&bits, &x, sizeof bits);
    int biased = (int)(bits >> 52 & 0x7ff);
    uint64_t fraction = bits & ((UINT64_C(1) << 52) - 1), m = fraction | (UINT64_C(1) << 52);
    int e = biased - 1075;
    int j = 17 - (int)floor(log10(x));
    int s = 2 - e - j; /* x 10^j = 4m 5^j 2^-s */
    if (j < 0 || j > 31 || s < 1 || s > 126) return 0;
    u128 scale = {0, 1};
    for (int k = 0; k < j; k++) scale = mul_64x128(5, scale);
    u128 v = mul_64x128(4 * m, scale), upper = mul_64x128(4 * m + 2, scale);
    u128 lower = mul_64x128(fraction == 0 && biased > 1 ? 4 * m - 1 : 4 * m - 2, scale);
    int even = (m & 1) == 0;
    uint64_t lo = shift_right(lower, s) + (low_bits_set(lower, s) || !even);
    uint64_t hi = shift_right(upper, s) - (!low_bits_set(upper, s) && !even);
    uint64_t vq = shift_right(v, s);
    if (vq < UINT64_C(10000000000000000) || lo > hi) return 0;
    uint64_t p = 1;
    int t = 0;
    while (t < 18) {
        uint64_t next = p * 10, multiple = (lo + next - 1) / next * next;
        if (multiple > hi) break;
        p = next;
        t++;
    }
    uint64_t below = vq / p * p, above = below + p, chosen;
    int in_below = below >= lo, in_above = above <= hi;
    if (in_below && in_above) {
        /* nearer: the sign of (v - below) - (above - v) = 2 (vq - below) - p + 2 vr / 2^s, vr = v's low s bits */
        int64_t w = (int64_t)(2 * (vq - below)) - (int64_t)p;
        int below_nearer;
        if (w >= 1 || (w == 0 && low_bits_set(v, s)))
            below_nearer = 0;
        else if (w <= -2)
            below_nearer = 1;
        else if (w == -1) {
            if (bit_set(v, s - 1) && (s == 1 || !low_bits_set(v, s - 1))) return 0; /* a tie: never for a double */
            below_nearer = !bit_set(v, s - 1);
        } else
            return 0; /* w == 0 and vr == 0: a tie */
        chosen = below_nearer ? below : above;
    } else if (in_below) {
        chosen = below;
    } else if (in_above) {
        chosen = above;
    } else {
        return 0;
    }
    uint64_t k = chosen / p;
    while (k % 10 == 0) {
        k /= 10;
        t++;
    }
    int nd = 0;
    for (uint64_t r = k; r; r /= 10) nd++;
    *digits = k;
    *decpt = nd + t - j;
    return 1;
}

/** @brief The p-digit decimal nearest x that reads back as x, if any (digits as text, trailing zeros cut); 0 if none.
 *
 * Only the two p-digit decimals around x can read back as x: printf's correctly rounded one, and when
 * that is below x, the next one above (the gap above a power of two is twice the gap below).
 */
static int digits_reading_back(double x, int p, char *digits, int *decpt) {
    char text[40], other[40], body[20];
    snprintf(text, sizeof text, "%.*e", p - 1, x); /* d[.ddd]e[+-]XX */
    int nb = 0, i = 0;
    for (; text[i] != 'e'; i++)
        if (text[i] != '.') body[nb++] = text[i];
    int exponent = atoi(text + i + 1);
    double back = strtod(text, NULL);
    int found = back == x;
    if (!found && back < x) {
        char up[20];
        memcpy(up, body, (size_t)nb);
        int c = nb - 1, up_exponent = exponent;
        while (c >= 0 && up[c] == '9') up[c--] = '0';
        if (c >= 0) {
            up[c]++;
        } else {
            up[0] = '1';
            up_exponent++;
        }
        int no = 0;
        other[no++] = up[0];
        other[no++] = '.';
        for (int q = 1; q < nb; q++) other[no++] = up[q];
        snprintf(other + no, sizeof other - (size_t)no, "e%d", up_exponent);
        if (strtod(other, NULL) == x) {
            memcpy(body, up, (size_t)nb);
            exponent = up_exponent;
            found = 1;
        }
    }
    if (!found) return 0;
    while (nb > 1 && body[nb - 1] == '0') nb--;
    memcpy(digits, body, (size_t)nb);
    *decpt = exponent + 1;
    return nb;
}

/** @brief As shortest_digits_exact for any finite x > 0, by printf and strtod (slow): digits as text, their count.
 *
 * Whether some p-digit decimal reads back as x only turns true as p grows (17 always do): a binary search.
 */
static int shortest_digits_printf(double x, char *digits, int *decpt) {
    int low = 1, high = 17;
    while (low < high) {
        int mid = (low + high) / 2, mid_decpt;
        char mid_digits[20];
        if (digits_reading_back(x, mid, mid_digits, &mid_decpt))
            high = mid;
        else
            low = mid + 1;
    }
    return digits_reading_back(x, low, digits, decpt);
}

/** @brief Python's repr(x) into out (at most 25 bytes): the shortest text that reads back as x. Returns its length. */
static int float_repr(double x, char *out) {
    if (isnan(x)) return (int)(memcpy(out, "nan", 3), 3);
    int n = 0;
    if (signbit(x)) out[n++] = '-';
    double a = fabs(x);
    if (isinf(a)) return (memcpy(out + n, "inf", 3), n + 3);
    if (a == 0.0) return (memcpy(out + n, "0.0", 3), n + 3);
    char digits[24] = "0";
    int nd = 0, decpt = 0;
    uint64_t k;
    if (shortest_digits_exact(a, &k, &decpt)) {
        char reversed[24];
        for (; k; k /= 10) reversed[nd++] = (char)('0' + k % 10);
        for (int i = 0; i < nd; i++) digits[i] = reversed[nd - 1 - i];
    } else {
        nd = shortest_digits_printf(a, digits, &decpt);
    }
    if (decpt > -4 && decpt <= 16) { /* as Python's repr: positional, with ".0" after an integer */
        if (decpt <= 0) {
            out[n++] = '0';
            out[n++] = '.';
            for (int i = 0; i < -decpt; i++) out[n++] = '0';
            for (int i = 0; i < nd; i++) out[n++] = digits[i];
        } else if (decpt < nd) {
            for (int i = 0; i < nd; i++) {
                if (i == decpt) out[n++] = '.';
                out[n++] = digits[i];
            }
        } else {
            for (int i = 0; i < nd; i++) out[n++] = digits[i];
            for (int i = nd; i < decpt; i++) out[n++] = '0';
            out[n++] = '.';
            out[n++] = '0';
        }
    } else { /* d[.ddd]e[+-]XX, at least two exponent digits */
        out[n++] = digits[0];
        if (nd > 1) {
            out[n++] = '.';
            for (int i = 1; i < nd; i++) out[n++] = digits[i];
        }
        n += snprintf(out + n, 8, "e%+03d", decpt - 1);
    }
    return n;
}

/** @brief Python's f"{t_ns / 1e9:.9f}": exact from the integer below 2^23 s (where the double rounds back to it). */
static int seconds_text(int64_t t_ns, char *out) {
    if (t_ns > -INT64_C(8388608000000000) && t_ns < INT64_C(8388608000000000)) {
        uint64_t a = t_ns < 0 ? (uint64_t)(-t_ns) : (uint64_t)t_ns;
        return snprintf(out, 32, "%s%" PRIu64 ".%09" PRIu64, t_ns < 0 ? "-" : "", a / 1000000000u, a % 1000000000u);
    }
    return snprintf(out, 40, "%.9f", (double)t_ns / 1e9);
}

int64_t tl_format_rows(const int64_t *t_ns, const double *values, int64_t rows, int64_t columns, int64_t label_at,
                       const int64_t *label, const char *labels, int64_t label_width, char *out, int64_t capacity) {
    int64_t n = 0;
    int64_t row_max = 48 + 26 * columns + label_width;
    for (int64_t r = 0; r < rows; r++) {
        if (capacity - n < row_max) return -1;
        n += seconds_text(t_ns[r], out + n);
        for (int64_t c = 0; c <= columns; c++) {
            if (c == label_at) {
                const char *text = labels + label[r] * label_width;
                out[n++] = ',';
                for (int64_t i = 0; i < label_width && text[i]; i++) out[n++] = text[i];
            }
            if (c == columns) break;
            out[n++] = ',';
            n += float_repr(values[r * columns + c], out + n);
        }
        out[n++] = '\n';
    }
    return n;
}
