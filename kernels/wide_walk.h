/* The wide BVH walk of one ray (WIDTH = 4 or 8), closest hit or, with ANY_HIT, any
 * hit, from a given node: traverse_wide.cl runs it from the root for each ray, and
 * traverse_packet.cl for the rays of a packet that go on alone. One node visit tests all
 * WIDTH child boxes with floatW operations (PoCL runs this divergent loop scalar per
 * work-item but compiles vector types to SIMD). Closest hit visits children near to
 * far: leaf children are intersected at once, nearest first; inner children go on the
 * stack farthest first, the nearest is next. The slab test has box_hit's semantics, and
 * leaves run leaf8.h's leaf_hit (tri_hit's watertight arithmetic on 8 triangles at
 * once) as in the binary traversal, so hits are the binary traversal's up to ties
 * between triangles at equal t in different leaves. STACK_SIZE >= (WIDTH-1) * (depth+1)
 * + 1. Include after ray.h and leaf8.h.
 *
 * Speed: PoCL 3.0 emits OpenCL builtins (select, min, fmax, vload8, isless, popcount...)
 * as out-of-line calls here, so the hot loop uses only operators: vector ?: compiles to
 * a blend, comparisons to masks, and nodes are read through floatW pointers. */
#ifndef BVHCL_WIDE_WALK_H
#define BVHCL_WIDE_WALK_H

#ifndef WIDTH
#define WIDTH 8
#endif
#ifndef STACK_SIZE
#define STACK_SIZE 64
#endif

#if WIDTH == 8
typedef float8 floatW;
typedef uint8 uintW;
typedef int8 intW;
#define as_uintW as_uint8
#define LANES ((uint8)(0, 1, 2, 3, 4, 5, 6, 7))
#elif WIDTH == 4
typedef float4 floatW;
typedef uint4 uintW;
typedef int4 intW;
#define as_uintW as_uint4
#define LANES ((uint4)(0, 1, 2, 3))
#else
#error "WIDTH must be 4 or 8"
#endif
#define LANE_MASK ((uint)(WIDTH - 1))
#define KEY_NONE 0xFFFFFFFFu
#if WIDTH == 8
#define HREDUCE(name, OP) inline uint name(uint8 v) { uint4 a = OP(v.lo, v.hi); \
    uint2 b = OP(a.lo, a.hi); return OP(b.x, b.y); }
#else
#define HREDUCE(name, OP) inline uint name(uint4 v) { uint2 b = OP(v.lo, v.hi); \
    return OP(b.x, b.y); }
#endif
HREDUCE(hmin, OP_MIN)
HREDUCE(hmax, OP_MAX)

#if WIDTH == 8
#define MASKW(m) MASK8(m)
#else
#define MASKW(m) MASK4(m)
#endif

/* Order-preserving float -> uint with the low bits replaced by the lane: one uint min
 * or max then sorts children by distance. Dropping those bits only lowers the distance
 * (conservative when it is later compared against the closest hit). */
inline uintW dist_keys(floatW t)
{
    uintW u = as_uintW(t);
    uintW ord = u ^ (((uintW)(0) - (u >> 31)) | (uintW)(0x80000000u));  /* neg: ~u */
    return (ord & (uintW)(~LANE_MASK)) | LANES;
}

inline float key_dist(uint k)
{
    k &= ~LANE_MASK;
    return as_float((k & 0x80000000u) ? (k & 0x7FFFFFFFu) : ~k);
}

/* Ray `ray` (ray_setup's; finite, direction not zero) from wide node `node` with the
 * hit so far (*best: its t, or tmax; *best_k -1 for none): the closest hit, or the
 * first for ANY_HIT, replaces it. *overflow: the stack overflowed (the walk stopped). */
