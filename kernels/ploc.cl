/* PLOC (Meister & Bittner 2018): parallel locally-ordered clustering.
 * Clusters live in Morton order; each iteration every cluster finds its nearest
 * neighbour within RADIUS positions on either side (distance: surface area of the
 * merged box; ties broken by position, so the result is deterministic), mutual
 * nearest neighbours merge, and a prefix scan compacts the survivors in order.
 *
 * The live cluster count and the next free raw node index sit on the device (state[0],
 * state[1]), so the host can queue several iterations without reading anything back:
 * every launch covers the last count the host knows (an upper bound) and work-items at
 * or beyond the live count only write the zero counts the scan needs. Raw inner nodes are
 * allocated downwards from n - 2, so the last merge (the root) is raw node 0; the leaves
 * are raw nodes n - 1 .. 2n - 2 in Morton order. */
#include "bvh.h"
#include "bottom_up.h"
#include "sort_keys.h"

/* Distances must round the same in the vector sweep and in the sequential tail, so
 * both make the same tree: no fused multiply-adds. */
#pragma OPENCL FP_CONTRACT OFF

#ifndef RADIUS
#define RADIUS 8
#endif

/* Finalize's bottom-up results (bottom_up.h node_box, meta) are made here too: a
 * cluster carries its node's (cl_box with SAH cost and count in the w lanes, cl_meta),
 * so a merge combines what it reads anyway and stores the new node's. */
kernel void ploc_init(global const Box *prim_boxes, global const uint *order, uint n,
                      global uint2 *raw, global uint *cl_node, global Box *cl_box,
                      global uint2 *cl_meta, global uint *state, global Box *node_box,
                      global uint2 *meta, float isect_cost, float area_scale)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    raw[n - 1 + i] = (uint2)(RAW_LEAF | i, 1u);
    cl_node[i] = n - 1 + i;
    if (i + GATHER_AHEAD < n) PREFETCH(prim_boxes + order[i + GATHER_AHEAD]);
    Box b = prim_boxes[order[i]];
    uint2 m;
    leaf_node(&b, &m, i, 1u, isect_cost, area_scale);
    cl_box[i] = b;
    cl_meta[i] = m;
    node_box[n - 1 + i] = b;
    meta[n - 1 + i] = m;
    if (i == 0) {
        state[0] = n;           /* live clusters */
        state[1] = n - 1;       /* raw inner nodes allocated so far count down from here */
    }
}

/* Nearest neighbour of every live cluster, one work-item per NN_CHUNK consecutive
 * clusters: a sequential sweep over a private SoA copy of the window computes each
 * pair's distance once, NB forward neighbours per vector, and offers it to both ends
 * (1.5x faster here than one work-item per cluster). A candidate is one ulong,
 * (area bits << 32) | tie, so the best is a branch-free integer min: areas are >= 0,
 * whose float bits sort as integers. tie = 4t + 2 * (min(i, j) odd) + (j > i) for
 * j = i -+ t: equal areas (identical or flat clusters) go to the closer position, then
 * to the pair starting at an even position, a symmetric rule that pairs (0,1), (2,3),
 * ... among equal clusters, so duplicates merge as a balanced tree; then to i - t.
 * force (the host saw a batch merge nothing) pairs clusters 0 and 1, so every
 * iteration after it makes progress. */
#define NN_CHUNK 64
/* Neighbour blocks of NB lanes: 16 where the window is a multiple of 16 (radius 16, the
 * default: one block of 16 instead of two of 8: ploc_nearest 13-16% faster on AVX-512
 * here, interleaved in one process: bunny 5.6 -> 4.8 ms, Sponza 18.3 -> 16.0, lucy 9.4 ->
 * 7.9 (the VM in a slow phase); the same keys, trees identical for radius 1-64), else 8. */
#if ((RADIUS) + 7) / 8 % 2 == 0
#define NB 16
typedef float16 floatB;
typedef int16 intB;
typedef long16 longB;
typedef ulong16 ulongB;
#define LANES_1 ((int16)(1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16))
#define as_uintB as_uint16
#define convert_longB convert_long16
#define convert_ulongB convert_ulong16
#else
#define NB 8
typedef float8 floatB;
typedef int8 intB;
typedef long8 longB;
typedef ulong8 ulongB;
#define LANES_1 ((int8)(1, 2, 3, 4, 5, 6, 7, 8))
#define as_uintB as_uint8
#define convert_longB convert_long8
#define convert_ulongB convert_ulong8
#endif
#define RB (((RADIUS) + NB - 1) / NB * NB)        /* radius rounded up to whole blocks */
#define WIN (NN_CHUNK + 2 * RB)

