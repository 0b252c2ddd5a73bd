/* Wide BVH traversal (WIDTH = 4 or 8), one ray per work-item: closest hit, or any hit
 * with ANY_HIT. One node visit tests all WIDTH child boxes with floatW operations (PoCL
 * runs this divergent loop scalar per work-item but compiles vector types to SIMD).
 * Closest hit visits children near to far: leaf children are intersected at once,
 * nearest first; inner children go on the stack farthest first, the nearest is next.
 * Ray setup is ray.h's (shared with traverse.cl), the slab test has box_hit's
 * semantics, and leaves run tri_hit's watertight arithmetic on 8 triangles at once
 * (leaf_hit, over tri8: leaf-ordered triangles in SoA blocks of 8), so hits are the
 * binary traversal's up to ties between triangles at equal t.
 * Options: WANT_UV, COUNT_STEPS, STACK_SIZE (>= (WIDTH-1) * (depth+1) + 1). Results:
 * ray.h's store_result, as the binary traversal's.
 *
 * Speed: PoCL 3.0 emits OpenCL builtins (select, min, fmax, vload8, isless, popcount...)
 * as out-of-line calls here, so the hot loop uses only operators: vector ?: compiles to
 * a blend, comparisons to masks, and nodes are read through floatW pointers. */
#pragma OPENCL FP_CONTRACT OFF  /* watertightness: no fused multiply-adds */
#include "bvh.h"
#include "ray.h"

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

/* Lane bits of a comparison mask (lanes 0 or -1): bit j set where lane j is. On x86
 * (PoCL compiles for the host, with its feature macros) one movmskps reads the sign
 * bits; elsewhere an AND with the lane bits and an OR reduction, which LLVM compiles
 * to ~7 shuffles and ORs (BVH8 random rays on Sponza 7.2-7.3 -> 7.8-8.2 Mrays/s with the
 * former; Oclgrind and other devices take the latter). */
#if defined(__clang__) && defined(__AVX__)
#define MASK8(m) ((uint)__builtin_ia32_movmskps256(as_float8(m)))
#define MASK4(m) ((uint)__builtin_ia32_movmskps(as_float4(m)))
#else
inline uint mask8_bits(int8 m)
{
    uint8 v = as_uint8(m) & (uint8)(1, 2, 4, 8, 16, 32, 64, 128);
    uint4 a = v.lo | v.hi;
    uint2 b = a.lo | a.hi;
    return b.x | b.y;
}
inline uint mask4_bits(int4 m)
{
    uint4 v = as_uint4(m) & (uint4)(1, 2, 4, 8);
    uint2 b = v.lo | v.hi;
    return b.x | b.y;
}
#define MASK8(m) mask8_bits(m)
#define MASK4(m) mask4_bits(m)
#endif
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

/* set bits of an 8-bit mask (popcount is an out-of-line call on PoCL) */
inline uint bit_count8(uint b)
{
    b = b - ((b >> 1) & 0x55u);
    b = (b & 0x33u) + ((b >> 2) & 0x33u);
    return (b + (b >> 4)) & 0x0Fu;
}

inline float key_dist(uint k)
{
    k &= ~LANE_MASK;
    return as_float((k & 0x80000000u) ? (k & 0x7FFFFFFFu) : ~k);
}

/* Watertight test of one leaf's triangles, 8 at a time: tri_hit's arithmetic lane by
 * lane (same operations, same order, FP_CONTRACT off, so each lane's U, V, W, T and det
 * are bit-identical to tri_hit's). tri8 holds the leaf-ordered triangles in blocks of 8
 * as 9 float8 (v0x v0y v0z v1x ... v2z); a leaf [first, first + count) spans whole or
 * partial blocks, masked. Lanes on an edge in float (U, V or W == 0) are decided by
 * tri_hit itself (its fp64 rule). Closest hit: the nearest accepted lane (ties: lowest
 * index), as tri_hit's loop would pick up to ties of equal t. Returns true on a hit. */
