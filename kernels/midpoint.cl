/* Naive builder's split choice: longest axis of the node's centroid bounds, object
 * median along it. Needs only the presorted lists: the node's centroid extent on an
 * axis is the distance between the first and last entries of that axis's list. */
#include "bvh.h"

#define SPLIT_LEAF 3u

kernel void midpoint_choose(global const uint *f_begin, global const uint *f_end, uint nf,
                            global const uint *order, uint n, global const float4 *centroids,
                            uint leaf_size, global uint *split_axis, global uint *split_pos)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    uint b = f_begin[i], e = f_end[i];
    uint cnt = e - b;
    if (cnt <= leaf_size) {
        split_axis[i] = SPLIT_LEAF;
        return;
    }
    float ext;
    split_axis[i] = longest_centroid_axis(centroids, order, n, b, e, &ext);
    /* identical centroids: extent 0, still a median split */
    split_pos[i] = b + cnt / 2;
}
