/* Wide BVH traversal (WIDTH = 4 or 8), one ray per work-item: closest hit, or any hit
 * with ANY_HIT: wide_walk.h's walk from the root. Ray setup is ray.h's (shared with
 * traverse.cl). Options: WANT_UV, COUNT_STEPS, STACK_SIZE (wide_walk.h). Results:
 * ray.h's store_result, as the binary traversal's. */
#pragma OPENCL FP_CONTRACT OFF  /* watertightness: no fused multiply-adds */
#include "bvh.h"
#include "ray.h"
#include "leaf8.h"
#include "wide_walk.h"

kernel void trace_wide(global const floatW *wnodes, uint n_nodes, global const float8 *tri8,
                       float tri_scale, global const uint *prim_ids, global const float *origins,
                       global const float *directions, uint n_rays,
                       global const float *tmin_arr, global const float *tmax_arr,
                       float tmin_s, float tmax_s, global float *out, global uint *out_steps)
{
    uint i = get_global_id(0);
    if (i >= n_rays) return;
    float3 o = load_point(origins, i).xyz;
    float3 d = load_point(directions, i).xyz;
    float tmin = tmin_arr ? tmin_arr[i] : tmin_s;
    float best = tmax_arr ? tmax_arr[i] : tmax_s;
    Ray ray = ray_setup(o, d, tri_scale);
    int best_k = -1;
    float bu = 0.0f, bv = 0.0f;
    uint steps_nodes = 0, steps_tris = 0;
    bool overflow = false;
    bool bad_ray = ray_not_finite(o, d);
    if (!ray_dir_zero(d) && !bad_ray && n_nodes > 0)
        wide_walk(wnodes, tri8, 0, &ray, tmin, &best, &best_k, &bu, &bv, &steps_nodes,
                  &steps_tris, &overflow);
    best = final_t((global const float *)tri8, tri_scale, best_k, best, origins, directions, i,
                   tmin_arr, tmax_arr, tmin_s, tmax_s);
    store_result(out, out_steps, i, n_rays, best_k, best, prim_ids, overflow, bad_ray, bu, bv,
                 steps_nodes, steps_tris);
}
