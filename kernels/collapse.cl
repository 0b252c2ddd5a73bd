/* Binary BVH -> wide BVH (WIDTH = 4 or 8 children per node), see bvhcl/wide.py.
 *
 * Bottom-up (one launch, visit counters as in finalize.cl): every binary node's
 * primitive range, and with SAH_DP the cost tables of Ylitie, Karras and Laine 2017
 * ("Efficient incoherent ray traversal on GPUs through compressed wide BVHs"):
 *   C(n, 1)  = min(leaf(n), ct * A(n) + D(n, WIDTH))      n as one child: leaf or wide node
 *   C(n, j)  = min(C(n, j - 1), D(n, j))               n spread over at most j children
 *   D(n, j)  = min_k C(left, k) + C(right, j - k)
 *   leaf(n)  = ci * N(n) * A(n) if N(n) <= max_leaf_size (a binary subtree's primitives
 *              are one contiguous range of prim_ids, so any subtree can become a leaf)
 * Areas are divided by the root's, so costs stay well inside float range.
 * Top-down (per wide level): wide_select picks each wide node's children (the DP's
 * choices, or greedy: open the child of largest area until WIDTH), wide_emit writes the
 * nodes with inner children placed by an exclusive scan of per-node inner counts. */
#include "bvh.h"
#include "handoff.h"

#ifndef WIDTH
#define WIDTH 8
#endif
#define LEAF_SEL 0x80000000u     /* wide_select: this child becomes a leaf */

/* Surface area of node i with coordinates times `scale` (the host's 1 / the root's
 * largest extent): float32 areas of scenes of 1e20 units would overflow, of 1e-20 units
 * vanish into subnormals. */
inline float node_area(global const Node *nodes, uint i, float scale)
{
    global const Node *n = nodes + i;
    float4 lo = (float4)(n->lo[0], n->lo[1], n->lo[2], 0.0f) * scale;
    float4 hi = (float4)(n->hi[0], n->hi[1], n->hi[2], 0.0f) * scale;
    return box_area(lo, hi);
}

kernel void bin_parents(global const Node *nodes, uint n, global uint *parent)
{
    uint i = get_global_id(0);
    if (i >= n) return;
    if (i == 0) parent[0] = INVALID_INDEX;
    if (nodes[i].count == 0) {
        parent[nodes[i].first] = i;
        parent[nodes[i].first + 1] = i;
    }
}

/* Tables of node i from its children's (or as a binary leaf). cost[i*WIDTH + j-1] = C(i, j);
 * choice[i*WIDTH + j-1]: for j = 1, 0 = leaf, 1 = wide node; for j > 1, 0 = same as j - 1,
 * k > 0 = k children from the left subtree, j - k from the right. kint[i]: the k of
 * D(i, WIDTH), the split a wide node made for i uses. */
inline void dp_node(global const Node *nodes, uint i, global const uint *prim_count,
                    global float *cost, global uchar *choice, global uchar *kint,
                    float scale, float inv_root_area, float ct, float ci, uint max_leaf)
{
    float area = node_area(nodes, i, scale) * inv_root_area;
    uint cnt = handoff_load_uint(prim_count + i);
    global float *C = cost + (size_t)i * WIDTH;
    global uchar *ch = choice + (size_t)i * WIDTH;
    if (nodes[i].count > 0) {                    /* binary leaf: stays one leaf */
        float leaf = ci * (float)cnt * area;
        for (uint j = 0; j < WIDTH; ++j) { handoff_store_float(C + j, leaf); ch[j] = 0; }
        kint[i] = 1;
        return;
    }
    global const float *kids = cost + (size_t)nodes[i].first * WIDTH;  /* left, right */
    float L[WIDTH], R[WIDTH];
    for (uint j = 0; j < WIDTH; ++j) {
        L[j] = handoff_load_float(kids + j);
        R[j] = handoff_load_float(kids + WIDTH + j);
    }
    float D[WIDTH];
    uchar K[WIDTH];
    for (uint j = 2; j <= WIDTH; ++j) {
        float best = INFINITY;
        uchar bk = 1;
        for (uint k = 1; k < j; ++k) {
            float c = L[k - 1] + R[j - k - 1];
            if (c < best) { best = c; bk = (uchar)k; }
        }
        D[j - 1] = best;
        K[j - 1] = bk;
    }
    float inner = ct * area + D[WIDTH - 1];
    float leaf = cnt <= max_leaf ? ci * (float)cnt * area : INFINITY;
    float prev = OP_MIN(leaf, inner);
    handoff_store_float(C, prev);
    ch[0] = leaf <= inner ? 0 : 1;
    kint[i] = K[WIDTH - 1];
    for (uint j = 2; j <= WIDTH; ++j) {
        if (D[j - 1] < prev) { prev = D[j - 1]; ch[j - 1] = K[j - 1]; }
        else ch[j - 1] = 0;
        handoff_store_float(C + j - 1, prev);
    }
}

