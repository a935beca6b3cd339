/* Numbers to text for the replay's output CSV (docs/design.md §7), a block of rows in one call
 * (kernel.h): each float as Python's repr() writes it, the shortest text that reads back exactly. */
#include "kernel.h"

#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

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
