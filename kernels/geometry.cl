/* Triangle bounds, centroids, reductions and the leaf-ordered triangle array. */
#include "bvh.h"
#include "degenerate.h"

/* Per-face boxes and centroids, one work-item per chunk of `chunk` faces, each also
 * writing its chunk's bounds of both (part_boxes, part_centroids: reduce_boxes takes
 * them to the scene's box and centroid box without reading every face's again: a pass
 * over 21-42 MB less on icosphere(8), ~1 ms). WITH_BOXES 0: centroids alone, for the
 * builders that read no per-face boxes (LBVH: its walk reads them from
 * gather_triangles), 16 bytes a face written instead of 48. */
inline void prim_chunk(global const float *vertices, global const uint *faces, uint n, uint chunk,
                       bool with_boxes, global Box *boxes, global float4 *centroids,
                       global Box *part_boxes, global Box *part_centroids)
{
    uint g = get_global_id(0);
    uint b = g * chunk;
    if (b < n) {
        uint e = min(n, b + chunk);
        Box cb = box_empty(), bb = box_empty();
        for (uint i = b; i < e; ++i) {
            uint3 f = load_face(faces, i);
            float4 p = load_point(vertices, f.x), q = load_point(vertices, f.y);
            float4 r = load_point(vertices, f.z);
            float4 lo = vmin4(vmin4(p, q), r), hi = vmax4(vmax4(p, q), r);
            float4 c = 0.5f * lo + 0.5f * hi;    /* no overflow past FLT_MAX / 2 */
            if (with_boxes) {
                STREAM_STORE(lo, &boxes[i].lo);
                STREAM_STORE(hi, &boxes[i].hi);
                bb.lo = vmin4(bb.lo, lo);
                bb.hi = vmax4(bb.hi, hi);
            }
            STREAM_STORE(c, centroids + i);
            cb.lo = vmin4(cb.lo, c);
            cb.hi = vmax4(cb.hi, c);
        }
        part_centroids[g] = cb;
        if (with_boxes) part_boxes[g] = bb;
    }
    STREAM_FENCE();
}

kernel void prim_bounds(global const float *vertices, global const uint *faces, uint n,
                        uint chunk, global Box *boxes, global float4 *centroids,
                        global Box *part_boxes, global Box *part_centroids)
{
    prim_chunk(vertices, faces, n, chunk, true, boxes, centroids, part_boxes, part_centroids);
}

kernel void prim_centroids(global const float *vertices, global const uint *faces, uint n,
                           uint chunk, global float4 *centroids, global Box *part_centroids)
{
    prim_chunk(vertices, faces, n, chunk, false, 0, centroids, 0, part_centroids);
}

/* One work-item per chunk of boxes; run again on the partials to reach one box. */
kernel void reduce_boxes(global const Box *boxes, uint n, uint chunk, global Box *partial)
{
    uint g = get_global_id(0);
    uint begin = g * chunk;
    if (begin >= n) return;
    uint end = min(n, begin + chunk);
    Box acc = box_empty();
    for (uint i = begin; i < end; ++i) acc = box_union(acc, boxes[i]);
    partial[g] = acc;
}

/* Boxes in a builder's primitive order, so finalize's bottom-up pass streams them. */
kernel void gather_boxes(global const Box *boxes, global const uint *prim_order, uint n,
                         global Box *out)
{
    uint k = get_global_id(0);
    if (k < n) {
        if (k + GATHER_AHEAD < n) PREFETCH(boxes + prim_order[k + GATHER_AHEAD]);
        Box b = boxes[prim_order[k]];
        STREAM_STORE(b.lo, &out[k].lo);
        STREAM_STORE(b.hi, &out[k].hi);
    }
    STREAM_FENCE();
}

