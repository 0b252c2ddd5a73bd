/* Bottom-up node results shared by finalize.cl raw_bottom_up, lbvh.cl lbvh_apetrei
 * (which builds the LBVH hierarchy and these in the same walk), ploc.cl (which makes
 * them as clusters merge) and treelet.cl (which keeps them current as it rearranges). */
#ifndef BVHCL_BOTTOM_UP_H
#define BVHCL_BOTTOM_UP_H
#include "handoff.h"

/* Per raw node, packed so a child costs two cache-line reads: node_box[x] with the SAH
 * cost in lo.w and the primitive count in hi.w (uint bits | COUNT_TAG, so the lane is
 * never a denormal: those make PoCL's vector code several times slower); meta[x] =
 * (range start, or for kept inner nodes after height_scatter their pair index;
 * height | IS_LEAF). */
#define IS_LEAF 0x80000000u
#define COUNT_TAG 0x40000000u      /* counts < 2^30: bvh.build refuses larger meshes */
inline float pack_count(uint c) { return as_float(c | COUNT_TAG); }
inline uint unpack_count(float w) { return as_uint(w) & ~COUNT_TAG; }

/* node_box and meta pass between work-items (handoff.h) */
inline void store_node(global Box *node_box, global uint2 *meta, uint i, Box b, uint2 m)
{
    handoff_store_float4(&node_box[i].lo, b.lo);
    handoff_store_float4(&node_box[i].hi, b.hi);
    handoff_store_uint2(meta + i, m);
}

inline Box load_box(global const Box *node_box, uint i)
{
    Box b;
    b.lo = handoff_load_float4(&node_box[i].lo);
    b.hi = handoff_load_float4(&node_box[i].hi);
    return b;
}

/* The SAH leaf collapse rule and costs (bvhcl.cost.CostModel, LeafPolicy). A node
 * collapses into a leaf only when both children are leaves (so a kept inner node is never
 * swallowed later) and it has at most leaf_size primitives, or at most max_leaf_size and
 * the SAH says a leaf is no dearer. */
typedef struct {
    float trav_cost, isect_cost;
    uint leaf_size, max_leaf_size, do_collapse;
    float area_scale;             /* bvh.h scaled_area: costs in scaled units */
} CollapseRule;

/* A raw leaf of `count` primitives from `first`, its box b already their union. */
inline void leaf_node(Box *b, uint2 *m, uint first, uint count, float isect_cost,
                      float area_scale)
{
    b->lo.w = isect_cost * (float)count * scaled_area(b->lo, b->hi, area_scale);
    b->hi.w = pack_count(count);
    *m = (uint2)(first, IS_LEAF);
}

/* The parent of (bl, ml) and (br, mr), left and right child, into (b, m). Always left
 * to right, so the float sums (and the sign of zero in min/max) do not depend on which
 * child a walk reached first. */
inline void combine(Box bl, uint2 ml, Box br, uint2 mr, CollapseRule cm, Box *b, uint2 *m)
{
    Box pb = box_union(bl, br);
    uint cnt = unpack_count(bl.hi.w) + unpack_count(br.hi.w);
    float area = scaled_area(pb.lo, pb.hi, cm.area_scale);
    float inner = cm.trav_cost * area + bl.lo.w + br.lo.w;
    float leaf = cm.isect_cost * (float)cnt * area;
    bool make_leaf = cm.do_collapse && (ml.y & mr.y & IS_LEAF) &&
                     (cnt <= cm.leaf_size || (cnt <= cm.max_leaf_size && leaf <= inner));
    pb.lo.w = make_leaf ? leaf : inner;
    pb.hi.w = pack_count(cnt);
    uint h = OP_MAX(ml.y & ~IS_LEAF, mr.y & ~IS_LEAF) + 1;
    *b = pb;
    *m = (uint2)(OP_MIN(ml.x, mr.x), make_leaf ? IS_LEAF : h);
}

/* (b, m), the node a work-item holds, becomes its parent: combined with the sibling's
 * results, which another work-item stored (read through handoff.h). */
ALWAYS_INLINE void combine_sibling(global const Box *node_box, global const uint2 *meta, uint sib,
                            bool sib_is_right, Box *b, uint2 *m, CollapseRule cm)
{
    Box bs = load_box(node_box, sib);
    uint2 ms = handoff_load_uint2(meta + sib);
    if (sib_is_right) combine(*b, *m, bs, ms, cm, b, m);
    else combine(bs, ms, *b, *m, cm, b, m);
}

#endif
