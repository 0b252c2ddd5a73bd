/* SAH cost of a canonical tree on the device (bvhcl.cost.sah_cost's sum, for per-frame
 * use where reading the nodes back would cost more than the sum): each work-item sums
 * CHUNK consecutive nodes' terms, traversal_cost * SA for inner nodes and
 * intersection_cost * count * SA for leaves, with Kahan compensation; the host adds the
 * partials in float64 and divides by the root's area (partials[n_chunks]). Extents are
 * scaled by 1 / the root's largest extent first, so areas stay near 1 and a scene of
 * 1e20 units does not overflow float32 (the ratio is what the SAH reports). */
#include "bvh.h"

#define CHUNK 512

inline float4 root_scale(global const float4 *n4)
{
    float4 e = n4[1] - n4[0];
    float m = OP_MAX(OP_MAX(e.x, e.y), e.z);
    return (float4)(m > 0.0f ? 1.0f / m : 1.0f);
}

kernel void sah_partials(global const float4 *n4, uint n, float trav_cost, float isect_cost,
                         global float *partials)
{
    uint g = get_global_id(0);
    uint begin = g * CHUNK;
    if (begin >= n) return;
    uint end = OP_MIN(n, begin + CHUNK);
    float4 scale = root_scale(n4);
    float sum = 0.0f, comp = 0.0f;
    for (uint i = begin; i < end; ++i) {
        float4 lo = n4[2 * i], hi = n4[2 * i + 1];
        uint count = as_uint(hi.w);
        float a = box_area((float4)(0.0f), (hi - lo) * scale);
        float term = count ? isect_cost * (float)count * a : trav_cost * a;
        float y = term - comp;               /* Kahan: keeps the chunk sum to ~1 ulp */
        float t = sum + y;
        comp = (t - sum) - y;
        sum = t;
    }
    partials[g] = sum;
    if (g == 0) partials[(n + CHUNK - 1) / CHUNK] = box_area((float4)(0.0f), (n4[1] - n4[0]) * scale);
}