/* Element-wise loads (bvh.h ld8f) and operators (bvh.h OP_MIN) instead of vload8 /
 * vstore8 / min / select: PoCL 3.0 emits those builtins as out-of-line calls (objdump
 * of its kernel cache), 30 call sites in this loop. */
inline floatB vminB(floatB a, floatB b) { return a < b ? a : b; }   /* see bvh.h vmin4 */
inline floatB vmaxB(floatB a, floatB b) { return a > b ? a : b; }
inline ulong8 ld8ul(const ulong *p)
{
    return (ulong8)(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]);
}
inline void st8ul(ulong *p, ulong8 v)
{
    p[0] = v.s0; p[1] = v.s1; p[2] = v.s2; p[3] = v.s3;
    p[4] = v.s4; p[5] = v.s5; p[6] = v.s6; p[7] = v.s7;
}
#if NB == 16
inline floatB ldBf(const float *p) { return (floatB)(ld8f(p), ld8f(p + 8)); }
inline ulongB ldBul(const ulong *p) { return (ulongB)(ld8ul(p), ld8ul(p + 8)); }
inline void stBul(ulong *p, ulongB v) { st8ul(p, v.lo); st8ul(p + 8, v.hi); }
#else
#define ldBf ld8f
#define ldBul ld8ul
#define stBul st8ul
#endif

kernel void ploc_nearest(global const Box *cl_box, global const uint *state, uint force,
                         global uint *nn, float area_scale)
{
    int c = (int)get_global_id(0);
    int m = (int)state[0];
    int c0 = c * NN_CHUNK;
    if (c0 >= m) return;
    int c1 = OP_MIN(m, c0 + NN_CHUNK);
    int w0 = OP_MAX(0, c0 - RADIUS), w1 = OP_MIN(m, c1 + RADIUS);
    /* the window's boxes as SoA (private), so NB neighbours are one vector load */
    float lx[WIN], ly[WIN], lz[WIN], hx[WIN], hy[WIN], hz[WIN];
    for (int k = 0; k < w1 - w0; ++k) {
        Box b = cl_box[w0 + k];
        b.lo *= area_scale; b.hi *= area_scale;   /* exact: a power of two */
        lx[k] = b.lo.x; ly[k] = b.lo.y; lz[k] = b.lo.z;
        hx[k] = b.hi.x; hy[k] = b.hi.y; hz[k] = b.hi.z;
    }
    /* best[RB + i - c0]: cluster i's best candidate so far (slots outside the chunk
     * absorb the vector stores of neighbours beyond it) */
    ulong best[WIN];
    for (int k = 0; k < WIN; ++k) best[k] = ~0ul;
    const intB lane = LANES_1;
    /* every pair (a, a + t), t = 1..RADIUS, with at least one end in [c0, c1) */
    for (int a = w0; a < c1; ++a) {
        int la = a - w0;
        floatB ax = (floatB)(lx[la]), ay = (floatB)(ly[la]), az = (floatB)(lz[la]);
        floatB bx = (floatB)(hx[la]), by = (floatB)(hy[la]), bz = (floatB)(hz[la]);
        ulong odd = (ulong)(a & 1) << 1;                /* min(a, j) = a */
        ulongB fwdB = (ulongB)(~0ul);     /* a's forward candidates, reduced once */
        for (int blk = 0; blk < RB; blk += NB) {
            int o = la + 1 + blk;
            floatB ex = vmaxB(bx, ldBf(hx + o)) - vminB(ax, ldBf(lx + o));
            floatB ey = vmaxB(by, ldBf(hy + o)) - vminB(ay, ldBf(ly + o));
            floatB ez = vmaxB(bz, ldBf(hz + o)) - vminB(az, ldBf(lz + o));
            floatB d = ex * ey + ey * ez + ez * ex;      /* half the area: same order */
            intB t = lane + blk;
            longB ok = convert_longB((t <= RADIUS) & ((a + t) < w1));
            ulongB key = (convert_ulongB(as_uintB(d)) << 32) | convert_ulongB(t << 2) | odd;
            key = ok ? key : (ulongB)(~0ul);
            fwdB = OP_MIN(fwdB, key);
            int slot = RB + a - c0 + 1 + blk;           /* a below j = a + t */
            ulongB old = ldBul(best + slot);
            stBul(best + slot, OP_MIN(old, key));
        }
        #if NB == 16
        ulong8 f8 = OP_MIN(fwdB.lo, fwdB.hi);
#else
        ulong8 f8 = fwdB;
#endif
        ulong4 f4 = OP_MIN(f8.lo, f8.hi);
        ulong2 f2 = OP_MIN(f4.lo, f4.hi);
        ulong fwd = OP_MIN(f2.x, f2.y) | 1ul;          /* j = a + t above a */
        if (a >= c0) best[RB + a - c0] = OP_MIN(best[RB + a - c0], fwd);
    }
    for (int i = c0; i < c1; ++i) {
        ulong k = best[RB + i - c0];
        int t = (int)((k >> 2) & 0x3FFFFFFFul);
        int best_j = (k == ~0ul) ? -1 : ((k & 1ul) ? i + t : i - t);
        if (force && i < 2 && m >= 2) best_j = 1 - i;
        nn[i] = best_j < 0 ? INVALID_INDEX : (uint)best_j;
    }
}

