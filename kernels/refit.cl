/* Refit: new vertex positions, same topology. A full refit (and a partial one of more
 * than bvhcl.refit.WALK_ABOVE of the faces) is one launch of refit_walk: each leaf's
 * work-item updates its leaf, then climbs while it is the second child to arrive at the
 * parent (handoff.h), so no work-item ever waits on another. A smaller partial refit
 * launches refit_leaves over the changed leaves, then refit_inner once per level of
 * their ancestors, deepest first (in the canonical layout a level only reads the level
 * below it). Every node is recomputed from scratch by the same formula, the
 * children's boxes taken left then right, so a partial refit writes exactly the bytes
 * a full one does. Triangles are read through the faces in leaf order (faces[prim_ids],
 * kept by the host): one sequential read per slot instead of a random one. */
#include "bvh.h"
#include "degenerate.h"
#include "handoff.h"

/* Leaves up to this size run a fixed-trip loop, which PoCL vectorises across
 * work-items (~10% faster than a loop bounded by each leaf's count); larger ones
 * finish in a tail loop. */
#define LEAF_UNROLL 4

inline void store_box(global Node *nd, float4 lo, float4 hi)
{
    nd->lo[0] = lo.x; nd->lo[1] = lo.y; nd->lo[2] = lo.z;
    nd->hi[0] = hi.x; nd->hi[1] = hi.y; nd->hi[2] = hi.z;
}

/* Inner node k from its two children, left then right. A Node is two float4s: (lo,
 * first) and (hi, count); whole-float4 loads and stores (the w lanes carried through
 * untouched) are ~2x faster on PoCL than per-field ones. Through handoff.h because
 * refit_walk passes nodes between work-items (plain accesses under OpenCL C 2.0+; a
 * plain read of the w lanes would race the parent's atomic read under 1.2). Forced
 * inline, as leaf_box: left as calls, they cost refit_walk ~6% (11.0 -> 10.3 ms on
 * icosphere(8), interleaved). */
ALWAYS_INLINE void refit_inner_node(global float4 *n4, uint k)
{
    float4 a = handoff_load_float4(n4 + 2 * k), b = handoff_load_float4(n4 + 2 * k + 1);
    uint c = as_uint(a.w);
    float4 l0 = handoff_load_float4(n4 + 2 * c), l1 = handoff_load_float4(n4 + 2 * c + 1);
    float4 r0 = handoff_load_float4(n4 + 2 * c + 2), r1 = handoff_load_float4(n4 + 2 * c + 3);
    float4 lo = vmin4(l0, r0), hi = vmax4(l1, r1);
    handoff_store_float4(n4 + 2 * k, (float4)(lo.xyz, a.w));
    handoff_store_float4(n4 + 2 * k + 1, (float4)(hi.xyz, b.w));
}

/* The face in slot s (slot_faces = faces in leaf order): corners into slot s of tri8
 * (bvh.h's layout, gather_triangles', which traversal reads; in its units, times the
 * tree's tri_scale) and into the running box (mesh units). */
inline void gather_slot(uint s, global const float *vertices, global const uint *slot_faces,
                        float ts, global float *tri8, float4 *lo, float4 *hi)
{
    uint3 f = load_face(slot_faces, s);
    float4 a = load_point(vertices, f.x), b = load_point(vertices, f.y), c = load_point(vertices, f.z);
    *lo = vmin4(*lo, vmin4(vmin4(a, b), c));
    *hi = vmax4(*hi, vmax4(vmax4(a, b), c));
    traced_corners(&a, &b, &c);
    a *= ts; b *= ts; c *= ts;
    global float *t8 = tri8 + tri8_at(s, 0, 0);
    t8[0] = a.x; t8[8] = a.y; t8[16] = a.z;
    t8[24] = b.x; t8[32] = b.y; t8[40] = b.z;
    t8[48] = c.x; t8[56] = c.y; t8[64] = c.z;
}

/* The box of the leaf holding slots [first, first + count), regathering their
 * triangles. */
ALWAYS_INLINE void leaf_box(uint first, uint count, global const float *vertices,
                            global const uint *slot_faces, float ts, global float *tri8,
                            float4 *lo, float4 *hi)
{
    *lo = (float4)(INFINITY);
    *hi = (float4)(-INFINITY);
    for (uint j = 0; j < LEAF_UNROLL; ++j)
        if (j < count) gather_slot(first + j, vertices, slot_faces, ts, tri8, lo, hi);
    for (uint j = LEAF_UNROLL; j < count; ++j)
        gather_slot(first + j, vertices, slot_faces, ts, tri8, lo, hi);
}

/* Leaves list[begin + i]: regather their faces and take the exact min/max of the
 * corners. */
kernel void refit_leaves(global const uint *list, uint begin, uint n,
                         global const float *vertices, global const uint *slot_faces,
                         global Node *nodes, global float *tri8, float tri_scale)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    uint k = list[begin + i];
    float4 lo, hi;
    leaf_box(nodes[k].first, nodes[k].count, vertices, slot_faces, tri_scale, tri8, &lo, &hi);
    store_box(nodes + k, lo, hi);
}

