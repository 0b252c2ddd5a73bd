/* Binary BVH traversal, one ray per work-item: closest hit, or any hit with ANY_HIT.
 * Leaves are tested 8 triangles at a time (leaf8.h, shared with the wide traversal;
 * ~15% more rays/s than one tri_hit per triangle). Options: WANT_UV (barycentrics), COUNT_STEPS (nodes visited, triangles tested per
 * ray), STACK_SIZE (>= tree depth). Results: ray.h's store_result. */
#pragma OPENCL FP_CONTRACT OFF  /* watertightness needs the exact same rounding on both
                                   sides of an edge: no fused multiply-adds */
#include "bvh.h"
#include "ray.h"
#include "leaf8.h"

#ifndef STACK_SIZE
#define STACK_SIZE 64
#endif

/* Both children of an inner node (nodes first and first + 1, one 64-byte line) against
 * the ray in one pass of float8 operations, lanes (x, y, z, -) per child: box_hit's
 * arithmetic lane by lane (same operations, same order, same NaN mapping), so the hits
 * and step counts are those of two box_hit calls. The w lanes hold the children's first
 * and count, uint bits that are denormal floats: masked to zero before any arithmetic
 * (denormal operands slow PoCL's vector code several times). */
typedef struct { float8 org, inv; int8 neg; } Ray2;

inline Ray2 ray2_setup(const Ray *r)
{
    Ray2 q;
    q.org = (float8)(r->org, 0.0f, r->org, 0.0f);
    q.inv = (float8)(r->inv, 0.0f, r->inv, 0.0f);
    q.neg = (int8)(r->neg, 0, r->neg, 0);
    return q;
}

ALWAYS_INLINE uint children_hit(global const float4 *nodes4, uint first, const Ray2 *q,
                                float tmin, float tmax, float *tl, float *tr, uint2 *fl,
                                uint2 *fr)
{
    global const float4 *c = nodes4 + 2 * first;
    float4 l0 = c[0], l1 = c[1], r0 = c[2], r1 = c[3];
    *fl = (uint2)(as_uint(l0.w), as_uint(l1.w));
    *fr = (uint2)(as_uint(r0.w), as_uint(r1.w));
    const uint8 xyz = (uint8)(~0u, ~0u, ~0u, 0u, ~0u, ~0u, ~0u, 0u);
    float8 lo = as_float8(as_uint8((float8)(l0, r0)) & xyz);
    float8 hi = as_float8(as_uint8((float8)(l1, r1)) & xyz);
    float8 tn = ((q->neg ? hi : lo) - q->org) * q->inv;
    float8 tf = ((q->neg ? lo : hi) - q->org) * q->inv;
    float2 n = RAY_MAX(tn.s26, RAY_MAX(tn.s15, RAY_MAX(tn.s04, (float2)(tmin))));
    float2 f = RAY_MIN(tf.s26, RAY_MIN(tf.s15, RAY_MIN(tf.s04, (float2)(INFINITY))));
    f = RAY_MIN(ROBUST_WIDEN(f, float2), (float2)(tmax));
    *tl = n.x;
    *tr = n.y;
    return (n.x <= f.x ? 1u : 0u) | (n.y <= f.y ? 2u : 0u);
}

kernel void trace(global const float4 *nodes4, uint n_nodes, global const float8 *tri8,
                  float tri_scale, global const uint *prim_ids, global const float *origins,
                  global const float *directions, uint n_rays, global const float *tmin_arr,
                  global const float *tmax_arr, float tmin_s, float tmax_s,
                  global float *out, global uint *out_steps)
{
    uint i = get_global_id(0);
    if (i >= n_rays) return;
    float3 o = load_point(origins, i).xyz;
    float3 d = load_point(directions, i).xyz;
    float tmin = tmin_arr ? tmin_arr[i] : tmin_s;
    float best = tmax_arr ? tmax_arr[i] : tmax_s;
    Ray ray = ray_setup(o, d, tri_scale);
    Ray2 ray2 = ray2_setup(&ray);
    int best_k = -1;
    float bu = 0.0f, bv = 0.0f;
    uint steps_nodes = 0, steps_tris = 0;
    uint stack_node[STACK_SIZE];
    float stack_t[STACK_SIZE];
    uint sp = 0;
    float tn;
    bool overflow = false;
    bool zero_dir = ray_dir_zero(d);
    bool bad_ray = ray_not_finite(o, d);
    bool active = !zero_dir && !bad_ray && n_nodes > 0 &&
                  box_hit(nodes4, 0, &ray, tmin, best, &tn);
    uint node = 0;
    /* (first, count) of the node entered: read with its parent's children, or loaded */
    uint2 fc = active ? (uint2)(as_uint(nodes4[0].w), as_uint(nodes4[1].w)) : (uint2)(0u);
    while (active) {
        steps_nodes++;
        uint first = fc.x, count = fc.y;
        if (count == 0) {
            float tl, tr;
            uint2 fl, fr;
            uint h = children_hit(nodes4, first, &ray2, tmin, best, &tl, &tr, &fl, &fr);
            if (h == 3u) {
                uint near_node = first, far_node = first + 1;
                float far_t = tr;
                uint2 near_fc = fl;
                if (tr < tl) { near_node = first + 1; far_node = first; far_t = tl; near_fc = fr; }
                if (sp == STACK_SIZE) { overflow = true; break; }
                stack_node[sp] = far_node;
                stack_t[sp] = far_t;
                sp++;
                node = near_node;
                fc = near_fc;
                continue;
            }
            if (h) { node = h == 1u ? first : first + 1; fc = h == 1u ? fl : fr; continue; }
        } else {
            leaf_hit(tri8, first, count, &ray, tmin, &best, &best_k, &bu, &bv, &steps_tris);
#ifdef ANY_HIT
            if (best_k >= 0) break;
#endif
        }
        active = false;                  /* pop the nearest box still worth entering */
        while (sp > 0) {
            sp--;
            if (stack_t[sp] <= best) { node = stack_node[sp]; active = true; break; }
        }
        if (active) fc = (uint2)(as_uint(nodes4[2 * node].w), as_uint(nodes4[2 * node + 1].w));
    }
    best = final_t((global const float *)tri8, tri_scale, best_k, best, origins, directions, i,
                   tmin_arr, tmax_arr, tmin_s, tmax_s);
    store_result(out, out_steps, i, n_rays, best_k, best, prim_ids, overflow, bad_ray, bu, bv,
                 steps_nodes, steps_tris);
}
