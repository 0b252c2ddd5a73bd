/* LBVH hierarchy (Karras 2012) over Morton codes sorted with their primitive ids.
 * Raw nodes 0 .. n-2 are the inner nodes (0 is the root), n-1 .. 2n-2 the leaves in
 * sorted order. Every inner node finds its key range and split from the codes alone,
 * so all nodes are built in one parallel launch. Equal codes are told apart by their
 * sorted position (the position's bits extend the key), so duplicates split in half
 * and the depth stays within MORTON_BITS + log2(n). */
#include "bvh.h"

#ifndef MORTON_BITS
#define MORTON_BITS 30
#endif
#if MORTON_BITS > 32
typedef ulong morton_t;
#define CODE_WIDTH 64
#else
typedef uint morton_t;
#define CODE_WIDTH 32
#endif

/* Length of the common prefix of keys i and j (code, then position); -1 outside.
 * a = codes[i], held in a register by the caller. */
inline int lbvh_delta(global const morton_t *codes, int n, morton_t a, int i, int j)
{
    if (j < 0 || j >= n) return -1;
    morton_t b = codes[j];
    if (a != b) return (int)clz(a ^ b);
    return CODE_WIDTH + (int)clz((uint)i ^ (uint)j);
}

kernel void lbvh_karras(global const morton_t *codes, uint n_, global uint2 *raw)
{
    int n = (int)n_;
    int i = (int)get_global_id(0);
    if (i >= n) return;
    if (i >= n - 1) {
        raw[n - 1 + i] = (uint2)(RAW_LEAF | (uint)i, 1u);
        return;
    }
    morton_t a = codes[i];

    /* direction of the range: towards the neighbour sharing the longer prefix */
    int d = (lbvh_delta(codes, n, a, i, i + 1) - lbvh_delta(codes, n, a, i, i - 1)) > 0 ? 1 : -1;
    int dmin = lbvh_delta(codes, n, a, i, i - d);
    int lmax = 2;
    while (lbvh_delta(codes, n, a, i, i + lmax * d) > dmin) lmax <<= 1;
    int l = 0;
    for (int t = lmax >> 1; t >= 1; t >>= 1)
        if (lbvh_delta(codes, n, a, i, i + (l + t) * d) > dmin) l += t;
    int j = i + l * d;

    /* split: the last position sharing more than the range's common prefix with i */
    int dnode = lbvh_delta(codes, n, a, i, j);
    int s = 0;
    int t = l;
    do {
        t = (t + 1) >> 1;
        if (lbvh_delta(codes, n, a, i, i + (s + t) * d) > dnode) s += t;
    } while (t > 1);
    int gamma = i + s * d + min(d, 0);

    int lo = min(i, j), hi = max(i, j);
    uint left = (lo == gamma) ? (uint)(n - 1 + gamma) : (uint)gamma;
    uint right = (hi == gamma + 1) ? (uint)(n - 1 + gamma + 1) : (uint)(gamma + 1);
    raw[i] = (uint2)(left, right);
    raw[n - 1 + i] = (uint2)(RAW_LEAF | (uint)i, 1u);    /* stores last: no reload of codes */
}
