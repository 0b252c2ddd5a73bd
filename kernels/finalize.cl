/* Raw builder tree -> canonical BVH.
 *
 * Bottom-up (one launch, raw_bottom_up; skipped when the builder made these results
 * itself, RawTree.bottom_up: LBVH, PLOC, and the treelet pass after either): exact bounds from primitive boxes, counts,
 * range starts, heights and SAH cost, with the optional SAH leaf collapse. Then one of
 * two emits:
 * - range trees (every subtree covers a contiguous range of the builder's primitive
 *   order: midpoint, SAH builders, LBVH): the child pairs of all inner nodes, ordered by
 *   decreasing height of their parent (a counting sort straight from the bottom-up
 *   meta, ties by raw index), are written in one launch. A child's height is below its
 *   parent's, so every child index is greater than its parent's, with no per-level host
 *   round trip.
 * - other trees (PLOC, LBVH after the treelet pass): a top-down breadth-first emit, one launch set per level, that
 *   also lays each leaf's primitives out contiguously. */
#include "bvh.h"
#include "bottom_up.h"

kernel void raw_parents(global const uint2 *raw, uint n_raw, global uint *parent)
{
    uint i = get_global_id(0);
    if (i >= n_raw) return;
    uint2 r = raw[i];
    if (i == 0) parent[0] = INVALID_INDEX;
    if (!(r.x & RAW_LEAF)) {
        parent[r.x] = i;
        parent[r.y] = i;
    }
}

/* prim_boxes is indexed by face, or by position in prim_order when boxes_in_order.
 * One work-item per raw leaf walks towards the root; at each inner node the second
 * child to arrive (atomic visit counter) combines both (bottom_up.h, with its leaf
 * collapse rule); the first one stops. */
kernel void raw_bottom_up(global const uint2 *raw, uint n_raw, global const uint *prim_order,
                          global const Box *prim_boxes, uint boxes_in_order,
                          global const uint *parent,
                          global uint *visits, global Box *node_box,
                          global uint2 *meta, float trav_cost, float isect_cost,
                          uint leaf_size, uint max_leaf_size, uint do_collapse,
                          float area_scale)
{
    CollapseRule cm = {trav_cost, isect_cost, leaf_size, max_leaf_size, do_collapse,
                       area_scale};
    uint i = get_global_id(0);
    if (i >= n_raw) return;
    uint2 r = raw[i];
    if (!(r.x & RAW_LEAF)) return;
    uint first = r.x & ~RAW_LEAF;
    Box b = box_empty();
    for (uint k = first; k < first + r.y; ++k)
        b = box_union(b, prim_boxes[boxes_in_order ? k : prim_order[k]]);
    uint2 m;
    leaf_node(&b, &m, first, r.y, isect_cost, area_scale);
    store_node(node_box, meta, i, b, m);
    uint cur = i;
    for (;;) {
        uint p = parent[cur];
        if (p == INVALID_INDEX) break;
        if (handoff_arrive(&visits[p]) == 0) break;
        uint2 c = raw[p];
        combine_sibling(node_box, meta, c.x == cur ? c.y : c.x, c.x == cur, &b, &m, cm);
        store_node(node_box, meta, p, b, m);
        cur = p;
    }
}

inline void write_node(global Node *nd, Box b, uint first, uint count)
{
    nd->lo[0] = b.lo.x; nd->lo[1] = b.lo.y; nd->lo[2] = b.lo.z;
    nd->hi[0] = b.hi.x; nd->hi[1] = b.hi.y; nd->hi[2] = b.hi.z;
    nd->first = first;
    nd->count = count;
}

inline bool kept_inner(uint2 m) { return !(m.y & IS_LEAF); }

/* --- range trees ------------------------------------------------------------------ */

/* The kept inner nodes by decreasing height, ties by raw index: a stable counting sort
 * over blocks of raw nodes (one work-item per block, sequential inside, as prims.cl's
 * radix sort), digit 255 - height; hist is digit-major ([256][nblocks]) so one
 * exclusive scan gives every block its output offsets and the scan's total is the
 * number of kept inner nodes. Heights above 255 (a builder bug the host reports) are
 * clamped so they cannot index out of bounds. */
inline uint height_digit(uint2 m) { return 255u - min(m.y, 255u); }

