/* Raw builder tree -> canonical BVH: bottom-up bounds, counts and SAH cost (with the
 * optional SAH leaf collapse), then a top-down breadth-first emit that places each
 * node's children side by side after it and lays leaf primitives out contiguously. */
#include "bvh.h"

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

/* One work-item per raw leaf walks towards the root; at each inner node the second
 * child to arrive (atomic visit counter) combines both; the first one stops. */
kernel void raw_bottom_up(global const uint2 *raw, uint n_raw, global const uint *prim_order,
                          global const Box *prim_boxes, global const uint *parent,
                          global volatile uint *visits, global Box *node_box,
                          global uint *node_count, global float *node_cost,
                          global uchar *collapse, float trav_cost, float isect_cost,
                          uint leaf_size, uint max_leaf_size, uint do_collapse)
{
    uint i = get_global_id(0);
    if (i >= n_raw) return;
    uint2 r = raw[i];
    if (!(r.x & RAW_LEAF)) return;
    uint first = r.x & ~RAW_LEAF;
    Box b = box_empty();
    for (uint k = 0; k < r.y; ++k) b = box_union(b, prim_boxes[prim_order[first + k]]);
    node_box[i] = b;
    node_count[i] = r.y;
    node_cost[i] = isect_cost * (float)r.y * box_area(b.lo, b.hi);
    collapse[i] = 0;
    uint cur = i;
    for (;;) {
        uint p = parent[cur];
        if (p == INVALID_INDEX) break;
        mem_fence(CLK_GLOBAL_MEM_FENCE);
        if (atomic_inc(&visits[p]) == 0) break;
        mem_fence(CLK_GLOBAL_MEM_FENCE);
        uint2 c = raw[p];
        Box pb = box_union(node_box[c.x], node_box[c.y]);
        uint cnt = node_count[c.x] + node_count[c.y];
        float area = box_area(pb.lo, pb.hi);
        float inner = trav_cost * area + node_cost[c.x] + node_cost[c.y];
        float leaf = isect_cost * (float)cnt * area;
        uchar make_leaf = do_collapse &&
                          (cnt <= leaf_size || (cnt <= max_leaf_size && leaf <= inner));
        node_box[p] = pb;
        node_count[p] = cnt;
        node_cost[p] = make_leaf ? leaf : inner;
        collapse[p] = make_leaf;
        cur = p;
    }
}

kernel void emit_flags(global const uint *frontier, uint nf, global const uint2 *raw,
                       global const uchar *collapse, global uint *flags)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    uint x = frontier[i];
    flags[i] = (!(raw[x].x & RAW_LEAF) && !collapse[x]) ? 1u : 0u;
}

/* Copies the primitives of raw subtree x, left to right, by a stackless walk. */
inline void emit_subtree_prims(uint x, global const uint2 *raw, global const uint *parent,
                               global const uint *prim_order, global uint *prims_out, uint out)
{
    uint cur = x;
    for (;;) {
        while (!(raw[cur].x & RAW_LEAF)) cur = raw[cur].x;
        uint2 r = raw[cur];
        uint first = r.x & ~RAW_LEAF;
        for (uint k = 0; k < r.y; ++k) prims_out[out++] = prim_order[first + k];
        for (;;) {                       /* climb until we can step to a right sibling */
            if (cur == x) return;
            uint p = parent[cur];
            if (raw[p].x == cur) { cur = raw[p].y; break; }
            cur = p;
        }
    }
}

kernel void emit_level(global const uint *frontier, global const uint *frontier_start, uint nf,
                       uint level_base, uint next_base, global const uint *child_slot,
                       global const uint2 *raw, global const uchar *collapse,
                       global const uint *parent, global const Box *node_box,
                       global const uint *node_count, global const uint *prim_order,
                       global Node *nodes, global uint *prims_out,
                       global uint *next_frontier, global uint *next_start)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    uint x = frontier[i];
    uint start = frontier_start[i];
    uint2 r = raw[x];
    Box b = node_box[x];
    global Node *nd = nodes + level_base + i;
    nd->lo[0] = b.lo.x; nd->lo[1] = b.lo.y; nd->lo[2] = b.lo.z;
    nd->hi[0] = b.hi.x; nd->hi[1] = b.hi.y; nd->hi[2] = b.hi.z;
    if (!(r.x & RAW_LEAF) && !collapse[x]) {
        uint k = 2 * child_slot[i];
        nd->first = next_base + k;
        nd->count = 0;
        next_frontier[k] = r.x;
        next_start[k] = start;
        next_frontier[k + 1] = r.y;
        next_start[k + 1] = start + node_count[r.x];
    } else {
        nd->first = start;
        nd->count = node_count[x];
        emit_subtree_prims(x, raw, parent, prim_order, prims_out, start);
    }
}