ALWAYS_INLINE bool leaf_hit(global const float8 *tri8, global const float *tris, uint first,
                     uint count, const Ray *r, float tmin, float *best, int *best_k,
                     float *bu, float *bv, uint *n_tested)
{
    const float ox = comp(r->org, r->kx), oy = comp(r->org, r->ky), oz = comp(r->org, r->kz);
    const float8 vox = (float8)(ox), voy = (float8)(oy), voz = (float8)(oz);
    const float8 vsx = (float8)(r->sx), vsy = (float8)(r->sy), vsz = (float8)(r->sz);
    const int8 lanes = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    bool any = false;
    uint end = first + count;
    for (uint b = first >> 3; 8 * b < end; ++b) {
        global const float8 *q = tri8 + (size_t)b * 9;
        int8 idx = (int8)(8 * b) + lanes;
        int8 in = (idx >= (int8)((int)first)) & (idx < (int8)((int)end));
        float8 Az = q[r->kz] - voz, Bz = q[3 + r->kz] - voz, Cz = q[6 + r->kz] - voz;
        float8 Ax = (q[r->kx] - vox) - vsx * Az;
        float8 Ay = (q[r->ky] - voy) - vsy * Az;
        float8 Bx = (q[3 + r->kx] - vox) - vsx * Bz;
        float8 By = (q[3 + r->ky] - voy) - vsy * Bz;
        float8 Cx = (q[6 + r->kx] - vox) - vsx * Cz;
        float8 Cy = (q[6 + r->ky] - voy) - vsy * Cz;
        float8 U = Cx * By - Cy * Bx;
        float8 V = Ax * Cy - Ay * Cx;
        float8 W = Bx * Ay - By * Ax;
        const float8 zero = (float8)(0.0f);
#ifdef HAVE_FP64
        int8 edge = in & ((U == zero) | (V == zero) | (W == zero));
        in &= ~edge;
#endif
        int8 ok = in & ~(((U < zero) | (V < zero) | (W < zero)) & ((U > zero) | (V > zero) | (W > zero)));
        float8 det = U + V + W;
        ok &= det != zero;
        float8 T = U * (vsz * Az) + V * (vsz * Bz) + W * (vsz * Cz);
        int8 flip = det < zero;
        det = flip ? -det : det;
        T = flip ? -T : T;
        ok &= ~((T < (float8)(tmin) * det) | (T >= (float8)(*best) * det));
        *n_tested += (uint)bit_count8(MASK8(in));
        if (MASK8(ok)) {
            float8 inv_det = (float8)(1.0f) / det;
            float8 t = T * inv_det;
            float8 tm = ok ? t : (float8)(INFINITY);
            float4 m4 = OP_MIN(tm.lo, tm.hi);
            float2 m2 = OP_MIN(m4.lo, m4.hi);
            float m = OP_MIN(m2.x, m2.y);
            uint bits = MASK8(ok & (tm == (float8)(m)));
            uint j = bit_count8((bits & (0u - bits)) - 1u);     /* lowest set lane */
            float8 sgn = (U + V + W) < zero ? (float8)(-1.0f) : (float8)(1.0f);
            int8 pick = lanes == (int8)((int)j);        /* other lanes may be inf/NaN */
            float8 uu = pick ? sgn * V * inv_det : zero, vv = pick ? sgn * W * inv_det : zero;
            float4 u4 = uu.lo + uu.hi, v4 = vv.lo + vv.hi;
            float2 u2 = u4.lo + u4.hi, v2 = v4.lo + v4.hi;
            *best = m;
            *best_k = (int)(8 * b + j);
            *bu = u2.x + u2.y;
            *bv = v2.x + v2.y;
            any = true;
#ifdef ANY_HIT
            return true;
#endif
        }
#ifdef HAVE_FP64
        uint eb = MASK8(edge);
        for (uint j = 0; eb && j < 8; ++j) {
            if (!(eb & (1u << j))) continue;
            eb &= ~(1u << j);
            float t, u, v;
            *n_tested += 1;
            if (tri_hit(tris, 8 * b + j, r, tmin, *best, &t, &u, &v)) {
                *best = t; *best_k = (int)(8 * b + j); *bu = u; *bv = v;
                any = true;
#ifdef ANY_HIT
                return true;
#endif
            }
        }
#endif
    }
    return any;
}

kernel void trace_wide(global const floatW *wnodes, uint n_nodes, global const float *tris,
                       global const float8 *tri8,
                       global const uint *prim_ids, global const float *origins,
                       global const float *directions, uint n_rays,
                       global const float *tmin_arr, global const float *tmax_arr,
                       float tmin_s, float tmax_s, global float4 *out, global uint *out_steps)
{
    uint i = get_global_id(0);
    if (i >= n_rays) return;
    float3 o = load_point(origins, i).xyz;
    float3 d = load_point(directions, i).xyz;
    float tmin = tmin_arr ? tmin_arr[i] : tmin_s;
    float best = tmax_arr ? tmax_arr[i] : tmax_s;
    Ray ray = ray_setup(o, d);
    int best_k = -1;
    float bu = 0.0f, bv = 0.0f;
    uint steps_nodes = 0, steps_tris = 0;
    uint stack_node[STACK_SIZE];
    float stack_t[STACK_SIZE];
    uint sp = 0;
    bool overflow = false;
    /* a node is 8 vectors: lo_x lo_y lo_z hi_x hi_y hi_z child count; the near plane of
     * an axis is lo or, for a negative direction component, hi */
    uint nx = ray.neg.x ? 3 : 0, fx = 3 - nx;
    uint ny = ray.neg.y ? 4 : 1, fy = 5 - ny;
    uint nz = ray.neg.z ? 5 : 2, fz = 7 - nz;
    floatW ox = (floatW)(ray.org.x), oy = (floatW)(ray.org.y), oz = (floatW)(ray.org.z);
    floatW ix = (floatW)(ray.inv.x), iy = (floatW)(ray.inv.y), iz = (floatW)(ray.inv.z);
    floatW vtmin = (floatW)(tmin);
    bool zero_dir = d.x == 0.0f && d.y == 0.0f && d.z == 0.0f;
    bool active = !zero_dir && n_nodes > 0;
    uint node = 0;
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
        tf = OP_MIN(tf * ROBUST_FAR, (floatW)(best));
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
            leaf_hit(tri8, tris, pc[j], pc[WIDTH + j], &ray, tmin, &best, &best_k, &bu_, &bv_,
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
                leaf_hit(tri8, tris, pc[j], pc[WIDTH + j], &ray, tmin, &best, &best_k, &bu, &bv,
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
    store_result(out, out_steps, i, best_k, best, prim_ids, overflow, bu, bv, steps_nodes,
                 steps_tris);
}