/* Compaction, in chunks of `chunk` consecutive clusters, one work-item each: on a CPU a
 * sequential pass per chunk beats per-cluster flags and a work-group scan over them
 * (PoCL runs such scans' barrier rounds as loops over the work-group). ploc_count
 * writes each chunk's survivors (sums[c]: clusters not merged into a lower position)
 * and merged nodes (sums[n_chunks + c]: mutual pairs, counted at the lower position);
 * their exclusive scan gives every chunk its first output slot and merge rank. */
inline void pair_of(global const uint *nn, uint i, uint *j, uint *mutual)
{
    *j = nn[i];
    *mutual = *j != INVALID_INDEX && nn[*j] == i;
}

kernel void ploc_count(global const uint *nn, global const uint *state, uint chunk,
                       uint n_chunks, global uint *sums)
{
    uint c = get_global_id(0);
    if (c >= n_chunks) return;
    uint b = c * chunk, e = OP_MIN(state[0], b + chunk);
    uint keep = 0, merge = 0;
    for (uint i = b; i < e; ++i) {
        uint j, mutual;
        pair_of(nn, i, &j, &mutual);
        keep += !mutual || i < j;
        merge += mutual && i < j;
    }
    sums[c] = keep;
    sums[n_chunks + c] = merge;
}

/* Cluster i into slot dst of the out arrays, merged with cluster j into raw node `node`
 * unless j is INVALID_INDEX. The out arrays may be the cluster arrays themselves when
 * dst <= i < j (everything is read before anything is written). */
inline void emit_cluster(uint i, uint j, uint node, uint dst, global const uint *cl_node,
                         global const Box *cl_box, global const uint2 *cl_meta,
                         global uint2 *raw, global uint *out_node, global Box *out_box,
                         global uint2 *out_meta, global Box *node_box, global uint2 *meta,
                         CollapseRule cm)
{
    uint x = cl_node[i];
    Box b = cl_box[i];
    uint2 m = cl_meta[i];
    if (j != INVALID_INDEX) {
        raw[node] = (uint2)(x, cl_node[j]);
        combine(b, m, cl_box[j], cl_meta[j], cm, &b, &m);
        node_box[node] = b;
        meta[node] = m;
        x = node;
    }
    out_node[dst] = x;
    out_box[dst] = b;
    out_meta[dst] = m;
}

/* Writes the surviving clusters in order, makes the merged nodes, updates the state;
 * offsets: the exclusive scan of ploc_count's sums, total: their sum. */
