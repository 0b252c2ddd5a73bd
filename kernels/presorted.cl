/* Level-by-level top-down building over three centroid-sorted primitive lists (one per
 * axis, each n long, stored axis after axis). Each level the builder's choose kernel
 * picks a split position in one list; the primitives left of it are marked, and all
 * three lists are partitioned stably within each segment, so they stay sorted.
 * seg[p] is the frontier index of the node owning position p, or INVALID_INDEX.
 * split_axis 0..2 splits at split_pos; SPLIT_LEAF makes a leaf. */
#include "bvh.h"

#define SPLIT_LEAF 3u

kernel void split_flags(global const uint *split_axis, uint nf, global uint *flags)
{
    uint i = get_global_id(0);
    if (i < nf) flags[i] = split_axis[i] < SPLIT_LEAF ? 1u : 0u;
}

/* Writes the frontier's raw nodes and the next level's frontier (children in pairs). */
kernel void presorted_emit(global const uint *f_node, global const uint *f_begin,
                           global const uint *f_end, uint nf, global const uint *split_axis,
                           global const uint *split_pos, global const uint *slot,
                           uint next_node_base, global uint2 *raw, global uint *n_node,
                           global uint *n_begin, global uint *n_end)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    uint node = f_node[i], begin = f_begin[i], end = f_end[i];
    if (split_axis[i] >= SPLIT_LEAF) {
        raw[node] = (uint2)(RAW_LEAF | begin, end - begin);
        return;
    }
    uint k = 2 * slot[i];
    uint c = next_node_base + k;
    uint mid = split_pos[i];
    raw[node] = (uint2)(c, c + 1);
    n_node[k] = c;     n_begin[k] = begin; n_end[k] = mid;
    n_node[k + 1] = c + 1; n_begin[k + 1] = mid; n_end[k + 1] = end;
}

kernel void presorted_mark_side(global const uint *seg, uint n, global const uint *order,
                                global const uint *split_axis, global const uint *split_pos,
                                global uchar *side)
{
    uint p = get_global_id(0);
    if (p >= n) return;
    uint fi = seg[p];
    if (fi == INVALID_INDEX) return;
    uint a = split_axis[fi];
    if (a >= SPLIT_LEAF) return;
    side[order[a * n + p]] = p < split_pos[fi];
}

kernel void presorted_flags(global const uint *seg, uint n, global const uint *order,
                            global const uint *split_axis, global const uchar *side,
                            global uint *flags)
{
    uint j = get_global_id(0);
    if (j >= 3 * n) return;
    uint p = j % n;
    uint fi = seg[p];
    flags[j] = (fi != INVALID_INDEX && split_axis[fi] < SPLIT_LEAF) ? (uint)side[order[j]] : 0u;
}

/* scanned = exclusive scan of presorted_flags over all 3n positions, so the left count
 * before p within p's segment is scanned[j] - scanned[segment begin]. */
kernel void presorted_scatter(global const uint *seg, uint n, global const uint *order_in,
                              global const uint *split_axis, global const uint *split_pos,
                              global const uint *f_begin, global const uchar *side,
                              global const uint *scanned, global uint *order_out)
{
    uint j = get_global_id(0);
    if (j >= 3 * n) return;
    uint a = j / n, p = j - a * n;
    uint fi = seg[p];
    uint v = order_in[j];
    if (fi == INVALID_INDEX || split_axis[fi] >= SPLIT_LEAF) {
        order_out[j] = v;
        return;
    }
    uint begin = f_begin[fi];
    uint mid = split_pos[fi];
    uint left_before = scanned[j] - scanned[a * n + begin];
    uint q = side[v] ? begin + left_before : mid + (p - begin - left_before);
    order_out[a * n + q] = v;
}

kernel void presorted_update_seg(global uint *seg, uint n, global const uint *split_axis,
                                 global const uint *split_pos, global const uint *slot)
{
    uint p = get_global_id(0);
    if (p >= n) return;
    uint fi = seg[p];
    if (fi == INVALID_INDEX) return;
    seg[p] = split_axis[fi] < SPLIT_LEAF ? 2 * slot[fi] + (p >= split_pos[fi] ? 1u : 0u)
                                         : INVALID_INDEX;
}

/* Sort keys of centroid coordinate `axis`, order-preserving as uints. */
kernel void centroid_keys(global const float4 *centroids, uint n, uint axis, global uint *keys)
{
    uint i = get_global_id(0);
    if (i < n) keys[i] = float_to_ordered(axis_of(centroids[i], axis));
}