ALWAYS_INLINE void wide_walk(global const floatW *wnodes, global const float8 *tri8, uint node,
                             const Ray *ray, float tmin, float *best_io, int *best_k_io,
                             float *bu_io, float *bv_io, uint *steps_nodes_io,
                             uint *steps_tris_io, bool *overflow_io)
{
    float best = *best_io, bu = *bu_io, bv = *bv_io;
    int best_k = *best_k_io;
    uint steps_nodes = *steps_nodes_io, steps_tris = *steps_tris_io;
    uint stack_node[STACK_SIZE];
    float stack_t[STACK_SIZE];
    uint sp = 0;
    bool overflow = false;
    /* a node is 8 vectors: lo_x lo_y lo_z hi_x hi_y hi_z child count; the near plane of
     * an axis is lo or, for a negative direction component, hi */
    uint nx = ray->neg.x ? 3 : 0, fx = 3 - nx;
    uint ny = ray->neg.y ? 4 : 1, fy = 5 - ny;
    uint nz = ray->neg.z ? 5 : 2, fz = 7 - nz;
    floatW ox = (floatW)(ray->org.x), oy = (floatW)(ray->org.y), oz = (floatW)(ray->org.z);
    floatW ix = (floatW)(ray->inv.x), iy = (floatW)(ray->inv.y), iz = (floatW)(ray->inv.z);
    floatW vtmin = (floatW)(tmin);
    bool active = true;
    while (active) {
        steps_nodes++;
        global const floatW *p = wnodes + (size_t)node * 8;
        global const uint *pc = (global const uint *)(p + 6);
        /* Robust slab test as ray.h's box_hit. NaN (0 * inf: origin on a plane of a
         * zero-direction axis) fails every comparison, so each OP_MAX / OP_MIN below
         * keeps its non-NaN right operand: NaN near distances count as -inf, far ones
         * as +inf, exactly box_hit's mapping. */
        floatW tn = OP_MAX((p[nx] - ox) * ix, vtmin);
        tn = OP_MAX((p[ny] - oy) * iy, tn);
        tn = OP_MAX((p[nz] - oz) * iz, tn);
        floatW tf = OP_MIN((p[fx] - ox) * ix, (floatW)(INFINITY));
        tf = OP_MIN((p[fy] - oy) * iy, tf);
        tf = OP_MIN((p[fz] - oz) * iz, tf);
        tf = OP_MIN(ROBUST_WIDEN(tf, floatW), (floatW)(best));
        /* through uint pointers: child and count as floats would be denormals, which a
         * flush-to-zero device may zero */
        uintW child = ((global const uintW *)(p + 6))[0];
        uintW count = ((global const uintW *)(p + 6))[1];
        intW hit = (tn <= tf) & (child != (uintW)(INVALID_INDEX));
        intW is_leaf = count != (uintW)(0);
        uint hit_bits = MASKW(hit);
        uint leaf_bits = hit_bits & MASKW(is_leaf);
        uint inner_bits = hit_bits & ~leaf_bits;
#ifdef ANY_HIT
        /* any hit: order does not matter, stop at the first triangle hit */
        for (uint j = 0; leaf_bits && j < WIDTH; ++j) {
            if (!(leaf_bits & (1u << j))) continue;
            leaf_bits &= ~(1u << j);
            float bu_, bv_;
            leaf_hit(tri8, pc[j], pc[WIDTH + j], ray, tmin, &best, &best_k, &bu_, &bv_,
                     &steps_tris);
            if (best_k >= 0) break;
        }
        if (best_k >= 0) break;
        uint nxt = INVALID_INDEX;
        for (uint j = 0; inner_bits && j < WIDTH; ++j) {
            if (!(inner_bits & (1u << j))) continue;
            inner_bits &= ~(1u << j);
            if (nxt == INVALID_INDEX) { nxt = pc[j]; continue; }
            if (sp == STACK_SIZE) { overflow = true; active = false; break; }
            stack_node[sp] = pc[j];
            stack_t[sp] = -INFINITY;
            sp++;
        }
        if (!active) break;
        if (nxt != INVALID_INDEX) { node = nxt; continue; }
#else
        uintW keys = dist_keys(tn);
        if (leaf_bits) {
            /* leaves nearest first; stop once the next one starts beyond the best hit */
            uintW lk = (hit & is_leaf) ? keys : (uintW)(KEY_NONE);
            for (;;) {
                uint key = hmin(lk);
                if (key == KEY_NONE || key_dist(key) > best) break;
                uint j = key & LANE_MASK;
                lk = LANES == (uintW)(j) ? (uintW)(KEY_NONE) : lk;
                leaf_hit(tri8, pc[j], pc[WIDTH + j], ray, tmin, &best, &best_k, &bu, &bv,
                         &steps_tris);
            }
        }
        if (inner_bits) {
            /* inner children still no farther than the best hit */
            intW in = hit & ~is_leaf & (tn <= (floatW)(best));
            uint in_bits = MASKW(in);
            if (in_bits) {
                uint n_in = bit_count8(in_bits);
                uintW in_keys = in ? keys : (uintW)(0);
                uint near_key = hmin(in ? keys : (uintW)(KEY_NONE));
                if (sp + n_in - 1 > STACK_SIZE) { overflow = true; break; }
                for (uint c = 1; c < n_in; ++c) {      /* push the others, farthest first */
                    uint key = hmax(in_keys);
                    uint j = key & LANE_MASK;
                    in_keys = LANES == (uintW)(j) ? (uintW)(0) : in_keys;
                    stack_node[sp] = pc[j];
                    stack_t[sp] = key_dist(key);
                    sp++;
                }
                node = pc[near_key & LANE_MASK];
                continue;
            }
        }
#endif
        active = false;                  /* pop the nearest box still worth entering */
        while (sp > 0) {
            sp--;
            if (stack_t[sp] <= best) { node = stack_node[sp]; active = true; break; }
        }
    }
    *best_io = best; *best_k_io = best_k; *bu_io = bu; *bv_io = bv;
    *steps_nodes_io = steps_nodes; *steps_tris_io = steps_tris;
    *overflow_io = overflow;
}

#endif