kernel void ploc_compact(global const uint *nn, global const uint *state, uint chunk,
                         uint n_chunks, global const uint *offsets, global const uint *total,
                         global const uint *cl_node, global const Box *cl_box,
                         global const uint2 *cl_meta, global uint2 *raw,
                         global uint *out_node, global Box *out_box, global uint2 *out_meta,
                         global uint *state_out, global Box *node_box, global uint2 *meta,
                         float trav_cost, float isect_cost, uint leaf_size,
                         uint max_leaf_size, uint do_collapse, float area_scale)
{
    CollapseRule cm = {trav_cost, isect_cost, leaf_size, max_leaf_size, do_collapse,
                       area_scale};
    uint c = get_global_id(0);
    uint kept = offsets[n_chunks];               /* survivors: the sum of sums[0, n_chunks) */
    uint next = state[1];                        /* merged nodes take next - 1, next - 2, ... */
    if (c == 0) {
        state_out[0] = kept;
        state_out[1] = next - (total[0] - kept);
    }
    if (c >= n_chunks) return;
    uint b = c * chunk, e = OP_MIN(state[0], b + chunk);
    uint dst = offsets[c], rank = offsets[n_chunks + c] - kept;
    for (uint i = b; i < e; ++i) {
        uint j, mutual;
        pair_of(nn, i, &j, &mutual);
        if (mutual && i > j) continue;           /* absorbed by cluster j */
        uint node = mutual ? next - 1 - rank++ : 0u;
        emit_cluster(i, mutual ? j : INVALID_INDEX, node, dst++, cl_node, cl_box, cl_meta,
                     raw, out_node, out_box, out_meta, node_box, meta, cm);
    }
}

/* The last iterations, once few clusters are left (host: TAIL), run in one work-item
 * (ploc_finish's first): the same nearest-neighbour rule, merges and in-order
 * compaction, sequentially (the write position never passes the read position), so they
 * cost one launch instead of several launches each. An iteration without a merge pairs
 * clusters 0, 1. */
inline ulong ploc_pair_key(global const Box *cl_box, int a, int j, float s)   /* a < j */
{
    Box b = cl_box[a], o = cl_box[j];
    b.lo *= s; b.hi *= s; o.lo *= s; o.hi *= s;   /* as ploc_nearest: corners scaled first */
    float ex = OP_MAX(b.hi.x, o.hi.x) - OP_MIN(b.lo.x, o.lo.x);
    float ey = OP_MAX(b.hi.y, o.hi.y) - OP_MIN(b.lo.y, o.lo.y);
    float ez = OP_MAX(b.hi.z, o.hi.z) - OP_MIN(b.lo.z, o.lo.z);
    float d = ex * ey + ey * ez + ez * ex;
    return ((ulong)as_uint(d) << 32) | (ulong)((j - a) << 2) | ((ulong)(a & 1) << 1);
}

SORT_KEYS(sort_keys_global, global)      /* sort_keys.h, over global scratch */

/* The top of the tree the other way: a top-down sweep SAH over the m clusters left
 * (each one a primitive with its box and triangle count), into td_raw / td_box /
 * td_meta at the same raw slots 0 .. m - 2 the PLOC tail would use (root 0, the others
 * in creation order, so children after parents). PLOC's bottom-up merges place the
 * top badly on closed scanned surfaces (the tree 8-13% above sweep SAH, most of it in
 * the top ~11 levels: bench/bench_lbvh_ploc.py) and well on architectural scenes
 * (below sweep SAH); ploc_finish builds both side by side, ploc_choose keeps the cheaper.
 * Scratch (m entries each unless said): keys and ktmp (ulong), idx (3m: the clusters
 * sorted by centroid per axis, each node a range of all three), side, rcost (float),
 * stack (3m). Ties as everywhere: equal cost, the more balanced split. */
