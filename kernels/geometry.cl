/* Triangle bounds, centroids, reductions and the leaf-ordered triangle array. */
#include "bvh.h"

kernel void prim_bounds(global const float *vertices, global const uint *faces, uint n,
                        global Box *boxes, global float4 *centroids)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    uint3 f = vload3(i, faces);
    float4 a = (float4)(vload3(f.x, vertices), 0.0f);
    float4 b = (float4)(vload3(f.y, vertices), 0.0f);
    float4 c = (float4)(vload3(f.z, vertices), 0.0f);
    Box box;
    box.lo = fmin(fmin(a, b), c);
    box.hi = fmax(fmax(a, b), c);
    boxes[i] = box;
    centroids[i] = 0.5f * (box.lo + box.hi);
}

/* One work-item per chunk of boxes; run again on the partials to reach one box. */
kernel void reduce_boxes(global const Box *boxes, uint n, uint chunk, global Box *partial)
{
    uint g = get_global_id(0);
    uint begin = g * chunk;
    if (begin >= n) return;
    uint end = min(n, begin + chunk);
    Box acc = box_empty();
    for (uint i = begin; i < end; ++i) acc = box_union(acc, boxes[i]);
    partial[g] = acc;
}

kernel void reduce_points(global const float4 *points, uint n, uint chunk, global Box *partial)
{
    uint g = get_global_id(0);
    uint begin = g * chunk;
    if (begin >= n) return;
    uint end = min(n, begin + chunk);
    Box acc = box_empty();
    for (uint i = begin; i < end; ++i) {
        acc.lo = fmin(acc.lo, points[i]);
        acc.hi = fmax(acc.hi, points[i]);
    }
    partial[g] = acc;
}

/* Vertices of face prim_order[k] as tris[3k .. 3k+2], the layout traversal reads. */
kernel void gather_triangles(global const float *vertices, global const uint *faces,
                             global const uint *prim_order, uint n, global float4 *tris)
{
    uint k = get_global_id(0);
    if (k >= n) return;
    uint3 f = vload3(prim_order[k], faces);
    tris[3 * k + 0] = (float4)(vload3(f.x, vertices), 0.0f);
    tris[3 * k + 1] = (float4)(vload3(f.y, vertices), 0.0f);
    tris[3 * k + 2] = (float4)(vload3(f.z, vertices), 0.0f);
}