/* Block b of tri8 (bvh.h's layout, which traversal reads): the faces prim_order[8b ..
 * 8b + 7], zeros past n. One work-item per block, so each of its 9 rows is one whole
 * float8, streamed (bvh.h STREAM_STORE): one work-item per slot wrote 9 scalars at a
 * stride and took 6.5-8 ms on icosphere(8), this 4.6-4.9 (plain stores: 6.5). With
 * write_boxes, also the faces' boxes in that order (of the corners as given), from the
 * corners it has read anyway: LBVH's walk reads them, and gather_boxes plus a separate
 * gather_triangles took ~2.6 ms more on icosphere(8) (interleaved). */
#ifdef DEGENERATE_FP64
/* 3 x the largest component of (q - p) x (w - p) below FLT_MIN, in double (the host's
 * too_small_to_hit rule; degenerate.h's cross) */
inline bool tiny_in_double(float4 p, float4 q, float4 w)
{
    double3 c = cross_double(p, q, w);
    c = c < 0.0 ? -c : c;
    return 3.0 * (c.x > c.y ? (c.x > c.z ? c.x : c.z) : (c.y > c.z ? c.y : c.z)) <
           (double)FLT_MIN;
}
#endif

/* count_rows_lost's confirmation, lane by lane, of the faces its filter flagged (rare;
 * kept out of the filter, whose blocks would otherwise all pay for the private arrays). */
__attribute__((noinline)) void confirm_lost(const float8 *r, int8 found, uint b, float s,
                                            global uint *lost)
{
    int lanes[8];
    float c[TRI8_ROWS][8];
    vstore8(found, 0, lanes);
    for (uint row = 0; row < TRI8_ROWS; ++row) vstore8(r[row], 0, c[row]);
    for (uint j = 0; j < 8; ++j) {
        if (!lanes[j]) continue;
        float4 p = (float4)(c[0][j], c[1][j], c[2][j], 0.0f) * s;
        float4 q = (float4)(c[3][j], c[4][j], c[5][j], 0.0f) * s;
        float4 w = (float4)(c[6][j], c[7][j], c[8][j], 0.0f) * s;
#ifdef DEGENERATE_FP64
        if (!tiny_in_double(p, q, w)) continue;
#else
        if (cross_is_zero(p, q, w)) continue;
#endif
        atomic_inc(lost);
        atomic_min(lost + 1, 8 * b + j);
    }
}

/* Counts into lost[0] the faces of a tri8 block (rows r, block b of n faces, corners as
 * traced: degenerate.h's traced_corners) that the test can never hit in units of s
 * (the corners times s, a power of two), lost[1] = the first one's position: faces with
 * an edge whose determinant is at most sqrt(3) |e1 x e2| <= 3 x the largest cross
 * component, here below FLT_MIN. The edge is judged before scaling: one that vanishes in
 * the scaled units was lost too. In float8 over the block's lanes as a filter (a scalar
 * test per face cost LBVH's gather ~10 ms on icosphere(8)), then each face it flags in
 * double, the host's rule (geometry.too_small_to_hit): a float cross product of a
 * sliver can cancel to 0. Without doubles, a face whose float cross is exactly 0 counts
 * as degenerate, as the host's zero-area test would take it, and is not counted. */
