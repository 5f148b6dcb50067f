/* candump line parser for canlog/candump.py (loaded with ctypes by canlog/cparse.py).
 *
 * Accepts only the plain classic form, one space between fields:
 *     (DIGITS.DIGITS) IFACE ID#HEXDATA[ R|r|T|t]
 * ID: exactly 3 or 8 hex digits; data: 0-8 bytes as pairs of hex digits; IFACE: 1-32 bytes of
 * printable ASCII other than '#'; at most 18 timestamp digits in all and their integer value
 * below 2**53 (then whole / 10**frac is the correctly rounded double, as in the numpy path).
 * Every other line gets code 0 and zeros in every column: Python hands it to the numpy/Python
 * path, which reports it exactly as before. Lines are split as canlog.textscan.split_lines
 * does (a last line without '\n' counts; one trailing '\r' is stripped).
 *
 * code 1/2 mirror how the numpy general path would treat a valid line: it groups lines by
 * (length, offset of '#') and parses each group column-wise with its first line as template;
 * a line whose layout (columns of '.', ')', ID width, suffix) differs from that template goes
 * to the per-line parser. Python needs that only to number channels in the same order.
 *
 * No global state: safe to call from several threads at once (ctypes drops the GIL).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif


#define MAXCH 64
#define MAXNAME 32
#define MAXLEN 300
#define NKEYS ((MAXLEN + 1) * 128)

static const double P10[19] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8, 1e9,
                               1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18};

static const uint64_t P10I[19] = {1ULL,
                                  10ULL,
                                  100ULL,
                                  1000ULL,
                                  10000ULL,
                                  100000ULL,
                                  1000000ULL,
                                  10000000ULL,
                                  100000000ULL,
                                  1000000000ULL,
                                  10000000000ULL,
                                  100000000000ULL,
                                  1000000000000ULL,
                                  10000000000000ULL,
                                  100000000000000ULL,
                                  1000000000000000ULL,
                                  10000000000000000ULL,
                                  100000000000000000ULL,
                                  1000000000000000000ULL};

/* Eight decimal digits (bytes 0..9, the first digit in the low byte) -> their value. */
static inline uint64_t swar8(uint64_t c) {
    c = (c * 10 + (c >> 8)) & 0x00FF00FF00FF00FFULL;
    c = (c * 100 + (c >> 16)) & 0x0000FFFF0000FFFFULL;
    return (c * 10000 + (c >> 32)) & 0xFFFFFFFFULL;
}

static inline uint64_t load8(const uint8_t *p) {
    uint64_t x;
    memcpy(&x, p, 8);
    return x;
}

/* The value of the n (<= 18, all checked) decimal digits at p; reads p[0 : n + 8]. */
static inline uint64_t digits(const uint8_t *p, int n) {
    const uint64_t zeros = 0x3030303030303030ULL;
    uint64_t v = 0;
    int k = 0;
    for (; k + 8 <= n; k += 8) v = v * 100000000ULL + swar8(load8(p + k) - zeros);
    int r = n - k;
    if (r) /* the r digits into the top bytes: the bytes below are leading zeros */
        v = v * P10I[r] + swar8((load8(p + k) - zeros) << (8 * (8 - r)));
    return v;
}

/* HEXV[c]: the value of hex digit c, 0x80 for any other byte. */
static const uint8_t HEXV[256] = {
#define X 0x80
#define R16 X, X, X, X, X, X, X, X, X, X, X, X, X, X, X, X
    R16, R16, R16,
    0, 1, 2, 3, 4, 5, 6, 7, 8, 9, X, X, X, X, X, X,
    X, 10, 11, 12, 13, 14, 15, X, X, X, X, X, X, X, X, X, R16,
    X, 10, 11, 12, 13, 14, 15, X, X, X, X, X, X, X, X, X, R16,
    R16, R16, R16, R16, R16, R16, R16, R16
#undef R16
#undef X
};

