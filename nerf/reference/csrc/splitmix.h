/* splitmix64 random numbers of the reference renderer's kernels (volume_kernels.c and
 * surface_kernels.c): a stream per ray or path from (seed, index), a uniform double in [0, 1)
 * per call. The build's cache key covers this header (nerf.fields.kernels.build). */
#ifndef NERF_SPLITMIX_H
#define NERF_SPLITMIX_H

#include <stdint.h>

static inline uint64_t mix64(uint64_t z)
{
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}

static inline double uniform(uint64_t *state)
{
    *state += 0x9e3779b97f4a7c15ULL;
    return (double)(mix64(*state) >> 11) * 0x1.0p-53;
}

static inline uint64_t stream(uint64_t seed, int64_t ray)
{
    return mix64(seed ^ mix64((uint64_t)ray + 0x632be59bd9b4e019ULL));
}

#endif
