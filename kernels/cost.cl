/* SAH cost of a canonical tree on the device (bvhcl.cost.sah_cost's sum, for per-frame
 * use where reading the nodes back would cost more than the sum): each work-item sums
 * CHUNK consecutive nodes' terms, traversal_cost * SA for inner nodes and
 * intersection_cost * count * SA for leaves, with Kahan compensation; the host adds the
 * partials in float64 and divides by the root's area (partials[n_chunks]). */
#include "bvh.h"

#define CHUNK 512

kernel void sah_partials(global const float4 *n4, uint n, float trav_cost, float isect_cost,
                         global float *partials)
{
    uint g = get_global_id(0);
    uint begin = g * CHUNK;
    if (begin >= n) return;
    uint end = OP_MIN(n, begin + CHUNK);
    float sum = 0.0f, comp = 0.0f;
    for (uint i = begin; i < end; ++i) {
        float4 lo = n4[2 * i], hi = n4[2 * i + 1];
        uint count = as_uint(hi.w);
        float a = box_area(lo, hi);
        float term = count ? isect_cost * (float)count * a : trav_cost * a;
        float y = term - comp;               /* Kahan: keeps the chunk sum to ~1 ulp */
        float t = sum + y;
        comp = (t - sum) - y;
        sum = t;
    }
    partials[g] = sum;
    if (g == 0) {
        float4 lo = n4[0], hi = n4[1];
        partials[(n + CHUNK - 1) / CHUNK] = box_area(lo, hi);
    }
}
