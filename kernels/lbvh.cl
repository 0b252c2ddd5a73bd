/* LBVH hierarchy over Morton codes sorted with their primitive ids: the binary radix
 * tree in Karras 2012's numbering. Raw nodes 0 .. n-2 are the inner nodes (0 is the
 * root), n-1 .. 2n-2 the leaves in sorted order. Equal codes are told apart by their
 * sorted position (the position's bits extend the key), so duplicates split in half
 * and the depth stays within MORTON_BITS + log2(n) (before the optional treelet pass,
 * treelet.cl, which may deepen it: 600 nested triangles 13 -> 27 levels under PLOC). The builder runs lbvh_apetrei
 * (bottom-up, bounds included); lbvh_karras (every inner node finds its range and
 * split from the codes alone) builds the same raw tree and is the tests' reference. */
#include "bvh.h"
#include "bottom_up.h"

#ifndef MORTON_BITS
#define MORTON_BITS 30
#endif
#if MORTON_BITS > 32
typedef ulong morton_t;
#define CODE_WIDTH 64
#define CODE_CLZ clz64
#else
typedef uint morton_t;
#define CODE_WIDTH 32
#define CODE_CLZ clz32
#endif

/* Length of the common prefix of keys i and j (code, then position); -1 outside.
 * a = codes[i], held in a register by the caller. */
inline int lbvh_delta(global const morton_t *codes, int n, morton_t a, int i, int j)
{
    if (j < 0 || j >= n) return -1;
    morton_t b = codes[j];
    if (a != b) return (int)CODE_CLZ(a ^ b);
    return CODE_WIDTH + (int)clz32((uint)i ^ (uint)j);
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
    int gamma = i + s * d + OP_MIN(d, 0);

    int lo = OP_MIN(i, j), hi = OP_MAX(i, j);
    uint left = (lo == gamma) ? (uint)(n - 1 + gamma) : (uint)gamma;
    uint right = (hi == gamma + 1) ? (uint)(n - 1 + gamma + 1) : (uint)(gamma + 1);
    raw[i] = (uint2)(left, right);
    raw[n - 1 + i] = (uint2)(RAW_LEAF | (uint)i, 1u);    /* stores last: no reload of codes */
}

/* Common prefix of the keys at sorted positions k and k + 1 (0 <= k < n - 1). */
inline int split_delta(global const morton_t *codes, int k)
{
    morton_t a = codes[k], b = codes[k + 1];
    if (a != b) return (int)CODE_CLZ(a ^ b);
    return CODE_WIDTH + (int)clz32((uint)k ^ (uint)(k + 1));
}

/* Whether the node over keys [l, r] (not the root) is its parent's left child: its
 * right neighbour shares the longer prefix with it. */
inline bool is_left_child(global const morton_t *codes, int n, int l, int r)
{
    return l == 0 || (r < n - 1 && split_delta(codes, r) > split_delta(codes, l - 1));
}

/* The same tree bottom-up (Apetrei 2014), with finalize's bottom-up results in the same
 * walk (raw_bottom_up's node_box / meta, bottom_up.h). One work-item per leaf; a node
 * covering keys [l, r] is the left child of split r when its right neighbour shares the
 * longer prefix (else the right child of split l - 1), so it knows its parent's split
 * position s without knowing the parent's range. Each child leaves its far end in
 * ends[2s + side] and arrives at s (handoff.h); the second learns the parent's range,
 * combines the two children and goes on. A node's Karras index is its range end on the
 * parent's side (r for a left child, l for a right child; the root is 0), known once
 * its range is, so raw matches lbvh_karras bit for bit (the radix tree of the
 * position-extended keys is unique). boxes: the primitives' boxes in sorted order. */
kernel void lbvh_apetrei(global const morton_t *codes, uint n_, global const Box *boxes,
                         global uint *ends, global uint *visits, global uint2 *raw,
                         global Box *node_box, global uint2 *meta, float trav_cost,
                         float isect_cost, uint leaf_size, uint max_leaf_size,
                         uint do_collapse, float area_scale)
{
    CollapseRule cm = {trav_cost, isect_cost, leaf_size, max_leaf_size, do_collapse,
                       area_scale};
    int n = (int)n_;
    int i = (int)get_global_id(0);
    if (i >= n) return;
    uint cur = (uint)(n - 1 + i);              /* raw index of the node held: (b, m) */
    raw[cur] = (uint2)(RAW_LEAF | (uint)i, 1u);
    Box b = boxes[i];
    uint2 m;
    leaf_node(&b, &m, (uint)i, 1u, isect_cost, area_scale);
    int l = i, r = i;
    bool is_left = is_left_child(codes, n, l, r);
    while (l > 0 || r < n - 1) {
        store_node(node_box, meta, cur, b, m);
        int s = is_left ? r : l - 1;
        handoff_store_uint(ends + 2 * s + (is_left ? 0 : 1), (uint)(is_left ? l : r));
        if (handoff_arrive(&visits[s]) == 0) return;
        if (is_left) r = (int)handoff_load_uint(ends + 2 * s + 1);
        else l = (int)handoff_load_uint(ends + 2 * s);
        uint2 kids = (uint2)(l == s ? (uint)(n - 1 + s) : (uint)s,
                             r == s + 1 ? (uint)(n + s) : (uint)(s + 1));
        combine_sibling(node_box, meta, is_left ? kids.y : kids.x, is_left, &b, &m, cm);
        is_left = is_left_child(codes, n, l, r);   /* the parent's side: its index */
        cur = (l == 0 && r == n - 1) ? 0u : (uint)(is_left ? r : l);
        raw[cur] = kids;
    }
    store_node(node_box, meta, cur, b, m);
}
