/* Sort of m keys (ulong: an ordered-float key in the high 32 bits, the key's position
 * in the low ones, so all are distinct and the order is total): insertion sort up to
 * SORT_INSERTION keys, else a stable LSD radix sort of the high 32 bits (8-bit digits;
 * digits that every key shares, most high ones as a node's centroids are close, are
 * skipped), which with distinct positions in order gives the full keys' order. Returns
 * the buffer holding the result (key or tmp). One body for both address spaces the
 * builders sort in (OpenCL C 1.2 has no generic pointers): binned_sah.cl's private
 * arrays (SORT_KEYS(sort_keys, )) and ploc.cl's global scratch. */
#ifndef BVHCL_SORT_KEYS_H
#define BVHCL_SORT_KEYS_H

#define SORT_INSERTION 48
#define SORT_KEYS(NAME, AS)                                                                 \
inline AS ulong *NAME(AS ulong *key, AS ulong *tmp, uint m)                                \
{                                                                                          \
    if (m <= SORT_INSERTION) {      /* the 256 counters would cost more than the keys */   \
        for (uint i = 1; i < m; ++i) {                                                     \
            ulong k = key[i];                                                              \
            uint j = i;                                                                    \
            for (; j > 0 && key[j - 1] > k; --j) key[j] = key[j - 1];                      \
            key[j] = k;                                                                    \
        }                                                                                  \
        return key;                                                                        \
    }                                                                                      \
    uint any = 0u, all = 0xFFFFFFFFu;       /* digits every key shares need no pass */     \
    for (uint i = 0; i < m; ++i) { uint h = (uint)(key[i] >> 32); any |= h; all &= h; }    \
    uint count[256];                                                                       \
    for (uint shift = 32; shift < 64; shift += 8) {                                        \
        if ((((any ^ all) >> (shift - 32)) & 255u) == 0u) continue;                        \
        for (uint d = 0; d < 256; ++d) count[d] = 0;                                       \
        for (uint i = 0; i < m; ++i) ++count[(uint)(key[i] >> shift) & 255u];              \
        uint sum = 0;                                                                      \
        for (uint d = 0; d < 256; ++d) { uint c = count[d]; count[d] = sum; sum += c; }    \
        for (uint i = 0; i < m; ++i) tmp[count[(uint)(key[i] >> shift) & 255u]++] = key[i]; \
        AS ulong *t = key; key = tmp; tmp = t;                                             \
    }                                                                                      \
    return key;                                                                            \
}

#endif