inline void count_rows_lost(const float8 *r, uint b, uint n, float s, global uint *lost)
{
    float8 ax = r[0], ay = r[1], az = r[2], bx = r[3], by = r[4], bz = r[5];
    float8 cx = r[6], cy = r[7], cz = r[8];
    float8 ux = bx * s - ax * s, uy = by * s - ay * s, uz = bz * s - az * s;
    float8 vx = cx * s - ax * s, vy = cy * s - ay * s, vz = cz * s - az * s;
    float8 nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    nx = nx < 0.0f ? -nx : nx; ny = ny < 0.0f ? -ny : ny; nz = nz < 0.0f ? -nz : nz;
    int8 found = 3.0f * OP_MAX(nx, OP_MAX(ny, nz)) < (float8)(FLT_MIN);
    int4 f4 = found.lo | found.hi;
    int2 f2 = f4.lo | f4.hi;
    if (!(f2.x | f2.y)) return;                 /* the usual block: nothing near the limit */
    int8 k = (int8)((int)(8 * b)) + (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    found &= (k < (int8)((int)n)) &
             ((ax != bx) | (ay != by) | (az != bz) | (ax != cx) | (ay != cy) | (az != cz));
    confirm_lost(r, found, b, s, lost);
}
kernel void gather_triangles(global const float *vertices, global const uint *faces,
                             global const uint *prim_order, uint n, global float8 *tri8,
                             uint write_boxes, global Box *boxes, global uint *lost)
{
    uint b = get_global_id(0);
    if (b >= (n + 7) / 8) {
        STREAM_FENCE();
        return;
    }
    float4 A[8], B[8], C[8];
    for (uint j = 0; j < 8; ++j) {
        uint k = 8 * b + j;
        A[j] = B[j] = C[j] = (float4)(0.0f);
        if (k < n) {
            /* the face 2 * GATHER_AHEAD items ahead, the corners of the one GATHER_AHEAD ahead */
            if (k + 2 * GATHER_AHEAD < n) PREFETCH(faces + 3 * prim_order[k + 2 * GATHER_AHEAD]);
            if (k + GATHER_AHEAD < n) {
                uint3 g = load_face(faces, prim_order[k + GATHER_AHEAD]);
                PREFETCH(vertices + 3 * g.x);
                PREFETCH(vertices + 3 * g.y);
                PREFETCH(vertices + 3 * g.z);
            }
            uint3 f = load_face(faces, prim_order[k]);
            A[j] = load_point(vertices, f.x);
            B[j] = load_point(vertices, f.y);
            C[j] = load_point(vertices, f.z);
            if (write_boxes) {
                STREAM_STORE(vmin4(vmin4(A[j], B[j]), C[j]), &boxes[k].lo);
                STREAM_STORE(vmax4(vmax4(A[j], B[j]), C[j]), &boxes[k].hi);
            }
            traced_corners(&A[j], &B[j], &C[j]);
        }
    }
    global float8 *q = tri8 + (size_t)b * TRI8_ROWS;
#define TRI8_ROW(V, c) (float8)(V[0].c, V[1].c, V[2].c, V[3].c, V[4].c, V[5].c, V[6].c, V[7].c)
    STREAM_STORE(TRI8_ROW(A, x), q + 0); STREAM_STORE(TRI8_ROW(A, y), q + 1);
    STREAM_STORE(TRI8_ROW(A, z), q + 2); STREAM_STORE(TRI8_ROW(B, x), q + 3);
    STREAM_STORE(TRI8_ROW(B, y), q + 4); STREAM_STORE(TRI8_ROW(B, z), q + 5);
    STREAM_STORE(TRI8_ROW(C, x), q + 6); STREAM_STORE(TRI8_ROW(C, y), q + 7);
    STREAM_STORE(TRI8_ROW(C, z), q + 8);
    float8 r[TRI8_ROWS] = {TRI8_ROW(A, x), TRI8_ROW(A, y), TRI8_ROW(A, z), TRI8_ROW(B, x),
                           TRI8_ROW(B, y), TRI8_ROW(B, z), TRI8_ROW(C, x), TRI8_ROW(C, y),
                           TRI8_ROW(C, z)};
#undef TRI8_ROW
    count_rows_lost(r, b, n, 1.0f, lost);
    STREAM_FENCE();
}

/* ---- Morton codes ---------------------------------------------------------------
 * Centroids quantised over the centroid bounds and bit-interleaved. The host picks the
 * live axes (those with extent) and passes one row per live axis: q_j = dot(c - lo,
 * row_j) with row_j = 2^bits_j / extent * e_axis, so a flat scene spends all its bits
 * on the axes that have extent and a zero extent never divides. MORTON_BITS is 30 (uint
 * codes) or 63 (ulong codes). */
#ifndef MORTON_BITS
#define MORTON_BITS 30
#endif
#if MORTON_BITS > 32
typedef ulong morton_t;
#else
typedef uint morton_t;
#endif

/* MORTON_LANES codes per work-item in explicit vectors: LLVM's cost model would not
 * vectorise the scalar kernel over the work-items (17 ns per code on icosphere(8),
 * scalar code with branches for the saturating conversion; now ~5x faster). Vectors
 * stay within 256 bits: wider ones change the call ABI without AVX-512 and PoCL warns. */
#if MORTON_BITS > 32
#define MORTON_LANES 4
typedef ulong4 codeL_t;
typedef float4 floatL_t;
typedef uint4 uintL_t;
#define CONVERT_CODEL convert_ulong4
#define VSTORE_L vstore4
#define LANE_IDS ((uint4)(0, 1, 2, 3))
#define CENTROID_LANES(c, s) ((float4)(c[0].s, c[1].s))      /* two centroids per c[k] */
/* Bits 0..20 of x to bits 0, 3, 6, ..., 60. */
inline ulong4 morton_spread3(ulong4 x)
{
    x &= 0x1FFFFFul;
    x = (x | x << 32) & 0x1F00000000FFFFul;
    x = (x | x << 16) & 0x1F0000FF0000FFul;
    x = (x | x << 8) & 0x100F00F00F00F00Ful;
    x = (x | x << 4) & 0x10C30C30C30C30C3ul;
    x = (x | x << 2) & 0x1249249249249249ul;
    return x;
}

/* Bits 0..31 of x to bits 0, 2, 4, ..., 62. */
inline ulong4 morton_spread2(ulong4 x)
{
    x &= 0xFFFFFFFFul;
    x = (x | x << 16) & 0x0000FFFF0000FFFFul;
    x = (x | x << 8) & 0x00FF00FF00FF00FFul;
    x = (x | x << 4) & 0x0F0F0F0F0F0F0F0Ful;
    x = (x | x << 2) & 0x3333333333333333ul;
    x = (x | x << 1) & 0x5555555555555555ul;
    return x;
}
#else
#define MORTON_LANES 8
typedef uint8 codeL_t;
typedef float8 floatL_t;
typedef uint8 uintL_t;
#define CONVERT_CODEL convert_uint8
#define VSTORE_L vstore8
#define LANE_IDS ((uint8)(0, 1, 2, 3, 4, 5, 6, 7))
#define CENTROID_LANES(c, s) ((float8)(c[0].s, c[1].s, c[2].s, c[3].s))
/* 32-bit versions for the 30-bit codes: plain uint arithmetic, no 64-bit shifts. */
inline uint8 morton_spread3(uint8 x)
{
    x &= 0x3FFu;
    x = (x | x << 16) & 0x030000FFu;
    x = (x | x << 8) & 0x0300F00Fu;
    x = (x | x << 4) & 0x030C30C3u;
    x = (x | x << 2) & 0x09249249u;
    return x;
}

inline uint8 morton_spread2(uint8 x)
{
    x &= 0xFFFFu;
    x = (x | x << 8) & 0x00FF00FFu;
    x = (x | x << 4) & 0x0F0F0F0Fu;
    x = (x | x << 2) & 0x33333333u;
    x = (x | x << 1) & 0x55555555u;
    return x;
}
#endif

/* q = dot(c - lo, row) truncated and at most max_q; NaN and negatives become 0. Rows
 * put the far end just below 2^bits, but rounding (or a row clamped to FLT_MAX for a tiny
 * extent) can go beyond: the float clamp at max_q (which rounds to at most 2^bits, and
 * bits < the code type's width) keeps the conversion defined, the integer min exact. */
inline codeL_t morton_quantise(floatL_t dx, floatL_t dy, floatL_t dz, float4 row, ulong max_q)
{
    floatL_t q = dx * row.x + dy * row.y + dz * row.z;
    q = q > (floatL_t)(0.0f) ? q : (floatL_t)(0.0f);
    q = q < (floatL_t)((float)max_q) ? q : (floatL_t)((float)max_q);
    codeL_t v = CONVERT_CODEL(q);
    return v < (codeL_t)(max_q) ? v : (codeL_t)(max_q);
}

/* n_axes live axes (0..3); max_q0..2: the largest quantised value per row; unit 1, or
 * 0.5 where the centroid extent overflows (bvhcl.geometry.morton_codes: lo and the rows
 * are then in half units). For 2 live
 * axes row 0 has one bit fewer than row 1 when the total is odd (63 = 31 + 32).
 * Launched over ceil(n / MORTON_LANES) work-items; the last one takes the tail
 * through private copies. */
kernel void morton_codes(global const float4 *centroids, uint n, float unit, float4 lo, float4 row0,
                         float4 row1, float4 row2, uint n_axes, ulong max_q0, ulong max_q1,
                         ulong max_q2, global morton_t *codes, global uint *ids)
{
    uint i0 = MORTON_LANES * get_global_id(0);
    if (i0 >= n) return;
    uint count = min(n - i0, (uint)MORTON_LANES);
    float8 c[MORTON_LANES / 2];   /* two centroids each: x y z w x y z w */
    if (count == MORTON_LANES) {
        for (uint k = 0; k < MORTON_LANES / 2; ++k)
            c[k] = vload8(k, (global const float *)(centroids + i0));
    } else {
        float tail[4 * MORTON_LANES];
        for (uint k = 0; k < 4 * MORTON_LANES; ++k) tail[k] = 0.0f;
        for (uint k = 0; k < count; ++k) vstore4(centroids[i0 + k], k, tail);
        for (uint k = 0; k < MORTON_LANES / 2; ++k) c[k] = vload8(k, tail);
    }
    floatL_t dx = unit * CENTROID_LANES(c, s04) - lo.x;
    floatL_t dy = unit * CENTROID_LANES(c, s15) - lo.y;
    floatL_t dz = unit * CENTROID_LANES(c, s26) - lo.z;
    codeL_t q0 = morton_quantise(dx, dy, dz, row0, max_q0);
    codeL_t q1 = morton_quantise(dx, dy, dz, row1, max_q1);
    codeL_t q2 = morton_quantise(dx, dy, dz, row2, max_q2);
    codeL_t code = n_axes == 3 ? (morton_spread3(q0) << 2) | (morton_spread3(q1) << 1) |
                                     morton_spread3(q2)
                 : n_axes == 2 ? (morton_spread2(q0) << 1) | morton_spread2(q1)
                 : n_axes == 1 ? q0 : (codeL_t)(0);
    uintL_t id = (uintL_t)(i0) + LANE_IDS;
    if (count == MORTON_LANES) {
        VSTORE_L(code, 0, codes + i0);
        VSTORE_L(id, 0, ids + i0);
    } else {
        morton_t out[MORTON_LANES];
        uint oid[MORTON_LANES];
        VSTORE_L(code, 0, out);
        VSTORE_L(id, 0, oid);
        for (uint k = 0; k < count; ++k) { codes[i0 + k] = out[k]; ids[i0 + k] = oid[k]; }
    }
}

/* tri8's n triangles times s (a power of two: bvhcl.geometry.tri_scale), in place, one
 * work-item per block of 8, counting into lost the faces the test cannot hit in the
 * new units (their edges judged as given). */
kernel void scale_triangles(global float8 *tri8, uint n, float s, global uint *lost)
{
    uint b = get_global_id(0);
    if (b >= (n + 7) / 8) return;
    global float8 *q = tri8 + (size_t)b * TRI8_ROWS;
    float8 r[TRI8_ROWS];
    for (uint k = 0; k < TRI8_ROWS; ++k) r[k] = q[k];
    count_rows_lost(r, b, n, s, lost);
    for (uint k = 0; k < TRI8_ROWS; ++k) q[k] = r[k] * s;
}

/* The same count over tri8 as it is (a refitted tree's triangles, in its units), one
 * work-item per block of 8 (one per triangle, reading 9 scattered floats each, took
 * ~11 ms on icosphere(8)). */
kernel void count_too_small(global const float8 *tri8, uint n, global uint *lost)
{
    uint b = get_global_id(0);
    if (b >= (n + 7) / 8) return;
    float8 r[TRI8_ROWS];
    for (uint k = 0; k < TRI8_ROWS; ++k) r[k] = tri8[(size_t)b * TRI8_ROWS + k];
    count_rows_lost(r, b, n, 1.0f, lost);
}