/* One work-item per binary leaf walks towards the root; the second child to arrive at a
 * node (atomic visit counter) completes it, the first stops. prim_first, prim_count and
 * cost pass between work-items (handoff.h); choice and kint are read by later kernels. */
kernel void bin_bottom_up(global const Node *nodes, uint n, global const uint *parent,
                          global uint *visits, global uint *prim_first,
                          global uint *prim_count, global float *cost, global uchar *choice,
                          global uchar *kint, float scale, float inv_root_area, float ct,
                          float ci, uint max_leaf)
{
    uint i = get_global_id(0);
    if (i >= n || nodes[i].count == 0) return;
    handoff_store_uint(prim_first + i, nodes[i].first);
    handoff_store_uint(prim_count + i, nodes[i].count);
#ifdef SAH_DP
    dp_node(nodes, i, prim_count, cost, choice, kint, scale, inv_root_area, ct, ci, max_leaf);
#endif
    uint cur = i;
    for (;;) {
        uint p = parent[cur];
        if (p == INVALID_INDEX) break;
        if (handoff_arrive(&visits[p]) == 0) break;
        uint l = nodes[p].first;
        uint f0 = handoff_load_uint(prim_first + l), f1 = handoff_load_uint(prim_first + l + 1);
        handoff_store_uint(prim_first + p, OP_MIN(f0, f1));
        handoff_store_uint(prim_count + p, handoff_load_uint(prim_count + l) +
                                           handoff_load_uint(prim_count + l + 1));
#ifdef SAH_DP
        dp_node(nodes, p, prim_count, cost, choice, kint, scale, inv_root_area, ct, ci, max_leaf);
#endif
        cur = p;
    }
}

/* Children of the wide node made for binary node x: up to WIDTH binary nodes, each flagged
 * LEAF_SEL when it becomes a leaf; sel[i*WIDTH + j], unused = INVALID_INDEX. n_inner[i]:
 * how many become wide nodes (the next level's slots, allocated by a scan). */