kernel void height_histogram(global const uint2 *meta, uint n_raw, uint block, uint nblocks,
                             global uint *hist)
{
    uint b = get_global_id(0);
    if (b >= nblocks) return;
    uint cnt[256];
    for (uint d = 0; d < 256; ++d) cnt[d] = 0;
    uint end = min(n_raw, (b + 1) * block);
    for (uint i = b * block; i < end; ++i) {
        uint2 m = meta[i];
        if (kept_inner(m)) cnt[height_digit(m)]++;
    }
    for (uint d = 0; d < 256; ++d) hist[d * nblocks + b] = cnt[d];
}

/* Gives each kept inner node its pair index, its position in that order, in meta.x (its
 * range start is no longer needed): emit_pairs places its children by it. */
kernel void height_scatter(global uint2 *meta, uint n_raw, uint block, uint nblocks,
                           global const uint *offsets)
{
    uint b = get_global_id(0);
    if (b >= nblocks) return;
    uint off[256];
    for (uint d = 0; d < 256; ++d) off[d] = offsets[d * nblocks + b];
    uint end = min(n_raw, (b + 1) * block);
    for (uint i = b * block; i < end; ++i) {
        uint2 m = meta[i];
        if (kept_inner(m)) meta[i].x = off[height_digit(m)]++;
    }
}

/* info = (kept inner nodes, from the scan; depth = the root's height): one host read. */
kernel void tree_info(global const uint2 *meta, global uint *info)
{
    if (get_global_id(0) == 0) info[1] = meta[0].y & ~IS_LEAF;
}

inline void write_child(global Node *nodes, uint idx, uint x, global const Box *node_box,
                        global const uint2 *meta)
{
    Box b = node_box[x];
    uint2 m = meta[x];
    if (kept_inner(m)) write_node(nodes + idx, b, 1 + 2 * m.x, 0);
    else write_node(nodes + idx, b, m.x, unpack_count(b.hi.w));
}

/* Node 0 is the root; the children of the k-th inner node in height order (its pair
 * index, meta.x) are nodes 1 + 2k and 2 + 2k. One work-item per raw node that can be
 * inner (the first n_raw: all, or RawTree.inner_end), in raw order, so raw and meta
 * stream and the child reads stay near (LBVH's children are next to their parent);
 * only the node writes scatter. 13.6 -> 8.9 ms on icosphere(8) against one work-item
 * per pair in height order. */
kernel void emit_pairs(uint n_raw, global const uint2 *raw, global const Box *node_box,
                       global const uint2 *meta, global Node *nodes)
{
    uint i = get_global_id(0);
    if (i >= n_raw) return;
    if (i + GATHER_AHEAD < n_raw && kept_inner(meta[i + GATHER_AHEAD])) {
        uint2 ca = raw[i + GATHER_AHEAD];     /* the children a later item reads (bvh.h) */
        PREFETCH(node_box + ca.x); PREFETCH(node_box + ca.y);
        PREFETCH(meta + ca.x); PREFETCH(meta + ca.y);
    }
    if (i == 0) write_child(nodes, 0, 0, node_box, meta);
    uint2 m = meta[i];
    if (!kept_inner(m)) return;
    uint2 c = raw[i];
    write_child(nodes, 1 + 2 * m.x, c.x, node_box, meta);
    write_child(nodes, 2 + 2 * m.x, c.y, node_box, meta);
}

/* --- other trees: breadth-first emit ------------------------------------------------ */

kernel void emit_flags(global const uint *frontier, uint nf, global const uint2 *meta,
                       global uint *flags)
{
    uint i = get_global_id(0);
    if (i < nf) flags[i] = kept_inner(meta[frontier[i]]) ? 1u : 0u;
}

/* Copies the primitives of raw subtree x, left to right: a depth-first walk that keeps
 * the right children still to visit (each step one load; the parent-link walk this
 * replaced, climbing through parent[] and raw[] to the next right sibling, cost
 * PLOC's emit ~15% more on Sponza and the bunny). x is a kept leaf: at most
 * MAX_LEAF (64) primitives, so at most 63 pending right children. */
#define SUBTREE_PENDING 64
inline void emit_subtree_prims(uint x, global const uint2 *raw, global const uint *prim_order,
                               global uint *prims_out, uint out)
{
    uint pending[SUBTREE_PENDING];
    uint sp = 0, cur = x;
    for (;;) {
        uint2 r = raw[cur];
        if (!(r.x & RAW_LEAF)) { pending[sp++] = r.y; cur = r.x; continue; }
        uint first = r.x & ~RAW_LEAF;
        for (uint k = 0; k < r.y; ++k) prims_out[out++] = prim_order[first + k];
        if (sp == 0) return;
        cur = pending[--sp];
    }
}

