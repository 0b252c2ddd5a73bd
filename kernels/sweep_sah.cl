/* Full sweep SAH split choice (the quality reference), run per level over the three
 * centroid-sorted lists that kernels/presorted.cl keeps partitioned per node.
 * sweep_axis: one work-item per (frontier node, axis) sweeps its segment twice: right
 * to left storing the suffix box areas, then left to right evaluating every one of the
 * N-1 split positions with the prefix box. sweep_choose: per node, the cheapest axis
 * and the leaf decision. Costs are unnormalised: C_t*A + C_i*(A_L*N_L + A_R*N_R). */
#include "bvh.h"

/* vmin4/vmax4/box_union/box_area (bvh.h) use plain compares: PoCL compiles the
 * vector fmin/fmax builtins into out-of-line calls. */

#define SPLIT_LEAF 3u

/* Cheaper, or as cheap and more balanced: equal costs (identical boxes) split at the
 * median instead of peeling one primitive off, which keeps depth logarithmic. */
inline int better(float cost, uint imbalance, float best, uint best_imbalance)
{
    return cost < best || (cost == best && imbalance < best_imbalance);
}

kernel void sweep_axis(uint nf, global const uint *f_begin, global const uint *f_end,
                       global const uint *order, uint n, global const Box *boxes,
                       uint leaf_size, global float *suffix_area, global float *best_cost,
                       global uint *best_pos, global float *node_area, float area_scale)
{
    uint g = get_global_id(0);
    if (g >= 3 * nf) return;
    uint i = g / 3, a = g - 3 * i;
    uint b = f_begin[i], e = f_end[i];
    float best = INFINITY;
    uint pos = b + (e - b) / 2;
    if (e - b > leaf_size && e - b >= 2) {
        global const uint *list = order + a * n;
        global float *suf = suffix_area + a * n;
        Box acc = box_empty();
        for (uint p = e - 1; p > b; --p) {
            acc = box_union(acc, boxes[list[p]]);
            suf[p] = scaled_area(acc.lo, acc.hi, area_scale);
        }
        acc = box_union(acc, boxes[list[b]]);
        if (a == 0) node_area[i] = scaled_area(acc.lo, acc.hi, area_scale);
        Box left = box_empty();
        uint best_imb = 0xFFFFFFFFu;
        for (uint p = b + 1; p < e; ++p) {
            left = box_union(left, boxes[list[p - 1]]);
            float c = scaled_area(left.lo, left.hi, area_scale) * (float)(p - b) + suf[p] * (float)(e - p);
            uint imb = 2 * p > b + e ? 2 * p - (b + e) : (b + e) - 2 * p;
            if (better(c, imb, best, best_imb)) { best = c; best_imb = imb; pos = p; }
        }
    }
    best_cost[g] = best;
    best_pos[g] = pos;
}

kernel void sweep_choose(uint nf, global const uint *f_begin, global const uint *f_end,
                         global const uint *order, uint n, global const float4 *centroids,
                         global const float *best_cost, global const uint *best_pos,
                         global const float *node_area, uint leaf_size, uint max_leaf_size,
                         float trav_cost, float isect_cost, uint force_median,
                         global uint *split_axis, global uint *split_pos)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    uint b = f_begin[i], e = f_end[i];
    uint cnt = e - b;
    if (cnt <= leaf_size) { split_axis[i] = SPLIT_LEAF; return; }
    float ext_max;
    uint longest = longest_centroid_axis(centroids, order, n, b, e, &ext_max);
    if (!(ext_max > 0.0f) || force_median) {
        /* All centroids coincide (or the depth guard fired): object median, as binned
         * SAH does (no centroid split exists there). */
        if (cnt <= max_leaf_size) { split_axis[i] = SPLIT_LEAF; return; }
        split_axis[i] = longest;
        split_pos[i] = b + cnt / 2;
        return;
    }
    uint axis = 0;
    for (uint a = 1; a < 3; ++a)
        if (best_cost[3 * i + a] < best_cost[3 * i + axis]) axis = a;
    float area = node_area[i];
    float split = trav_cost * area + isect_cost * best_cost[3 * i + axis];
    float leaf = isect_cost * (float)cnt * area;
    if (split >= leaf && cnt <= max_leaf_size) { split_axis[i] = SPLIT_LEAF; return; }
    split_axis[i] = axis;
    split_pos[i] = best_pos[3 * i + axis];
}
