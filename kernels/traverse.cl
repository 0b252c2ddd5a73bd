/* Binary BVH traversal, one ray per work-item: closest hit, or any hit with ANY_HIT.
 * Options: WANT_UV (barycentrics), COUNT_STEPS (nodes visited, triangles tested per
 * ray), STACK_SIZE (>= tree depth). Results: ray.h's store_result. */
#pragma OPENCL FP_CONTRACT OFF  /* watertightness needs the exact same rounding on both
                                   sides of an edge: no fused multiply-adds */
#include "bvh.h"
#include "ray.h"

#ifndef STACK_SIZE
#define STACK_SIZE 64
#endif

kernel void trace(global const float4 *nodes4, uint n_nodes, global const float *tris,
                  global const uint *prim_ids, global const float *origins,
                  global const float *directions, uint n_rays, global const float *tmin_arr,
                  global const float *tmax_arr, float tmin_s, float tmax_s,
                  global float4 *out, global uint *out_steps)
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
    float tn;
    bool overflow = false;
    bool zero_dir = d.x == 0.0f && d.y == 0.0f && d.z == 0.0f;
    bool active = !zero_dir && n_nodes > 0 && box_hit(nodes4, 0, &ray, tmin, best, &tn);
    uint node = 0;
    while (active) {
        steps_nodes++;
        uint first = as_uint(nodes4[2 * node].w);
        uint count = as_uint(nodes4[2 * node + 1].w);
        if (count == 0) {
            float tl, tr;
            bool hl = box_hit(nodes4, first, &ray, tmin, best, &tl);
            bool hr = box_hit(nodes4, first + 1, &ray, tmin, best, &tr);
            if (hl && hr) {
                uint near_node = first, far_node = first + 1;
                float far_t = tr;
                if (tr < tl) { near_node = first + 1; far_node = first; far_t = tl; }
                if (sp == STACK_SIZE) { overflow = true; break; }
                stack_node[sp] = far_node;
                stack_t[sp] = far_t;
                sp++;
                node = near_node;
                continue;
            }
            if (hl || hr) { node = hl ? first : first + 1; continue; }
        } else {
            for (uint k = first; k < first + count; ++k) {
                float t, u, v;
                steps_tris++;
                if (tri_hit(tris, k, &ray, tmin, best, &t, &u, &v)) {
                    best = t; best_k = (int)k; bu = u; bv = v;
#ifdef ANY_HIT
                    break;
#endif
                }
            }
#ifdef ANY_HIT
            if (best_k >= 0) break;
#endif
        }
        active = false;                  /* pop the nearest box still worth entering */
        while (sp > 0) {
            sp--;
            if (stack_t[sp] <= best) { node = stack_node[sp]; active = true; break; }
        }
    }
    store_result(out, out_steps, i, best_k, best, prim_ids, overflow, bu, bv, steps_nodes,
                 steps_tris);
}