/* The 16 bytes at q as hex digits: bit k of the result says q[k] is one; *pairs gets the
 * bytes of the digit pairs (q[0]q[1], q[2]q[3], ...; garbage where they are not digits). */
static inline uint32_t hex16(const uint8_t *q, uint64_t *pairs) {
#ifdef __SSE2__
    __m128i x = _mm_loadu_si128((const __m128i *)q);
    __m128i d = _mm_sub_epi8(x, _mm_set1_epi8('0'));
    __m128i l = _mm_sub_epi8(_mm_or_si128(x, _mm_set1_epi8(0x20)), _mm_set1_epi8('a'));
    __m128i isd = _mm_cmpeq_epi8(_mm_min_epu8(d, _mm_set1_epi8(9)), d);
    __m128i isl = _mm_cmpeq_epi8(_mm_min_epu8(l, _mm_set1_epi8(5)), l);
    __m128i v = _mm_or_si128(_mm_and_si128(isd, d),
                             _mm_andnot_si128(isd, _mm_add_epi8(l, _mm_set1_epi8(10))));
    /* 16-bit lanes: low byte the high nibble, high byte the low nibble */
    __m128i w = _mm_and_si128(_mm_or_si128(_mm_slli_epi16(v, 4), _mm_srli_epi16(v, 8)),
                              _mm_set1_epi16(0x00FF));
    __m128i packed = _mm_packus_epi16(w, w);
    _mm_storel_epi64((__m128i *)pairs, packed);
    return (uint32_t)_mm_movemask_epi8(_mm_or_si128(isd, isl));
#else
    uint32_t ok = 0;
    uint64_t out = 0;
    for (int k = 0; k < 16; k++) ok |= (uint32_t)(HEXV[q[k]] >> 7 ^ 1) << k;
    for (int k = 0; k < 8; k++)
        out |= (uint64_t)(((HEXV[q[2 * k]] & 15u) << 4) | (HEXV[q[2 * k + 1]] & 15u)) << (8 * k);
    *pairs = out;
    return ok;
#endif
}

/* How many decimal digits start q (at most limit + 1 counted); reads q[0:16 + limit]. */
static inline int count_digits(const uint8_t *q, int limit) {
    int k = 0;
#ifdef __SSE2__
    __m128i d = _mm_sub_epi8(_mm_loadu_si128((const __m128i *)q), _mm_set1_epi8('0'));
    uint32_t m = ~(uint32_t)_mm_movemask_epi8(_mm_cmpeq_epi8(_mm_min_epu8(d, _mm_set1_epi8(9)), d));
    if (m & 0xFFFFu) return __builtin_ctz(m);
    k = 16;
#endif
    while (k <= limit && (unsigned)(q[k] - '0') < 10) k++;
    return k;
}

/* Length of the interface name at q: bytes up to the first control byte, space, DEL or
 * above, or '#' (at most MAXNAME + 1 counted). */
static inline int name_length(const uint8_t *q) {
    int k = 0;
#ifdef __SSE2__
    for (; k <= MAXNAME; k += 16) {
        __m128i x = _mm_loadu_si128((const __m128i *)(q + k));
        __m128i low = _mm_cmpeq_epi8(_mm_min_epu8(x, _mm_set1_epi8(0x20)), x);
        __m128i high = _mm_cmpeq_epi8(_mm_max_epu8(x, _mm_set1_epi8(0x7f)), x);
        __m128i hash = _mm_cmpeq_epi8(x, _mm_set1_epi8('#'));
        uint32_t m = (uint32_t)_mm_movemask_epi8(_mm_or_si128(_mm_or_si128(low, high), hash));
        if (m) return k + __builtin_ctz(m);
    }
    return k;
#else
    while (k <= MAXNAME && q[k] > 0x20 && q[k] < 0x7f && q[k] != '#') k++;
    return k;
#endif
}

int ecoshift_cparse_abi(void) { return 1; }

