/* Binned SAH, built level by level (large nodes) and then one subtree per work-item
 * (small nodes). BINS bins per axis over the node's centroid bounds; bin k holds the
 * centroids c with (int)((c - lo) * scale) == k, clamped to [0, BINS - 1] (in half
 * units where the extent overflows: axis_scale).
 *
 * Primitive records are moved by every partition, so each pass streams through
 * contiguous memory instead of gathering boxes at random. A record is the primitive's
 * Box with its id in lo.w (as Embree's PrimRef does, see ID_TAG); its centroid is the
 * box centre, which is how geometry.cl defines centroids.
 *
 * Large-node phase, per level: a node's primitive range is cut into tasks of a fixed
 * size; bin_tasks bins each task sequentially (private bins, no atomics) into per-task
 * partial bins; split_large (one work-item per node) merges its tasks' bins, picks the
 * split and gives every task its left/right output offsets, so partition_tasks is a
 * stable out-of-place partition without scans; it also reduces each task's left and
 * right centroid bounds, which emit_children merges into the children's bounds.
 *
 * Small-node phase: build_small builds a whole subtree (<= the small threshold) in one
 * work-item with an explicit stack: a sequential loop per node, which is what a CPU
 * runs fastest. Each node's records are binned, then partitioned stably from one
 * record buffer into the other (the same ping-pong as the large phase), leaves end in
 * the first. Its nodes wait in scratch until place_small numbers them (a scan over
 * the subtrees' node counts).
 *
 * Costs are unnormalised: split = C_t*A + C_i*(A_L*N_L + A_R*N_R), leaf = C_i*N*A. */
#include "bvh.h"
#include "sort_keys.h"

/* vmin4/vmax4/box_union/box_area (bvh.h) use plain compares: PoCL compiles the
 * vector fmin/fmax builtins into out-of-line calls. */

#ifndef BINS
#define BINS 32
#endif
#define AXIS_MEDIAN 3u
#define STACK 128      /* > depth guard + log2(largest small subtree) */
#ifndef EXACT_MAX
#define EXACT_MAX 1024 /* nodes this small may get the exact split (binned_sah.py) */
#endif

/* Zero (skipped) for an axis without extent or one too thin to divide. Where the
 * extent overflows (a scene from -3e38 to 3e38: inf, which skipped the axis; such a
 * scene's tree had SAH 270 against sweep SAH's 14) the scale of the half extent,
 * negated: bin_of and bins_of then work in half units, (0.5 lo - 0.5 c) * scale, which
 * are finite there. Elsewhere the bins are those of (c - lo) * scale as before. */
inline float4 axis_scale(Box cb, uint nbins)
{
    float4 ext = cb.hi - cb.lo;
    float4 s = (float)nbins * (1.0f - 1.0e-6f) / ext;
    float4 h = -(float)nbins * (1.0f - 1.0e-6f) / (0.5f * cb.hi - 0.5f * cb.lo);
    return (float4)(ext.x == INFINITY ? h.x : (ext.x > 0.0f && s.x < INFINITY ? s.x : 0.0f),
                    ext.y == INFINITY ? h.y : (ext.y > 0.0f && s.y < INFINITY ? s.y : 0.0f),
                    ext.z == INFINITY ? h.z : (ext.z > 0.0f && s.z < INFINITY ? s.z : 0.0f),
                    0.0f);
}

/* Halves first: lo + hi overflows past FLT_MAX / 2 (then every centre is inf and the
 * bins degenerate); the same value as 0.5 * (lo + hi) wherever that one is finite
 * and not subnormal. */
inline float4 centre(Box b) { return 0.5f * b.lo + 0.5f * b.hi; }
/* Ids are stored as normal floats in [2, 4) (bit 30 set): arithmetic on denormal w
 * lanes would cost a microcode assist per operation. Limits n to 2^30. */
#define ID_TAG 0x40000000u
inline uint rec_id(Box b) { return as_uint(b.lo.w) & ~ID_TAG; }

inline uint bin_of(float c, float lo, float scale, uint nbins)
{
    int k = (int)((scale < 0.0f ? 0.5f * lo - 0.5f * c : c - lo) * scale);
    return (uint)(k < 0 ? 0 : (k > (int)nbins - 1 ? (int)nbins - 1 : k));
}