/* Frontier node i (raw node x, its primitives from start): its node at level_base + i;
 * a kept inner node puts its children at next_base + 2 child_slot (the scan of the
 * level's inner flags) and on the next frontier, a leaf copies its subtree's
 * primitives to prims_out[start ..]. */
inline void emit_one(uint i, global const uint *frontier, global const uint *frontier_start,
                     uint level_base, uint next_base, uint child_slot,
                     global const uint2 *raw, global const uint2 *meta,
                     global const Box *node_box,
                     global const uint *prim_order, global Node *nodes, global uint *prims_out,
                     global uint *next_frontier, global uint *next_start)
{
    uint x = frontier[i];
    uint start = frontier_start[i];
    uint2 r = raw[x];
    Box b = node_box[x];
    if (kept_inner(meta[x])) {
        uint k = 2 * child_slot;
        write_node(nodes + level_base + i, b, next_base + k, 0);
        next_frontier[k] = r.x;
        next_start[k] = start;
        next_frontier[k + 1] = r.y;
        next_start[k + 1] = start + unpack_count(node_box[r.x].hi.w);
    } else {
        write_node(nodes + level_base + i, b, start, unpack_count(b.hi.w));
        emit_subtree_prims(x, raw, prim_order, prims_out, start);
    }
}

kernel void emit_level(global const uint *frontier, global const uint *frontier_start, uint nf,
                       uint level_base, uint next_base, global const uint *child_slot,
                       global const uint2 *raw, global const uint2 *meta,
                       global const Box *node_box,
                       global const uint *prim_order,
                       global Node *nodes, global uint *prims_out,
                       global uint *next_frontier, global uint *next_start)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    emit_one(i, frontier, frontier_start, level_base, next_base, child_slot[i], raw,
             meta, node_box, prim_order, nodes, prims_out, next_frontier, next_start);
}

/* Consecutive levels of at most EMIT_RUN_MAX nodes in one launch of one work-group (the
 * top of the tree and its tail): emit_flags, the scan and emit_level of each level
 * meet at barriers instead of costing a launch set and a host read (~0.3 ms on PoCL)
 * each. The frontier ping-pongs between (fr0, st0) and (fr1, st1), `which` naming the
 * current one. Stops when the frontier is empty or exceeds max_nf (<= EMIT_RUN_MAX) and
 * leaves (nf, base, levels, which) in state[0..3] for the host. */
#define EMIT_RUN_MAX 4096
kernel void emit_levels_run(uint max_nf, uint nf, uint base, uint levels, uint which,
                            global uint *fr0, global uint *st0, global uint *fr1,
                            global uint *st1, global const uint2 *raw,
                            global const uint2 *meta,
                            global const Box *node_box, global const uint *prim_order,
                            global Node *nodes, global uint *prims_out, global uint *state)
{
    local uint slot[EMIT_RUN_MAX];
    local uint n_inner;
    uint lid = get_local_id(0), size = get_local_size(0);
    while (nf > 0 && nf <= max_nf) {
        global uint *fr = which ? fr1 : fr0, *st = which ? st1 : st0;
        global uint *nfr = which ? fr0 : fr1, *nst = which ? st0 : st1;
        for (uint i = lid; i < nf; i += size) slot[i] = kept_inner(meta[fr[i]]) ? 1u : 0u;
        barrier(CLK_LOCAL_MEM_FENCE);
        if (lid == 0) {                  /* <= 4096 adds: cheaper than a parallel scan here */
            uint acc = 0;
            for (uint i = 0; i < nf; ++i) { uint f = slot[i]; slot[i] = acc; acc += f; }
            n_inner = acc;
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        for (uint i = lid; i < nf; i += size)
            emit_one(i, fr, st, base, base + nf, slot[i], raw, meta, node_box,
                     prim_order, nodes, prims_out, nfr, nst);
        base += nf;
        nf = 2 * n_inner;
        which ^= 1u;
        ++levels;
        barrier(CLK_GLOBAL_MEM_FENCE | CLK_LOCAL_MEM_FENCE);   /* next frontier written */
    }
    if (lid == 0) {
        state[0] = nf; state[1] = base; state[2] = levels; state[3] = which;
    }
}