/* Full refit in one launch: leaves[i]'s work-item updates that leaf, then walks up
 * (parent[]: INVALID_INDEX at the root); at each parent the first child to arrive
 * stops and the second computes the parent (refit_inner_node). Nodes pass between
 * work-items, so every node access here goes through handoff.h. Each second arriver
 * sets the counter back to 0 (nobody else touches it in this launch), so visits[] is
 * all zero before every walk. */
kernel void refit_walk(global const uint *leaves, uint n, global const float *vertices,
                       global const uint *slot_faces, global const uint *parent,
                       global uint *visits, global float4 *n4, global float *tri8,
                       float tri_scale)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    uint k = leaves[i];
    float4 a = handoff_load_float4(n4 + 2 * k), b = handoff_load_float4(n4 + 2 * k + 1);
    float4 lo, hi;
    leaf_box(as_uint(a.w), as_uint(b.w), vertices, slot_faces, tri_scale, tri8, &lo, &hi);
    handoff_store_float4(n4 + 2 * k, (float4)(lo.xyz, a.w));
    handoff_store_float4(n4 + 2 * k + 1, (float4)(hi.xyz, b.w));
    for (uint p = parent[k]; p != INVALID_INDEX; p = parent[p]) {
        if (handoff_arrive(visits + p) == 0u) return;    /* the sibling is not done yet */
        handoff_store_uint(visits + p, 0u);
        refit_inner_node(n4, p);
    }
}

/* Inner nodes list[begin + i], all on one level: the union of the two child boxes. */
kernel void refit_inner(global const uint *list, uint begin, uint n, global Node *nodes)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    uint k = list[begin + i];
    refit_inner_node((global float4 *)nodes, k);
}

/* A run of small levels (deepest first) in one launch of one work-group: its items
 * share each level's nodes and meet at a barrier (uniform: every item runs every
 * level) before the next level up, which is legal OpenCL and saves the ~0.1 ms a
 * launch costs per level on PoCL. levels[k] .. levels[k + 1] index the list; the
 * level starts are stored in the list buffer itself, from list[levels_at] (one buffer
 * per refit). */
kernel void refit_inner_run(global const uint *list, uint levels_at, uint n_levels,
                            global Node *nodes)
{
    global const uint *levels = list + levels_at;
    uint lid = get_local_id(0), size = get_local_size(0);
    for (uint lv = 0; lv < n_levels; ++lv) {
        uint end = levels[lv + 1];
        for (uint i = levels[lv] + lid; i < end; i += size) {
            uint k = list[i];
            refit_inner_node((global float4 *)nodes, k);
        }
        barrier(CLK_GLOBAL_MEM_FENCE);
    }
}

#ifdef WIDTH
/* Wide nodes (W = WIDTH, DESIGN.md layout: lo_x[W] lo_y[W] lo_z[W] hi_x[W] hi_y[W]
 * hi_z[W] child[W] count[W], 32 W bytes), addressed as 8 W words so this needs no
 * struct. list[begin + i], all on one level: every slot's box again, leaf slots from
 * their faces (regathering their triangles into tri8),
 * inner slots as the union of the child node's valid slots (one level deeper, done
 * already). */
#define WORDS (8 * WIDTH)

kernel void refit_wide(global const uint *list, uint begin, uint n,
                       global const float *vertices, global const uint *slot_faces,
                       global float *wnodes, global float *tri8, float tri_scale)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    global float *nd = wnodes + (size_t)list[begin + i] * WORDS;
    global const uint *child = (global const uint *)(nd + 6 * WIDTH);
    global const uint *count = child + WIDTH;
    for (uint j = 0; j < WIDTH; ++j) {
        uint c = child[j], cnt = count[j];
        if (cnt == 0 && c == INVALID_INDEX) continue;          /* empty slot: as it was */
        float4 lo = (float4)(INFINITY), hi = (float4)(-INFINITY);
        if (cnt > 0) {
            for (uint s = c; s < c + cnt; ++s)
                gather_slot(s, vertices, slot_faces, tri_scale, tri8, &lo, &hi);
        } else {
            global const float *cn = wnodes + (size_t)c * WORDS;
            global const uint *cc = (global const uint *)(cn + 6 * WIDTH);
            for (uint k = 0; k < WIDTH; ++k) {
                if (cc[WIDTH + k] == 0 && cc[k] == INVALID_INDEX) continue;
                lo = vmin4(lo, (float4)(cn[k], cn[WIDTH + k], cn[2 * WIDTH + k], 0.0f));
                hi = vmax4(hi, (float4)(cn[3 * WIDTH + k], cn[4 * WIDTH + k], cn[5 * WIDTH + k], 0.0f));
            }
        }
        nd[j] = lo.x; nd[WIDTH + j] = lo.y; nd[2 * WIDTH + j] = lo.z;
        nd[3 * WIDTH + j] = hi.x; nd[4 * WIDTH + j] = hi.y; nd[5 * WIDTH + j] = hi.z;
    }
}
#endif