kernel void wide_select(global const uint *frontier, uint nf, global const Node *nodes,
                        global const uchar *choice, global const uchar *kint, float scale,
                        global uint *sel, global uint *n_inner)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    uint x = frontier[i];
    uint out[WIDTH];
    uint m = 0;
    if (nodes[x].count > 0) {                    /* a binary leaf root: one leaf child */
        out[m++] = x | LEAF_SEL;
    } else {
#ifdef SAH_DP
        /* expand (node, j) pairs: node spread over at most j children */
        uint sn[WIDTH], sj[WIDTH];
        uint sp = 0;
        uint l = nodes[x].first;
        uint k = kint[x];
        sn[sp] = l + 1; sj[sp] = WIDTH - k; sp++;
        sn[sp] = l; sj[sp] = k; sp++;
        while (sp > 0) {
            sp--;
            uint y = sn[sp], j = sj[sp];
            while (j > 1 && nodes[y].count == 0 && choice[(size_t)y * WIDTH + j - 1] == 0) j--;
            if (j == 1 || nodes[y].count > 0) {
                bool leaf = nodes[y].count > 0 || choice[(size_t)y * WIDTH] == 0;
                out[m++] = leaf ? (y | LEAF_SEL) : y;
                continue;
            }
            uint c = choice[(size_t)y * WIDTH + j - 1];
            uint yl = nodes[y].first;
            sn[sp] = yl + 1; sj[sp] = j - c; sp++;       /* left popped first: order kept */
            sn[sp] = yl; sj[sp] = c; sp++;
        }
#else
        /* greedy: open the inner child of largest surface area until WIDTH children */
        out[0] = nodes[x].first;
        out[1] = nodes[x].first + 1;
        m = 2;
        while (m < WIDTH) {
            int best = -1;
            float best_a = -1.0f;
            for (uint j = 0; j < m; ++j) {
                if (nodes[out[j]].count > 0) continue;
                float a = node_area(nodes, out[j], scale);
                if (a > best_a) { best_a = a; best = (int)j; }
            }
            if (best < 0) break;
            uint c = nodes[out[best]].first;
            for (uint j = m; j > (uint)best + 1; --j) out[j] = out[j - 1];   /* keep order */
            out[best] = c;
            out[best + 1] = c + 1;
            m++;
        }
        for (uint j = 0; j < m; ++j)
            if (nodes[out[j]].count > 0) out[j] |= LEAF_SEL;
#endif
    }
    uint inner = 0;
    for (uint j = 0; j < WIDTH; ++j) {
        uint s = j < m ? out[j] : INVALID_INDEX;
        sel[(size_t)i * WIDTH + j] = s;
        if (j < m && !(s & LEAF_SEL)) inner++;
    }
    n_inner[i] = inner;
}

/* Writes wide node level_base + i (SoA: 6 box arrays, child, count) and queues its inner
 * children at next_base + slot[i] onwards, in child order. */
kernel void wide_emit(global const uint *frontier, uint nf, uint level_base, uint next_base,
                      global const uint *sel, global const uint *slot,
                      global const Node *nodes, global const uint *prim_first,
                      global const uint *prim_count, global float *wide,
                      global uint *next_frontier)
{
    uint i = get_global_id(0);
    if (i >= nf) return;
    global float *wn = wide + (size_t)(level_base + i) * (8 * WIDTH);
    global uint *wc = (global uint *)(wn + 6 * WIDTH);
    uint next = slot[i];
    for (uint j = 0; j < WIDTH; ++j) {
        uint s = sel[(size_t)i * WIDTH + j];
        if (s == INVALID_INDEX) {                /* empty slot: inverted infinite box */
            wn[j] = wn[WIDTH + j] = wn[2 * WIDTH + j] = INFINITY;
            wn[3 * WIDTH + j] = wn[4 * WIDTH + j] = wn[5 * WIDTH + j] = -INFINITY;
            wc[j] = INVALID_INDEX;
            wc[WIDTH + j] = 0;
            continue;
        }
        uint y = s & ~LEAF_SEL;
        global const Node *b = nodes + y;
        wn[j] = b->lo[0]; wn[WIDTH + j] = b->lo[1]; wn[2 * WIDTH + j] = b->lo[2];
        wn[3 * WIDTH + j] = b->hi[0]; wn[4 * WIDTH + j] = b->hi[1]; wn[5 * WIDTH + j] = b->hi[2];
        if (s & LEAF_SEL) {
            wc[j] = prim_first[y];
            wc[WIDTH + j] = prim_count[y];
        } else {
            wc[j] = next_base + next;
            wc[WIDTH + j] = 0;
            next_frontier[next] = y;
            next++;
        }
    }
}
