/* SeedSequence hashing (numpy/random/bit_generator.pyx), PCG64 XSL-RR 128/64
 * (numpy/random/src/pcg64/pcg64.h) and the double ziggurat of
 * numpy/random/src/distributions/distributions.c, transcribed so that a native FMU draws
 * exactly the numbers numpy draws: the FMUs of both backends must give the same noise. */
#include <math.h>
#include "masfdi_rng.h"
#include "ziggurat_constants.h"

#define POOL_SIZE 4
#define INIT_A 0x43b0d7e5u
#define MULT_A 0x931e8875u
#define INIT_B 0x8b51f9ddu
#define MULT_B 0x58f38dedu
#define MIX_MULT_L 0xca01f9ddu
#define MIX_MULT_R 0x4973f715u
#define XSHIFT 16

static uint32_t hashmix(uint32_t value, uint32_t *hash_const) {
    value ^= *hash_const;
    *hash_const *= MULT_A;
    value *= *hash_const;
    value ^= value >> XSHIFT;
    return value;
}

static uint32_t mix(uint32_t x, uint32_t y) {
    uint32_t result = MIX_MULT_L * x - MIX_MULT_R * y;
    result ^= result >> XSHIFT;
    return result;
}

int masfdi_int_words(uint64_t value, uint32_t *words) {
    int n = 0;
    if (value == 0) {
        words[0] = 0;
        return 1;
    }
    while (value > 0) {
        words[n++] = (uint32_t)(value & 0xffffffffu);
        value >>= 32;
    }
    return n;
}

static void pcg_step(masfdi_pcg64 *rng) {
    const __uint128_t mult = (((__uint128_t)2549297995355413924ULL) << 64) | 4865540595714422341ULL;
    rng->state = rng->state * mult + rng->inc;
}

void masfdi_pcg64_seed(masfdi_pcg64 *rng, const uint32_t *entropy, int n_words) {
    uint32_t pool[POOL_SIZE], hash_const = INIT_A, words[8];
    uint64_t s[4];
    int i, j;
    for (i = 0; i < POOL_SIZE; i++)
        pool[i] = hashmix(i < n_words ? entropy[i] : 0u, &hash_const);
    for (i = 0; i < POOL_SIZE; i++)
        for (j = 0; j < POOL_SIZE; j++)
            if (i != j)
                pool[j] = mix(pool[j], hashmix(pool[i], &hash_const));
    for (i = POOL_SIZE; i < n_words; i++)
        for (j = 0; j < POOL_SIZE; j++)
            pool[j] = mix(pool[j], hashmix(entropy[i], &hash_const));
    /* generate_state(4, uint64): 8 uint32 words cycling over the pool, paired little-endian */
    hash_const = INIT_B;
    for (i = 0; i < 8; i++) {
        uint32_t v = pool[i % POOL_SIZE];
        v ^= hash_const;
        hash_const *= MULT_B;
        v *= hash_const;
        v ^= v >> XSHIFT;
        words[i] = v;
    }
    for (i = 0; i < 4; i++)
        s[i] = (uint64_t)words[2 * i] | ((uint64_t)words[2 * i + 1] << 32);
    /* pcg64_set_seed(seed = s[0:2], inc = s[2:4]) -> pcg_setseq_128_srandom_r */
    rng->state = 0;
    rng->inc = (((((__uint128_t)s[2]) << 64) | s[3]) << 1) | 1u;
    pcg_step(rng);
    rng->state += (((__uint128_t)s[0]) << 64) | s[1];
    pcg_step(rng);
}

uint64_t masfdi_pcg64_next64(masfdi_pcg64 *rng) {
    uint64_t hi, lo;
    unsigned rot;
    pcg_step(rng);
    hi = (uint64_t)(rng->state >> 64);
    lo = (uint64_t)rng->state;
    rot = (unsigned)(hi >> 58);
    lo ^= hi;
    return (lo >> rot) | (lo << ((-rot) & 63u));
}

double masfdi_pcg64_next_double(masfdi_pcg64 *rng) {
    return (double)(masfdi_pcg64_next64(rng) >> 11) * (1.0 / 9007199254740992.0);
}

double masfdi_standard_normal(masfdi_pcg64 *rng) {
    for (;;) {
        uint64_t r = masfdi_pcg64_next64(rng), rabs;
        int idx = (int)(r & 0xff), sign;
        double x;
        r >>= 8;
        sign = (int)(r & 0x1);
        rabs = (r >> 1) & 0x000fffffffffffffULL;
        x = (double)rabs * wi_double[idx];
        if (sign & 0x1)
            x = -x;
        if (rabs < ki_double[idx])
            return x;
        if (idx == 0) {
            for (;;) {
                double xx = -ziggurat_nor_inv_r * log1p(-masfdi_pcg64_next_double(rng));
                double yy = -log1p(-masfdi_pcg64_next_double(rng));
                if (yy + yy > xx * xx)
                    return ((rabs >> 8) & 0x1) ? -(ziggurat_nor_r + xx) : ziggurat_nor_r + xx;
            }
        } else {
            if (((fi_double[idx - 1] - fi_double[idx]) * masfdi_pcg64_next_double(rng) + fi_double[idx]) <
                exp(-0.5 * x * x))
                return x;
        }
    }
}