/* bin_of on all three axes at once, offset to each axis' bins (axis a: a * nbins + k):
 * one vector multiply and conversion instead of three scalar ones (the large phase's
 * binning 10.4 -> 8.4 ms on Sponza; the same bins, as the conversion truncates alike;
 * NaN or out-of-range values, which the conversion leaves to the implementation, only
 * arise on axes whose scale is 0 and that the split search skips). */
inline uint4 bins_of(float4 c, float4 lo, float4 scale, uint nbins)
{
    int4 k = convert_int4((scale < (float4)(0.0f) ? 0.5f * lo - 0.5f * c : c - lo) * scale);
    k = k < (int4)(0) ? (int4)(0) : k;
    k = k > (int4)((int)nbins - 1) ? (int4)((int)nbins - 1) : k;
    return as_uint4(k) + (uint4)(0, nbins, 2 * nbins, 0);
}

/* One record into bins (bin_records). */
ALWAYS_INLINE void bin_record(Box x, float4 clo, float4 s, uint nb, Box *bins)
{
    const float4 one = (float4)(0.0f, 0.0f, 0.0f, 1.0f);
    uint4 kk = bins_of(centre(x), clo, s, nb);
    x.lo.w = 0.0f; x.hi.w = 0.0f;
    bins[kk.x].lo = vmin4(bins[kk.x].lo, x.lo); bins[kk.x].hi = vmax4(bins[kk.x].hi, x.hi) + one;
    bins[kk.y].lo = vmin4(bins[kk.y].lo, x.lo); bins[kk.y].hi = vmax4(bins[kk.y].hi, x.hi) + one;
    bins[kk.z].lo = vmin4(bins[kk.z].lo, x.lo); bins[kk.z].hi = vmax4(bins[kk.z].hi, x.hi) + one;
}

/* Records [b, e) into bins[0, 3 nb): nb bins per axis over centroid bounds from clo
 * (scale s, axis_scale), each bin's count in hi.w (exact below 2^24). Shared by the
 * large phase's tasks and the small subtrees. Neighbouring records mostly fall into
 * the same bins, and each update of a bin waits for the one before: the two halves of
 * the range go in turn, as records far apart mostly fall into different bins, so two
 * chains of updates overlap. (Two interleaved bin sets: 1.0-1.1x slower; counts in
 * an array of their own: slower.) */
ALWAYS_INLINE void bin_records(global const Box *boxes, uint b, uint e, float4 clo, float4 s,
                               uint nb, Box *bins)
{
    Box em = box_empty();
    for (uint k = 0; k < 3 * nb; ++k) bins[k] = em;
    uint h = (e - b) / 2;
    for (uint p = b; p < b + h; ++p) {
        bin_record(boxes[p], clo, s, nb, bins);
        bin_record(boxes[p + h], clo, s, nb, bins);
    }
    if ((e - b) & 1u) bin_record(boxes[e - 1], clo, s, nb, bins);
}

/* Cheaper, or as cheap and more balanced (equal costs then split near the median). */
inline int better(float cost, uint imbalance, float best, uint best_imbalance)
{
    return cost < best || (cost == best && imbalance < best_imbalance);
}

/* ---------------------------------------------------------------- large-node phase */

kernel void bin_tasks(global const uint *n_tasks, global const uint *t_node,
                      global const uint *t_begin,
                      global const uint *t_end, global const Box *f_cb,
                      global const Box *boxes, global Box *part_bins, global uint *part_cnt)
{
    uint t = spread_index(get_global_id(0), get_global_size(0));
    if (t >= *n_tasks) return;
    Box cb = f_cb[t_node[t]];
    float4 s = axis_scale(cb, BINS);
    Box bins[3 * BINS];
    bin_records(boxes, t_begin[t], t_end[t], cb.lo, s, BINS, bins);
    global Box *out = part_bins + (size_t)t * 3 * BINS;
    global uint *outc = part_cnt + (size_t)t * 3 * BINS;
    for (uint k = 0; k < 3 * BINS; ++k) { out[k] = bins[k]; outc[k] = (uint)bins[k].hi.w; }
}

/* One work-item per large node: merge task bins, choose the split (nodes here are
 * larger than max_leaf_size, so they always split), write the raw node, both children
 * (raw slots *next_node + 2i, +1) and each task's partition offsets. The per-level
 * kernels are launched over the level's capacity and read its counts (n_level, n_tasks)
 * from device memory, so the host never waits for a level to learn the next one's size
 * (binned_sah.py). */