int64_t ecoshift_count_lines(const uint8_t *t, int64_t n) {
    int64_t c = 0;
    const uint8_t *p = t, *e = t + n;
    while (p < e) {
        const uint8_t *q = memchr(p, '\n', (size_t)(e - p));
        c++;
        if (!q) break;
        p = q + 1;
    }
    return c;
}

/* Bytes a parse reads at most past the line start (every field is bounded), rounded up. */
#define READ_MAX 128

typedef struct {
    int64_t is, il, h, len, next; /* interface start/length, '#', line length, next line */
    int32_t sig;
} Line;

/* Parse the line at p (avail bytes readable, >= READ_MAX or a zero-padded copy); returns
 * 1 and fills the outputs, or 0. Reads never pass a '\n' of a line it rejects. */
static inline int parse_one(const uint8_t *p, int64_t avail, double *ts, uint32_t *id,
                            uint8_t *ext, uint8_t *dlen, uint8_t *kind, uint8_t *data,
                            Line *ln) {
    if (p[0] != '(') return 0;
    int ni = count_digits(p + 1, 18);
    int64_t j = 1 + ni;
    if (ni == 0 || p[j] != '.') return 0;
    int64_t dot = j++;
    int nf = count_digits(p + j, 18);
    j += nf;
    if (nf == 0 || ni + nf > 18 || p[j] != ')' || p[j + 1] != ' ') return 0;
    uint64_t whole = digits(p + 1, ni) * P10I[nf] + digits(p + dot + 1, nf);
    if (whole >= (1ULL << 53)) return 0;
    int64_t close = j;
    j += 2;
    int64_t is = j;
    int64_t il = name_length(p + j);
    j += il;
    if (il == 0 || il > MAXNAME || p[j] != ' ') return 0;
    j++;
    /* ID: 3 or 8 hex digits, then '#' (no branch on the width but the checks) */
    const uint8_t *q = p + j;
    uint64_t pairs;
    uint32_t hexmask = hex16(q, &pairs);
    int nid = __builtin_ctz(~hexmask | 0x200u);
    if (!((nid == 3) | (nid == 8)) || q[nid] != '#') return 0;
    uint32_t v8 = __builtin_bswap32((uint32_t)pairs);
    uint32_t v3 = ((uint32_t)(HEXV[q[0]] & 15u) << 8) | ((uint32_t)(HEXV[q[1]] & 15u) << 4) |
                  (HEXV[q[2]] & 15u);
    int e = nid == 8;
    uint32_t v = e ? v8 : v3;
    int64_t h = j + nid;
    j = h + 1;
    /* data: the run of hex digits after '#', at most 16 */
    hexmask = hex16(p + j, &pairs);
    int nc = __builtin_ctz(~hexmask | 0x10000u);
    if (nc & 1) return 0;
    int nb = nc >> 1;
    pairs &= nb == 8 ? ~0ULL : (1ULL << (8 * nb)) - 1;
    j += nc;
    int suffix = 0;
    if (j < avail && p[j] == ' ') { /* " R" / " T" (python-can's direction mark) */
        unsigned m = p[j + 1] | 32u;
        if (m != 'r' && m != 't') return 0;
        suffix = 1;
        j += 2;
    }
    /* the line ends here: '\n', "\r\n", or the end of the text (with or without '\r') */
    int64_t len = j;
    if (j == avail)
        ln->next = j;
    else if (p[j] == '\n')
        ln->next = j + 1;
    else if (p[j] == '\r' && (j + 1 == avail || p[j + 1] == '\n'))
        ln->next = j + 1 == avail ? j + 1 : j + 2;
    else
        return 0;
    if (len < 12 || len > MAXLEN) return 0;
    *ts = (double)whole / P10[nf];
    *kind = (e && (v & 0x20000000u)) ? 2 : 0;
    *id = v & 0x1FFFFFFFu;
    *ext = (uint8_t)e;
    *dlen = (uint8_t)nb;
    memcpy(data, &pairs, 8);
    ln->is = is;
    ln->il = il;
    ln->h = h;
    ln->len = len;
    ln->sig = 1 + (int32_t)(dot | (close << 8) | (e << 16) | (suffix << 17));
    return 1;
}