inline void sah_top(uint m, global const uint *cl_node, global const Box *cl_box,
                    global const Box *node_box, global const uint2 *meta,
                    global ulong *keys, global ulong *ktmp, global uint *idx, global uint *side,
                    global float *rcost, global uint *stack, global uint2 *td_raw,
                    global Box *td_box, global uint2 *td_meta, CollapseRule cm)
{
    for (uint a = 0; a < 3; ++a) {
        /* by box centre, halves summed: lo + hi is inf past FLT_MAX, which tied them */
        for (uint c = 0; c < m; ++c)
            keys[c] = ((ulong)float_to_ordered(axis_of(0.5f * cl_box[c].lo + 0.5f * cl_box[c].hi,
                                                       a)) << 32) | c;
        global const ulong *sorted = sort_keys_global(keys, ktmp, m);
        for (uint k = 0; k < m; ++k) idx[a * m + k] = (uint)sorted[k];
    }
    uint sp = 1, next_slot = 1;          /* the root: clusters [0, m) into slot 0 */
    stack[0] = 0; stack[1] = m; stack[2] = 0;
    while (sp) {
        --sp;
        uint b = stack[3 * sp], e = stack[3 * sp + 1], slot = stack[3 * sp + 2];
        uint cnt = e - b;
        float best = INFINITY;
        uint best_imb = 0xFFFFFFFFu, best_axis = 0, best_k = b + cnt / 2;  /* NaN: median */
        for (uint a = 0; a < 3; ++a) {
            global const uint *ix = idx + a * m;
            Box acc = box_empty();
            uint n_acc = 0;
            for (uint k = e - 1; k > b; --k) {
                Box x = cl_box[ix[k]];
                acc = box_union(acc, x);
                n_acc += unpack_count(x.hi.w);
                rcost[k] = scaled_area(acc.lo, acc.hi, cm.area_scale) * (float)n_acc;
            }
            acc = box_empty();
            n_acc = 0;
            for (uint k = b + 1; k < e; ++k) {
                Box x = cl_box[ix[k - 1]];
                acc = box_union(acc, x);
                n_acc += unpack_count(x.hi.w);
                float c = scaled_area(acc.lo, acc.hi, cm.area_scale) * (float)n_acc + rcost[k];
                uint imb = 2 * (k - b) > cnt ? 2 * (k - b) - cnt : cnt - 2 * (k - b);
                if (c < best || (c == best && imb < best_imb)) {
                    best = c; best_imb = imb; best_axis = a; best_k = k;
                }
            }
        }
        global const uint *bx = idx + best_axis * m;
        for (uint k = b; k < e; ++k) side[bx[k]] = k < best_k;
        for (uint a = 0; a < 3; ++a) {               /* stable partition of the others */
            if (a == best_axis) continue;
            global uint *ix = idx + a * m;
            uint l = b, r = 0;
            for (uint k = b; k < e; ++k) {
                uint c = ix[k];
                if (side[c]) ix[l++] = c; else keys[r++] = c;   /* keys: free scratch now */
            }
            for (uint k = 0; k < r; ++k) ix[l + k] = (uint)keys[k];
        }
        uint child[2];
        uint range[3] = {b, best_k, e};
        for (uint h = 0; h < 2; ++h) {
            if (range[h + 1] - range[h] == 1) { child[h] = cl_node[bx[range[h]]]; continue; }
            child[h] = next_slot++;
            stack[3 * sp] = range[h]; stack[3 * sp + 1] = range[h + 1];
            stack[3 * sp + 2] = child[h]; ++sp;
        }
        td_raw[slot] = (uint2)(child[0], child[1]);
    }
    /* children after parents: one backward pass makes every node's bottom-up results */
    for (uint s = m - 1; s-- > 0;) {
        uint2 r = td_raw[s];
        Box bl = r.x < m - 1 ? td_box[r.x] : node_box[r.x];
        uint2 ml = r.x < m - 1 ? td_meta[r.x] : meta[r.x];
        Box br = r.y < m - 1 ? td_box[r.y] : node_box[r.y];
        uint2 mr = r.y < m - 1 ? td_meta[r.y] : meta[r.y];
        Box pb;
        uint2 pm;
        combine(bl, ml, br, mr, cm, &pb, &pm);
        td_box[s] = pb;
        td_meta[s] = pm;
    }
}

inline bool sah_top_wins(float td_cost, uint td_height, float ploc_cost, uint ploc_height,
                         uint max_height)
{
    return (td_cost < ploc_cost || ploc_height > max_height) &&
           (td_height <= max_height || td_height <= ploc_height);
}

/* The tail, as two work-groups of one work-item each, so the two tops are built on two
 * cores at once: work-item 0 runs the remaining PLOC iterations (the first reads the
 * cluster arrays, the others its own output in place, so the cluster arrays stay as
 * sah_top reads them), work-item 1 the sweep top (with_sah_top). ploc_choose then keeps
 * one of them. Both tops fill raw slots 0 .. m - 2 (state[1] == m - 1 here): PLOC's in
 * raw, node_box and meta, the sweep's in td_raw, td_box and td_meta. */