kernel void split_large(global const uint *n_level, global const uint *f_node,
                        global const uint *f_begin,
                        global const uint *f_end, global const Box *f_cb,
                        global const uint *f_task_first, global const uint *t_end,
                        global const Box *part_bins, global const uint *part_cnt,
                        float trav_cost, float isect_cost, uint force_median,
                        global const uint *next_node, global uint2 *raw, global uint *s_axis,
                        global uint *s_bin, global uint *t_loff, global uint *t_roff,
                        global uint *ch_node, global uint *ch_begin, global uint *ch_end,
                        float area_scale)
{
    uint i = spread_index(get_global_id(0), get_global_size(0));
    if (i >= *n_level) return;
    uint b = f_begin[i], e = f_end[i], m = e - b;
    uint t0 = f_task_first[i];
    Box cb = f_cb[i];
    float4 s = axis_scale(cb, BINS);
    Box bins[3 * BINS];
    uint cnt[3 * BINS];
    Box em = box_empty();
    for (uint k = 0; k < 3 * BINS; ++k) { bins[k] = em; cnt[k] = 0; }
    for (uint t = t0;; ++t) {
        global const Box *pb = part_bins + (size_t)t * 3 * BINS;
        global const uint *pc = part_cnt + (size_t)t * 3 * BINS;
        for (uint k = 0; k < 3 * BINS; ++k) { bins[k] = box_union(bins[k], pb[k]); cnt[k] += pc[k]; }
        if (t_end[t] >= e) break;
    }
    float best = INFINITY;
    uint best_imb = 0xFFFFFFFFu, axis = AXIS_MEDIAN, split = 0, n_left = m / 2;
    for (uint a = 0; a < 3; ++a) {
        if (axis_of(s, a) == 0.0f) continue;
        const Box *ab = bins + a * BINS;
        const uint *ac = cnt + a * BINS;
        float right_area[BINS];
        Box acc = box_empty();
        for (uint k = BINS - 1; k > 0; --k) {
            acc.lo = vmin4(acc.lo, ab[k].lo); acc.hi = vmax4(acc.hi, ab[k].hi);
            right_area[k] = scaled_area(acc.lo, acc.hi, area_scale);
        }
        Box left = box_empty();
        uint nl = 0;
        for (uint k = 1; k < BINS; ++k) {
            left.lo = vmin4(left.lo, ab[k - 1].lo); left.hi = vmax4(left.hi, ab[k - 1].hi);
            nl += ac[k - 1];
            if (nl == 0 || nl == m) continue;
            float c = scaled_area(left.lo, left.hi, area_scale) * (float)nl + right_area[k] * (float)(m - nl);
            uint imb = 2 * nl > m ? 2 * nl - m : m - 2 * nl;
            if (better(c, imb, best, best_imb)) {
                best = c; best_imb = imb; axis = a; split = k; n_left = nl;
            }
        }
    }
    if (force_median) { axis = AXIS_MEDIAN; n_left = m / 2; }
    s_axis[i] = axis;
    s_bin[i] = split;
    uint c = *next_node + 2 * i;
    raw[f_node[i]] = (uint2)(c, c + 1);
    if (axis != AXIS_MEDIAN) {
        /* Stable partition offsets: the left (right) outputs of earlier tasks first. */
        uint lo_off = b, ro_off = b + n_left;
        for (uint t = t0;; ++t) {
            global const uint *pc = part_cnt + (size_t)t * 3 * BINS + axis * BINS;
            uint tl = 0;
            for (uint k = 0; k < split; ++k) tl += pc[k];
            uint tn = 0;
            for (uint k = 0; k < BINS; ++k) tn += pc[k];
            t_loff[t] = lo_off; t_roff[t] = ro_off;
            lo_off += tl; ro_off += tn - tl;
            if (t_end[t] >= e) break;
        }
    }
    ch_node[2 * i] = c;         ch_begin[2 * i] = b;              ch_end[2 * i] = b + n_left;
    ch_node[2 * i + 1] = c + 1; ch_begin[2 * i + 1] = b + n_left; ch_end[2 * i + 1] = e;
}

