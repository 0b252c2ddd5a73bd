/* Treelet restructuring (Karras & Aila 2013) of a raw binary tree whose bottom-up
 * results (bottom_up.h: node_box with cost and count, meta) are current: one bottom-up
 * walk (raw_bottom_up's hand-off, handoff.h) in which the second work-item to reach a
 * node that stays inner (not collapsed into a leaf) grows a treelet under it, TREELET_LEAVES
 * subtrees found by opening its largest-area descendant again and again, and rebuilds
 * the treelet's inner nodes in the SAH-optimal arrangement of those subtrees (dynamic
 * programming over their subsets). Everything below the node is final when it is
 * reached, so the pass is a function of the tree, whatever order the walks run in.
 *
 * The optimum is found under a relaxed leaf rule: any subset of at most max_leaf_size
 * primitives may become a leaf (bottom_up.h's combine only collapses a node whose
 * children both collapsed). The new arrangement is then costed with combine itself and
 * kept only when it is strictly cheaper than the old one; with the gate in treelet_walk
 * a round never raises the tree's SAH. Costs and areas as bottom_up.h (scaled units). */
#include "bvh.h"
#include "bottom_up.h"

#ifndef TREELET_LEAVES
#define TREELET_LEAVES 7
#endif
#if TREELET_LEAVES < 3 || TREELET_LEAVES > 7
#error "TREELET_LEAVES: 3 to 7 (subset_areas' lanes, the subset masks)"
#endif
/* Nodes of fewer than SMALL_BELOW primitives grow treelets of SMALL_LEAVES subtrees
 * (bvhcl.treelet: the split search is ~3^N, and low in the tree it gains less) */
#ifndef SMALL_LEAVES
#define SMALL_LEAVES TREELET_LEAVES
#define SMALL_BELOW 0u
#endif
#define SUBSETS (1u << TREELET_LEAVES)
#define TREELET_INNER (TREELET_LEAVES - 1)
#define LOW_BITS 3
#define HIGH_SETS (1u << (TREELET_LEAVES - LOW_BITS))

inline uint lowest_bit(uint s) { return 31u - clz32(s & (0u - s)); }

/* One subtree root of a treelet: its raw node, raw entry, bottom-up box and meta. */
typedef struct { uint id; uint2 raw; Box box; uint2 meta; } Part;

inline Part load_part(uint id, global const uint2 *raw, global const Box *node_box,
                      global const uint2 *meta)
{
    Part t;
    t.id = id;
    t.raw = handoff_load_uint2(raw + id);
    t.box = load_box(node_box, id);
    t.meta = handoff_load_uint2(meta + id);
    return t;
}

/* Surface area (scaled) and primitive count of every subset of the treelet's subtrees,
 * subset s at [s] of the flattened arrays: the subsets of the first LOW_BITS subtrees
 * lie in the lanes of one float8, each combined with one subset of the others, so the
 * 2^TREELET_LEAVES unions and areas take 2^(TREELET_LEAVES - 3) vector passes. Bits of
 * absent subtrees (nl < TREELET_LEAVES) stand for empty boxes and are never read. */
ALWAYS_INLINE void subset_areas(const Part *leaf, uint nl, float area_scale, float8 *area8,
                                uint8 *count8)
{
    Box part[TREELET_LEAVES];
    uint cnt[TREELET_LEAVES];
    for (uint j = 0; j < TREELET_LEAVES; ++j) {
        part[j] = box_empty();
        cnt[j] = 0;
        if (j < nl) {
            part[j].lo = (float4)(leaf[j].box.lo.xyz * area_scale, 0.0f);
            part[j].hi = (float4)(leaf[j].box.hi.xyz * area_scale, 0.0f);
            cnt[j] = unpack_count(leaf[j].box.hi.w);
        }
    }
    /* the low subsets' boxes, lane a = subset a of subtrees 0..2, in SoA */
    float lo_x[8], lo_y[8], lo_z[8], hi_x[8], hi_y[8], hi_z[8];
    uint lcnt[8];
    Box acc[8];
    acc[0] = box_empty();
    lcnt[0] = 0;
    for (uint a = 1; a < 8; ++a) {
        uint j = lowest_bit(a);
        acc[a] = box_union(acc[a & (a - 1u)], part[j]);
        lcnt[a] = lcnt[a & (a - 1u)] + cnt[j];
    }
    for (uint a = 0; a < 8; ++a) {
        lo_x[a] = acc[a].lo.x; lo_y[a] = acc[a].lo.y; lo_z[a] = acc[a].lo.z;
        hi_x[a] = acc[a].hi.x; hi_y[a] = acc[a].hi.y; hi_z[a] = acc[a].hi.z;
    }
    float8 llx = ld8f(lo_x), lly = ld8f(lo_y), llz = ld8f(lo_z);
    float8 lhx = ld8f(hi_x), lhy = ld8f(hi_y), lhz = ld8f(hi_z);
    uint8 lc = ld8u(lcnt);
    Box high = box_empty();
    uint hcnt = 0;
    Box hacc[HIGH_SETS];
    uint hc[HIGH_SETS];
    uint high_sets = nl > LOW_BITS ? 1u << (nl - LOW_BITS) : 1u;   /* the rest: never read */
    for (uint b = 0; b < high_sets; ++b) {
        if (b) {
            uint j = LOW_BITS + lowest_bit(b);
            high = box_union(hacc[b & (b - 1u)], part[j]);
            hcnt = hc[b & (b - 1u)] + cnt[j];
        }
        hacc[b] = high;
        hc[b] = hcnt;
        float8 ex = OP_MAX(lhx, (float8)(high.hi.x)) - OP_MIN(llx, (float8)(high.lo.x));
        float8 ey = OP_MAX(lhy, (float8)(high.hi.y)) - OP_MIN(lly, (float8)(high.lo.y));
        float8 ez = OP_MAX(lhz, (float8)(high.hi.z)) - OP_MIN(llz, (float8)(high.lo.z));
        ex = OP_MAX(ex, (float8)(0.0f));
        ey = OP_MAX(ey, (float8)(0.0f));
        ez = OP_MAX(ez, (float8)(0.0f));
        area8[b] = 2.0f * (ex * ey + ey * ez + ez * ex);
        count8[b] = lc + (uint8)(hcnt);
    }
}