kernel void ploc_finish(global const uint *cl_node, global const Box *cl_box,
                        global const uint2 *cl_meta, global const uint *state,
                        global uint *out_node, global Box *out_box, global uint2 *out_meta,
                        global uint *nn, global ulong *best, global uint2 *raw,
                        global Box *node_box, global uint2 *meta, uint with_sah_top,
                        global ulong *keys, global ulong *ktmp, global uint *idx, global uint *side,
                        global float *rcost, global uint *stack, global uint2 *td_raw,
                        global Box *td_box, global uint2 *td_meta,
                        float trav_cost, float isect_cost,
                        uint leaf_size, uint max_leaf_size, uint do_collapse,
                        float area_scale)
{
    CollapseRule cm = {trav_cost, isect_cost, leaf_size, max_leaf_size, do_collapse,
                       area_scale};
    int m = (int)state[0];
    if (get_global_id(0) == 1) {
        if (with_sah_top)
            sah_top((uint)m, cl_node, cl_box, node_box, meta, keys, ktmp, idx, side, rcost,
                    stack, td_raw, td_box, td_meta, cm);
        return;
    }
    if (get_global_id(0) != 0) return;
    uint next = state[1];
    global const uint *src_node = cl_node;
    global const Box *src_box = cl_box;
    global const uint2 *src_meta = cl_meta;
    while (m > 1) {
        /* every pair once, from its lower end: the key is the same from both ends but
         * for bit 0 (which end is the neighbour) */
        for (int i = 0; i < m; ++i) best[i] = ~0ul;
        for (int a = 0; a < m; ++a) {
            ulong fwd = ~0ul;
            int t_end = OP_MIN(RADIUS, m - 1 - a);
            for (int t = 1; t <= t_end; ++t) {
                ulong k = ploc_pair_key(src_box, a, a + t, area_scale);
                fwd = OP_MIN(fwd, k);
                best[a + t] = OP_MIN(best[a + t], k);
            }
            ulong k = OP_MIN(best[a], fwd | 1ul);
            int t = (int)((k >> 2) & 0x3FFFFFFFul);
            nn[a] = (uint)((k & 1ul) ? a + t : a - t);
        }
        uint merges = 0;
        for (int i = 0; i < m; ++i) {
            uint j = nn[i];
            if (nn[j] == (uint)i) merges += (uint)i < j;
        }
        if (merges == 0) { nn[0] = 1; nn[1] = 0; }      /* force progress */
        int w = 0;
        uint rank = 0;
        for (int i = 0; i < m; ++i) {
            uint j = nn[i];
            uint mutual = nn[j] == (uint)i;
            if (mutual && (uint)i > j) continue;
            uint node = mutual ? next - 1 - rank++ : 0u;
            emit_cluster((uint)i, mutual ? j : INVALID_INDEX, node, (uint)w, src_node, src_box,
                         src_meta, raw, out_node, out_box, out_meta, node_box, meta, cm);
            ++w;
        }
        next -= rank;
        m = w;
        src_node = out_node; src_box = out_box; src_meta = out_meta;
    }
}

/* After ploc_finish: the sweep's top where strictly cheaper (ties keep PLOC's) or where
 * PLOC's makes the tree deeper than traversal goes; never where the sweep's would be
 * too deep and deeper than PLOC's. */
kernel void ploc_choose(global const uint *state, global uint2 *raw, global Box *node_box,
                        global uint2 *meta, global const uint2 *td_raw,
                        global const Box *td_box, global const uint2 *td_meta,
                        uint max_height)
{
    if (get_global_id(0) != 0) return;
    uint m_top = state[0];
    if (sah_top_wins(td_box[0].lo.w, td_meta[0].y & ~IS_LEAF, node_box[0].lo.w,
                     meta[0].y & ~IS_LEAF, max_height))
        for (uint k = 0; k + 1 < m_top; ++k) {
            raw[k] = td_raw[k];
            node_box[k] = td_box[k];
            meta[k] = td_meta[k];
        }
}