kernel void partition_tasks(global const uint *n_tasks, global const uint *t_node,
                            global const uint *t_begin,
                            global const uint *t_end, global const Box *f_cb,
                            global const uint *s_axis, global const uint *s_bin,
                            global const uint *t_loff, global const uint *t_roff,
                            global const Box *box_in, global Box *box_out, global Box *t_cb)
{
    uint t = spread_index(get_global_id(0), get_global_size(0));
    if (t >= *n_tasks) return;
    uint f = t_node[t];
    uint axis = s_axis[f], end = t_end[t];
    if (axis == AXIS_MEDIAN) {         /* order kept: the halves are position ranges */
        for (uint p = t_begin[t]; p < end; ++p) box_out[p] = box_in[p];
        return;
    }
    Box cb = f_cb[f];
    float lo = axis_of(cb.lo, axis), sc = axis_of(axis_scale(cb, BINS), axis);
    uint split = s_bin[f];
    uint l = t_loff[t], r = t_roff[t];
    Box lcb = box_empty(), rcb = box_empty();
    for (uint p = t_begin[t]; p < end; ++p) {
        Box b = box_in[p];
        float4 c = centre(b);
        int left = bin_of(axis_of(c, axis), lo, sc, BINS) < split;
        box_out[left ? l : r] = b;
        if (left) { lcb.lo = vmin4(lcb.lo, c); lcb.hi = vmax4(lcb.hi, c); }
        else      { rcb.lo = vmin4(rcb.lo, c); rcb.hi = vmax4(rcb.hi, c); }
        l += left;
        r += 1 - left;
    }
    t_cb[2 * t] = lcb;
    t_cb[2 * t + 1] = rcb;
}

/* Children larger than the small threshold form the next level; the rest go to the
 * small list. One exclusive scan of these flags places both: a small child's slot is
 * its index minus the large children before it. Launched over the level's capacity:
 * the flags past this level's 2 * n_level children are 0, so the scan's total is the
 * next level's node count. */
kernel void classify_children(global const uint *n_level, global const uint *ch_begin,
                              global const uint *ch_end, uint small_max, uint cap,
                              global uint *large_flag)
{
    uint j = get_global_id(0);
    if (j < cap) large_flag[j] = j < 2 * *n_level && ch_end[j] - ch_begin[j] > small_max;
}

kernel void emit_children(global const uint *n_level, global const uint *ch_node,
                          global const uint *ch_begin,
                          global const uint *ch_end, global const Box *p_cb,
                          global const uint *p_task_first, global const uint *s_axis,
                          global const uint *t_end, global const Box *t_cb,
                          uint small_max, global const uint *large_slot,
                          global const uint *n_small,
                          uint info, uint task_size, global uint *f_node, global uint *f_begin,
                          global uint *f_end, global Box *f_cb, global uint *f_ntask,
                          global uint *sm_node, global uint *sm_begin, global uint *sm_end,
                          global Box *sm_cb, global uint *sm_info)
{
    uint j = get_global_id(0);
    if (j >= 2 * *n_level) return;
    uint b = ch_begin[j], e = ch_end[j];
    uint i = j / 2, side = j & 1u;
    Box cb = p_cb[i];               /* median split: the halves keep the parent's bounds */
    if (s_axis[i] != AXIS_MEDIAN) {
        uint pe = ch_end[2 * i + 1];
        cb = box_empty();
        for (uint t = p_task_first[i];; ++t) {
            cb = box_union(cb, t_cb[2 * t + side]);
            if (t_end[t] >= pe) break;
        }
    }
    if (e - b > small_max) {
        uint k = large_slot[j];
        f_node[k] = ch_node[j]; f_begin[k] = b; f_end[k] = e; f_cb[k] = cb;
        f_ntask[k] = (e - b + task_size - 1) / task_size;
    } else {
        uint k = *n_small + j - large_slot[j];
        sm_node[k] = ch_node[j]; sm_begin[k] = b; sm_end[k] = e; sm_cb[k] = cb;
        sm_info[k] = info;
    }
}

/* The level's counters after emit_children: the new large nodes (the flags' scan
 * total) become the level, the other children join the small list. One work-item. */
kernel void next_level(global uint *n_level, global const uint *n_next,
                       global uint *n_small, global uint *next_node)
{
    if (get_global_id(0) != 0) return;
    uint nc = 2 * *n_level, nl = *n_next;
    *n_small += nc - nl;
    *next_node += nc;
    *n_level = nl;
}