/* The treelet under p (children c), of up to `cap` subtrees: tries the optimal
 * arrangement; writes it (raw, node_box, meta of its inner nodes, p included) and
 * returns true when it is cheaper than `old`, p's combine of its current children. */
ALWAYS_INLINE bool restructure(uint p, uint2 c, Box old, global uint2 *raw,
                               global Box *node_box, global uint2 *meta, CollapseRule cm,
                               global const uchar *split_pairs,
                               global const ushort *split_first, uint cap)
{
    Part leaf[TREELET_LEAVES];
    uint inner_id[TREELET_INNER];
    inner_id[0] = p;
    leaf[0] = load_part(c.x, raw, node_box, meta);
    leaf[1] = load_part(c.y, raw, node_box, meta);
    uint nl = 2, ni = 1;
    while (nl < cap) {                     /* open the largest inner subtree root */
        int open = -1;
        float open_area = -1.0f;
        for (uint j = 0; j < nl; ++j) {
            if (leaf[j].raw.x & RAW_LEAF) continue;
            float a = scaled_area(leaf[j].box.lo, leaf[j].box.hi, cm.area_scale);
            if (a > open_area) { open_area = a; open = (int)j; }
        }
        if (open < 0) break;
        uint2 r = leaf[open].raw;
        inner_id[ni++] = leaf[open].id;
        leaf[open] = load_part(r.x, raw, node_box, meta);
        leaf[nl++] = load_part(r.y, raw, node_box, meta);
    }
    if (nl < 3) return false;

    /* cost[s]: the cheapest subtree over the subset s of the treelet's subtrees (bit j:
     * leaf[j]); split[s]: its cheapest two-way split (children costs summed) */
    float cost[SUBSETS], split[SUBSETS];
    float8 area8[HIGH_SETS];
    uint8 count8[HIGH_SETS];
    subset_areas(leaf, nl, cm.area_scale, area8, count8);
    const float *sarea = (const float *)area8;
    const uint *scount = (const uint *)count8;
    uint full = (1u << nl) - 1u;
    cost[0] = INFINITY;
    for (uint s = 1; s <= full; ++s) {
        uint j = lowest_bit(s), rest = s & (s - 1u);
        if (rest == 0) { cost[s] = leaf[j].box.lo.w; continue; }
        /* every split of s in two (split_pairs: subsets (low | q, rest ^ q), q a proper
         * subset of rest, in fours padded with (0, 0), cost[0] = inf); four running
         * minima: one would chain each compare on the last */
        float b0 = INFINITY, b1 = INFINITY, b2 = INFINITY, b3 = INFINITY;
        for (uint t = split_first[s], te = split_first[s + 1]; t < te; t += 4) {
            global const uchar *pr = split_pairs + 2 * t;
            float x0 = cost[pr[0]] + cost[pr[1]];
            float x1 = cost[pr[2]] + cost[pr[3]];
            float x2 = cost[pr[4]] + cost[pr[5]];
            float x3 = cost[pr[6]] + cost[pr[7]];
            b0 = x0 < b0 ? x0 : b0;
            b1 = x1 < b1 ? x1 : b1;
            b2 = x2 < b2 ? x2 : b2;
            b3 = x3 < b3 ? x3 : b3;
        }
        float best = OP_MIN(OP_MIN(b0, b1), OP_MIN(b2, b3));
        float area = sarea[s];
        float inner = cm.trav_cost * area + best;
        float as_leaf = cm.isect_cost * (float)scount[s] * area;
        bool may_leaf = cm.do_collapse && scount[s] <= cm.max_leaf_size;
        cost[s] = may_leaf && (scount[s] <= cm.leaf_size || as_leaf <= inner) ? as_leaf : inner;
        split[s] = best;
    }
    if (!(cost[full] < old.lo.w)) return false;

    /* The arrangement, top down: inner node k covers subset sub[k]; a child is a leaf
     * index (< nl) or TREELET_LEAVES + an inner index. Inner nodes take the treelet's
     * old inner slots in creation order (p first), so parents precede children. */
    uint sub[TREELET_INNER], child[TREELET_INNER][2];
    uint todo[TREELET_INNER], nt = 0, made = 1;
    sub[0] = full;
    todo[nt++] = 0;
    while (nt) {
        uint k = todo[--nt], s = sub[k];
        uint lb = s & (0u - s), rest = s ^ lb, q = 0;
        while (q != rest && cost[lb | q] + cost[rest ^ q] != split[s]) q = (q - rest) & rest;
        if (q == rest) return false;       /* not reached: split[s] is one of these sums */
        uint halves[2] = {lb | q, rest ^ q};
        for (uint h = 0; h < 2; ++h) {
            uint hs = halves[h];
            if ((hs & (hs - 1u)) == 0) { child[k][h] = lowest_bit(hs); continue; }
            sub[made] = hs;
            child[k][h] = TREELET_LEAVES + made;
            todo[nt++] = made++;
        }
    }
    /* its real cost: combine bottom up (children were made after their parents) */
    Box ib[TREELET_INNER];
    uint2 im[TREELET_INNER];
    for (uint k = made; k-- > 0;) {
        uint a = child[k][0], b = child[k][1];
        Box ba = a < TREELET_LEAVES ? leaf[a].box : ib[a - TREELET_LEAVES];
        uint2 ma = a < TREELET_LEAVES ? leaf[a].meta : im[a - TREELET_LEAVES];
        Box bb = b < TREELET_LEAVES ? leaf[b].box : ib[b - TREELET_LEAVES];
        uint2 mb = b < TREELET_LEAVES ? leaf[b].meta : im[b - TREELET_LEAVES];
        combine(ba, ma, bb, mb, cm, &ib[k], &im[k]);
    }
    if (!(ib[0].lo.w < old.lo.w)) return false;
    for (uint k = 0; k < made; ++k) {
        uint a = child[k][0], b = child[k][1];
        uint ra = a < TREELET_LEAVES ? leaf[a].id : inner_id[a - TREELET_LEAVES];
        uint rb = b < TREELET_LEAVES ? leaf[b].id : inner_id[b - TREELET_LEAVES];
        handoff_store_uint2(raw + inner_id[k], (uint2)(ra, rb));
        store_node(node_box, meta, inner_id[k], ib[k], im[k]);
    }
    return true;
}

