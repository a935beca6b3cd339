/* Decimal text to numbers, a whole read in one call (kernel.h): the CSV driver's lines and the serial
 * bridge's ascii lines (drivers/PROTOCOL.md), exactly as Python's float() reads them; and wrapping
 * device counters unwrapped. No tilt math here. */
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