kernel void expand_tasks(global const uint *n_level, global const uint *f_begin,
                         global const uint *f_end,
                         global const uint *f_task_first, uint task_size, global uint *t_node,
                         global uint *t_begin, global uint *t_end)
{
    uint i = get_global_id(0);
    if (i >= *n_level) return;
    uint t = f_task_first[i], e = f_end[i];
    for (uint p = f_begin[i]; p < e; p += task_size, ++t) {
        t_node[t] = i; t_begin[t] = p; t_end[t] = min(e, p + task_size);
    }
}

/* ---------------------------------------------------------------- small-node phase */

SORT_KEYS(sort_keys, )       /* sort_keys.h, over private arrays */

/* The exact SAH split of the m <= EXACT_MAX records at boxes[0..m): every boundary
 * between consecutive centroids along each axis with extent (s != 0), as the sweep
 * builder evaluates them, ties between equal centroids broken by position. Cost and
 * tie rule as the binned evaluation. Returns the axis (AXIS_MEDIAN if no axis has
 * extent), marks left[i] for the records that go left and counts them in *n_left. */
inline uint exact_split(global const Box *boxes, uint m, float4 s, float area_scale,
                        float *best_cost, uchar *left, uint *n_left)
{
    ulong keys[EXACT_MAX], tmp[EXACT_MAX];
    float right_area[EXACT_MAX];
    float best = INFINITY;
    uint best_imb = 0xFFFFFFFFu, axis = AXIS_MEDIAN;
    for (uint a = 0; a < 3; ++a) {
        if (axis_of(s, a) == 0.0f) continue;
        for (uint i = 0; i < m; ++i)
            keys[i] = ((ulong)float_to_ordered(axis_of(centre(boxes[i]), a)) << 32) | i;
        const ulong *key = sort_keys(keys, tmp, m);
        Box acc = box_empty();
        for (uint k = m - 1; k > 0; --k) {
            acc = box_union(acc, boxes[(uint)key[k]]);
            right_area[k] = scaled_area(acc.lo, acc.hi, area_scale);
        }
        Box l = box_empty();
        float a_best = INFINITY;
        uint a_imb = 0xFFFFFFFFu, a_split = 0;
        for (uint k = 1; k < m; ++k) {
            l = box_union(l, boxes[(uint)key[k - 1]]);
            float c = scaled_area(l.lo, l.hi, area_scale) * (float)k + right_area[k] * (float)(m - k);
            uint imb = 2 * k > m ? 2 * k - m : m - 2 * k;
            if (better(c, imb, a_best, a_imb)) { a_best = c; a_imb = imb; a_split = k; }
        }
        if (better(a_best, a_imb, best, best_imb)) {
            best = a_best; best_imb = a_imb; axis = a; *n_left = a_split;
            for (uint k = 0; k < m; ++k) left[(uint)key[k]] = k < a_split;
        }
    }
    *best_cost = best;
    return axis;
}

/* budget: exact-split work left to this node's subtree (primitives, see build_small);
 * in: which buffer holds the node's records (0: boxes, 1: boxes1) */
typedef struct { uint slot, begin, end, depth, budget, in; float4 clo, chi; } Entry;

/* A leaf's records end in boxes (finalize streams them from there). */
inline uint2 small_leaf(global Box *boxes, global const Box *boxes1, uint in, uint b, uint m)
{
    if (in)
        for (uint p = b; p < b + m; ++p) boxes[p] = boxes1[p];
    return (uint2)(RAW_LEAF | b, m);
}

