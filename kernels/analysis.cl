/* Scene analysis: per-face flags reduced by the host's scan. */
#pragma OPENCL FP_CONTRACT OFF
#include "bvh.h"
#include "degenerate.h"

/* 1 for faces the traversal can never hit (bvhcl.Mesh.degenerate_mask): repeated
 * indices or zero area (degenerate.h zero_area; traversal reads such a face as a
 * point). */
kernel void degenerate_flags(global const float *vertices, global const uint *faces, uint n,
                             global uint *flags)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    uint3 f = load_face(faces, i);
    float4 a = load_point(vertices, f.x), b = load_point(vertices, f.y);
    float4 c = load_point(vertices, f.z);
    bool repeated = f.x == f.y || f.y == f.z || f.x == f.z;
    flags[i] = (repeated || zero_area(a, b, c)) ? 1u : 0u;
}