/* One work-item per raw leaf in [leaf_begin, leaf_end), walking towards the root; at
 * each inner node the second child to arrive recombines it from its children (whose
 * costs treelets below may have lowered) and, where combine keeps it an inner node,
 * restructures the treelet under it. Not where combine collapses it: its cost is then
 * the leaf's whatever the arrangement, and a rebuilt (inner) node there would stop its
 * parent from collapsing, which can raise the parent's cost (leaf_size 1, 4 triangles:
 * +4%, tests). With the gate no node goes from collapsed to inner: a collapsed node
 * keeps its children and cost, an inner one (more than leaf_size primitives, so never
 * forced to collapse) only gets cheaper, as its cost falls with its children's and it
 * collapses only where the leaf is no dearer; so a round never raises the SAH. */
kernel void treelet_walk(global uint2 *raw, uint leaf_begin, uint leaf_end,
                         global const uint *parent, global uint *visits,
                         global Box *node_box, global uint2 *meta, float trav_cost,
                         float isect_cost, uint leaf_size, uint max_leaf_size,
                         uint do_collapse, float area_scale,
                         global const uchar *split_pairs, global const ushort *split_first)
{
    CollapseRule cm = {trav_cost, isect_cost, leaf_size, max_leaf_size, do_collapse,
                       area_scale};
    uint i = leaf_begin + get_global_id(0);
    if (i >= leaf_end) return;
    uint cur = i;
    for (;;) {
        uint p = parent[cur];
        if (p == INVALID_INDEX) break;
        if (handoff_arrive(&visits[p]) == 0) break;
        uint2 c = handoff_load_uint2(raw + p);
        Box b;
        uint2 m;
        combine(load_box(node_box, c.x), handoff_load_uint2(meta + c.x),
                load_box(node_box, c.y), handoff_load_uint2(meta + c.y), cm, &b, &m);
        uint cap = unpack_count(b.hi.w) < SMALL_BELOW ? SMALL_LEAVES : TREELET_LEAVES;
        bool rebuilt = !(m.y & IS_LEAF) &&
                       restructure(p, c, b, raw, node_box, meta, cm, split_pairs, split_first,
                                   cap);
        if (!rebuilt) store_node(node_box, meta, p, b, m);
        cur = p;
    }
}