kernel void build_small(uint ns, global const uint *sm_node, global const uint *sm_begin,
                        global const uint *sm_end, global const Box *sm_cb,
                        global const uint *sm_info, global Box *boxes, global Box *boxes1,
                        global uint2 *slots,
                        global uint *prim_order, uint leaf_size, uint max_leaf_size,
                        float trav_cost, float isect_cost, uint depth_guard,
                        global const Box *root, float exact_frac, float exact_density,
                        uint exact_budget, float area_scale, global uint *n_desc)
{
    uint w = get_global_id(0);
    if (w >= ns) return;
    uint rb = sm_begin[w], re = sm_end[w];
    uint info = sm_info[w];   /* bit 0: the range's records are in boxes1; above: depth */
    /* Local node slots: 0 is the subtree root, 1.. its descendants (< 2m in all). */
    global uint2 *loc = slots + 2 * (size_t)rb;
    uint used = 1;
    Entry stack[STACK];
    uint sp = 0;
    Box rcb = sm_cb[w];
    stack[sp].slot = 0; stack[sp].begin = rb; stack[sp].end = re; stack[sp].depth = info >> 1;
    stack[sp].in = info & 1u;
    stack[sp].clo = rcb.lo; stack[sp].chi = rcb.hi; ++sp;
    Box bins[3 * BINS];
    uint cnt[3 * BINS];
    /* a root area of 0 (a point-like scene) or inf (beyond area_scale's headroom), or
     * exact_frac 0: no exact splits (a zero budget turns them off: parent_area can be
     * >= an infinite threshold) */
    float root_area = scaled_area(root->lo, root->hi, area_scale);
    float exact_area = exact_frac * root_area;
    float per_prim = exact_density * root_area;   /* exact_density = beta / n */
    /* exact_budget: exact splits per subtree, at most this many times its primitives */
    stack[0].budget = exact_area > 0.0f && exact_area < INFINITY ? exact_budget * (re - rb) : 0u;
    while (sp) {
        Entry en = stack[--sp];
        uint b = en.begin, e = en.end, m = e - b;
        /* records are partitioned from one buffer into the other, level by level */
        global Box *in = en.in ? boxes1 : boxes, *out = en.in ? boxes : boxes1;
        if (m <= leaf_size) { loc[en.slot] = small_leaf(boxes, boxes1, en.in, b, m); continue; }
        Box cb; cb.lo = en.clo; cb.hi = en.chi;
        /* Fewer bins in small nodes (max(4, m/4) below 4*BINS primitives): evaluating
         * the bins would otherwise cost more than binning, at no measurable quality. */
        uint nb = m / 4 > 4 ? m / 4 : 4;
        nb = nb < BINS ? nb : BINS;
        float4 s = axis_scale(cb, nb);
        bin_records(in, b, e, cb.lo, s, nb, bins);
        for (uint k = 0; k < 3 * nb; ++k) cnt[k] = (uint)bins[k].hi.w;
        float best = INFINITY, parent_area = 0.0f;
        uint best_imb = 0xFFFFFFFFu, axis = AXIS_MEDIAN, split = 0, n_left = 0;
        for (uint a = 0; a < 3; ++a) {
            if (axis_of(s, a) == 0.0f) continue;
            const Box *ab = bins + a * nb;
            const uint *ac = cnt + a * nb;
            float right_area[BINS];
            Box acc = box_empty();
            for (uint k = nb - 1; k > 0; --k) {
                acc = box_union(acc, ab[k]);
                right_area[k] = scaled_area(acc.lo, acc.hi, area_scale);
            }
            acc = box_union(acc, ab[0]);
            parent_area = scaled_area(acc.lo, acc.hi, area_scale);
            Box left = box_empty();
            uint nl = 0;
            for (uint k = 1; k < nb; ++k) {
                left = box_union(left, ab[k - 1]);
                nl += ac[k - 1];
                if (nl == 0 || nl == m) continue;
                float c = scaled_area(left.lo, left.hi, area_scale) * (float)nl + right_area[k] * (float)(m - nl);
                uint imb = 2 * nl > m ? 2 * nl - m : m - 2 * nl;
                if (better(c, imb, best, best_imb)) {
                    best = c; best_imb = imb; axis = a; split = k; n_left = nl;
                }
            }
        }
        /* Few primitives spread over a large area: the split decides much of the tree's
         * cost and the exact one is cheap (builders/binned_sah.py EXACT_AREA,
         * EXACT_DENSITY, EXACT_BUDGET, EXACT_SCENE). */
        uchar left[EXACT_MAX];
        uint budget = en.budget;
        int exact = axis != AXIS_MEDIAN && m <= EXACT_MAX && parent_area >= exact_area &&
                    parent_area >= per_prim * (float)m && m <= budget;
        if (exact) {
            float ex_best;
            uint ex_left;
            uint ex_axis = exact_split(in + b, m, s, area_scale, &ex_best, left, &ex_left);
            budget -= m;
            /* costs that overflow (areas near FLT_MAX) decide nothing: keep the bins' */
            if (ex_best < INFINITY) { axis = ex_axis; best = ex_best; n_left = ex_left; }
            else exact = 0;
        }
        if (axis != AXIS_MEDIAN && m <= max_leaf_size &&
            trav_cost * parent_area + isect_cost * best >= isect_cost * (float)m * parent_area) {
            loc[en.slot] = small_leaf(boxes, boxes1, en.in, b, m);
            continue;
        }
        if (en.depth >= depth_guard) axis = AXIS_MEDIAN;
        uint mid, child_in = en.in;
        Box lcb = cb, rcb2 = cb;
        if (axis == AXIS_MEDIAN) {
            /* All centroids coincide (or the depth guard fired): object median, the
             * records stay where they are. */
            if (m <= max_leaf_size) { loc[en.slot] = small_leaf(boxes, boxes1, en.in, b, m); continue; }
            mid = b + m / 2;
            if (en.depth >= depth_guard) {   /* halves of unequal centroids: exact bounds */
                lcb = box_empty(); rcb2 = box_empty();
                for (uint p = b; p < e; ++p) {
                    float4 c = centre(in[p]);
                    if (p < mid) { lcb.lo = vmin4(lcb.lo, c); lcb.hi = vmax4(lcb.hi, c); }
                    else         { rcb2.lo = vmin4(rcb2.lo, c); rcb2.hi = vmax4(rcb2.hi, c); }
                }
            }
        } else {
            /* Stable, out of place and without branches: the left count is known (the
             * bins' or the exact split's), so every record has its slot. (The in-place
             * Hoare partition this replaces mispredicted most of its branches.) */
            float lo = axis_of(cb.lo, axis), sc = axis_of(s, axis);
            lcb = box_empty(); rcb2 = box_empty();
            uint l = b, r = b + n_left;
            for (uint p = b; p < e; ++p) {
                Box x = in[p];
                float4 c = centre(x);
                uint go_left = exact ? left[p - b] : bin_of(axis_of(c, axis), lo, sc, nb) < split;
                out[go_left ? l : r] = x;
                l += go_left;
                r += 1u - go_left;
                int4 to_left = (int4)(-(int)go_left);
                lcb.lo = to_left ? vmin4(lcb.lo, c) : lcb.lo;
                lcb.hi = to_left ? vmax4(lcb.hi, c) : lcb.hi;
                rcb2.lo = to_left ? rcb2.lo : vmin4(rcb2.lo, c);
                rcb2.hi = to_left ? rcb2.hi : vmax4(rcb2.hi, c);
            }
            mid = b + n_left;
            child_in = 1u - en.in;
        }
        uint cs = used;
        used += 2;
        loc[en.slot] = (uint2)(cs, cs + 1);
        /* what is left of the exact-split budget goes to the children by their sizes */
        uint right_budget = (uint)((ulong)budget * (e - mid) / m);
        stack[sp].slot = cs + 1; stack[sp].begin = mid; stack[sp].end = e;
        stack[sp].depth = en.depth + 1; stack[sp].clo = rcb2.lo; stack[sp].chi = rcb2.hi;
        stack[sp].budget = right_budget; stack[sp].in = child_in; ++sp;
        stack[sp].slot = cs; stack[sp].begin = b; stack[sp].end = mid;
        stack[sp].depth = en.depth + 1; stack[sp].clo = lcb.lo; stack[sp].chi = lcb.hi;
        stack[sp].budget = budget - right_budget; stack[sp].in = child_in; ++sp;
    }
    for (uint p = rb; p < re; ++p) prim_order[p] = rec_id(boxes[p]);
    n_desc[w] = used - 1;      /* place_small copies the subtree once these are scanned */
}

/* Copies each small subtree's nodes into the raw tree: the root to its existing slot,
 * the descendants to slots base + 1.. where base + 1 = next_node + the scanned
 * descendant counts of the subtrees before it. Deterministic numbering: finalize's
 * layout depends on raw numbering, so builds must not number by atomics. */
kernel void place_small(uint ns, global const uint *sm_node, global const uint *sm_begin,
                        global const uint2 *slots, global const uint *desc_first,
                        global const uint *n_desc, uint next_node, global uint2 *raw)
{
    uint w = get_global_id(0);
    if (w >= ns) return;
    global const uint2 *loc = slots + 2 * (size_t)sm_begin[w];
    uint base = next_node + desc_first[w] - 1;
    uint used = n_desc[w] + 1;
    for (uint k = 0; k < used; ++k) {
        uint2 r = loc[k];
        if (!(r.x & RAW_LEAF)) r += (uint2)(base);
        raw[k == 0 ? sm_node[w] : base + k] = r;
    }
}

/* Records of the primitives in their original order: the build's starting point. */
kernel void init_records(uint n, global const Box *boxes, global Box *rec)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    Box b = boxes[i];
    b.lo.w = as_float(i | ID_TAG);
    rec[i] = b;
}
