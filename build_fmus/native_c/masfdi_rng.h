/* numpy's Generator(PCG64(SeedSequence(entropy))).standard_normal, bit for bit. */
#ifndef MASFDI_RNG_H
#define MASFDI_RNG_H
#include <stdint.h>

typedef struct {
    __uint128_t state, inc;
} masfdi_pcg64;

/* SeedSequence(entropy words) -> PCG64 state, as numpy seeds it: pool of 4 uint32 words,
 * generate_state(4, uint64) -> (state, increment). */
void masfdi_pcg64_seed(masfdi_pcg64 *rng, const uint32_t *entropy, int n_words);
/* numpy's coercion of a non-negative integer to little-endian uint32 words; returns the count. */
int masfdi_int_words(uint64_t value, uint32_t *words);
uint64_t masfdi_pcg64_next64(masfdi_pcg64 *rng);
double masfdi_pcg64_next_double(masfdi_pcg64 *rng);
/* numpy's random_standard_normal (ziggurat for doubles). */
double masfdi_standard_normal(masfdi_pcg64 *rng);
#endif