static inline int same_name(const uint8_t *a, const uint8_t *b, int64_t n) {
    if (n <= 8) {
        uint64_t x = 0, y = 0;
        memcpy(&x, a, 8);
        memcpy(&y, b, 8);
        uint64_t mask = n == 8 ? ~0ULL : ((1ULL << (8 * n)) - 1);
        return ((x ^ y) & mask) == 0;
    }
    return !memcmp(a, b, (size_t)n);
}

/* Parse nlines lines (ecoshift_count_lines) of t[0:n] into the columns (one entry per line).
 * names: MAXCH * MAXNAME bytes, name_len: MAXCH; first_fast / first_slow: MAXCH each, the
 * first (key << 32 | line) of a channel's code-1 lines and the first of its code-2 lines
 * (INT64_MAX: none). Returns the number of lines not accepted, -1 if out of memory. */
int64_t ecoshift_candump_parse(const uint8_t *t, int64_t n, int64_t nlines, double *ts,
                               uint32_t *ids, uint8_t *ext, uint8_t *dlen, uint8_t *kind,
                               uint16_t *chan, uint8_t *data, uint8_t *code, uint8_t *names,
                               int32_t *name_len, int64_t *first_fast, int64_t *first_slow,
                               int32_t *nchan_out) {
    int32_t *keys = calloc(NKEYS, sizeof(int32_t));
    if (!keys) return -1;
    int nch = 0, last = -1;
    int64_t rejected = 0, start = 0;
    uint8_t pad[READ_MAX + 8];
    for (int64_t i = 0; i < nlines; i++) {
        int64_t avail = n - start;
        const uint8_t *p = t + start;
        if (avail < READ_MAX) { /* the text's last bytes: parse a zero-padded copy */
            memset(pad, 0, sizeof pad);
            memcpy(pad, p, (size_t)avail);
            p = pad;
        }
        Line ln;
        int ok = parse_one(p, avail, &ts[i], &ids[i], &ext[i], &dlen[i], &kind[i],
                           &data[8 * i], &ln);
        int c = -1;
        if (ok) {
            const uint8_t *nm = p + ln.is;
            if (last >= 0 && name_len[last] == ln.il && same_name(names + last * MAXNAME, nm, ln.il))
                c = last;
            else {
                for (int k = 0; k < nch; k++)
                    if (name_len[k] == ln.il && same_name(names + k * MAXNAME, nm, ln.il)) {
                        c = k;
                        break;
                    }
                if (c < 0 && nch < MAXCH) {
                    c = nch++;
                    memcpy(names + c * MAXNAME, nm, (size_t)ln.il);
                    name_len[c] = (int32_t)ln.il;
                    first_fast[c] = INT64_MAX;
                    first_slow[c] = INT64_MAX;
                }
            }
        }
        if (c < 0) {
            ts[i] = 0.0;
            ids[i] = 0;
            ext[i] = dlen[i] = kind[i] = 0;
            memset(&data[8 * i], 0, 8);
            chan[i] = 0;
            code[i] = 0;
            rejected++;
            const uint8_t *q = memchr(t + start, '\n', (size_t)avail);
            start = q ? (int64_t)(q - t) + 1 : n;
            continue;
        }
        last = c;
        chan[i] = (uint16_t)c;
        start += ln.next;
        int64_t key = ln.len * 128 + ln.h;
        if (!keys[key]) keys[key] = ln.sig;
        if (keys[key] == ln.sig) {
            code[i] = 1;
            int64_t v = (key << 32) | i;
            if (v < first_fast[c]) first_fast[c] = v;
        } else {
            code[i] = 2;
            if (i < first_slow[c]) first_slow[c] = i;
        }
    }
    free(keys);
    *nchan_out = nch;
    return rejected;
}
