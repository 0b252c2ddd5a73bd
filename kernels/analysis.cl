/* Scene analysis: per-face flags reduced by the host's scan. */
#pragma OPENCL FP_CONTRACT OFF
#include "bvh.h"

/* 1 for faces the traversal can never hit: repeated indices or a zero cross product
 * (the watertight test's determinant is then zero for every ray). */
kernel void degenerate_flags(global const float *vertices, global const uint *faces, uint n,
                             global uint *flags)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    uint3 f = load_face(faces, i);
    float3 a = load_point(vertices, f.x).xyz, b = load_point(vertices, f.y).xyz;
    float3 c = load_point(vertices, f.z).xyz;
    float3 e1 = b - a, e2 = c - a;
    float3 n3 = (float3)(e1.y * e2.z - e1.z * e2.y, e1.z * e2.x - e1.x * e2.z,
                         e1.x * e2.y - e1.y * e2.x);
    bool repeated = f.x == f.y || f.y == f.z || f.x == f.z;
    flags[i] = (repeated || (n3.x == 0.0f && n3.y == 0.0f && n3.z == 0.0f)) ? 1u : 0u;
}
