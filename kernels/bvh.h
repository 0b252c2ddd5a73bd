/* Shared types and helpers for every bvhcl kernel (inlined by the host loader). */
#ifndef BVHCL_BVH_H
#define BVHCL_BVH_H

/* Canonical binary node, 32 bytes (bvhcl.NODE_DTYPE).
 * count == 0: inner, children first and first + 1; count > 0: leaf. */
typedef struct { float lo[3]; uint first; float hi[3]; uint count; } Node;

/* Per-primitive bounds; w lanes unused (padding keeps float4 loads aligned). */
typedef struct { float4 lo; float4 hi; } Box;

/* Raw tree written by builders: x = left child, y = right child for inner nodes;
 * x = RAW_LEAF | first, y = count for leaves (into the builder's primitive order). */
#define RAW_LEAF 0x80000000u
#define INVALID_INDEX 0xFFFFFFFFu

/* Plain comparisons, not fmin/fmax: PoCL 3.0 compiles the vector builtins into
 * out-of-line calls (seen in objdump of its cache), several times slower here. Box data
 * is never NaN (inputs are validated). */
inline float4 vmin4(float4 a, float4 b) { return a < b ? a : b; }
inline float4 vmax4(float4 a, float4 b) { return a > b ? a : b; }
/* The same for any scalar or vector type (min/max are out-of-line calls too). */
#define OP_MIN(a, b) ((a) < (b) ? (a) : (b))
#define OP_MAX(a, b) ((a) > (b) ? (a) : (b))

/* Helpers in hot loops: clang's inliner leaves large ones (the triangle tests, the
 * bottom-up combine) as calls by its cost model, which then reload their arguments
 * through memory on every call. */
#ifdef __clang__
#define ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE inline
#endif

/* 8 consecutive private values as a vector, element by element: PoCL 3.0 emits vload8
 * as an out-of-line call. */
inline float8 ld8f(const float *p)
{
    return (float8)(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]);
}
inline uint8 ld8u(const uint *p)
{
    return (uint8)(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]);
}

/* Count of leading zero bits (OpenCL's clz, 32 or 64 for 0): PoCL 3.0 emits the clz
 * builtin as an out-of-line call, ~4 a step of the LBVH walk; clang's builtin is one
 * lzcnt (undefined for 0, hence the test). Only for x86-64 (PoCL's CPU devices):
 * Oclgrind cannot run the llvm.ctlz it becomes, and other compilers keep clz. */
#if defined(__clang__) && defined(__has_builtin) && defined(__x86_64__)
#if __has_builtin(__builtin_clz) && __has_builtin(__builtin_clzl)
#define BVHCL_CLANG_CLZ 1
#endif
#endif
inline uint clz32(uint x)
{
#ifdef BVHCL_CLANG_CLZ
    return x ? (uint)__builtin_clz(x) : 32u;
#else
    return clz(x);
#endif
}
inline uint clz64(ulong x)
{
#ifdef BVHCL_CLANG_CLZ
    return x ? (uint)__builtin_clzl(x) : 64u;
#else
    return (uint)clz(x);
#endif
}

/* The task of work-item g in a launch of a power-of-two size: g with its bits reversed.
 * PoCL hands each thread a contiguous share of a launch's work-groups, so where the
 * work sits in the first indices (binned_sah.cl's per-level launches, sized for a
 * level's capacity) or in runs of neighbouring ones (prims.cl radix_local's buckets),
 * the plain mapping gives it to one thread (binning 2x slower on two cores). Reversed,
 * every contiguous power-of-two share gets every share-th task. */
inline uint spread_index(uint g, uint size)
{
    uint r = g;
    r = ((r >> 1) & 0x55555555u) | ((r & 0x55555555u) << 1);
    r = ((r >> 2) & 0x33333333u) | ((r & 0x33333333u) << 2);
    r = ((r >> 4) & 0x0F0F0F0Fu) | ((r & 0x0F0F0F0Fu) << 4);
    r = ((r >> 8) & 0x00FF00FFu) | ((r & 0x00FF00FFu) << 8);
    r = (r >> 16) | (r << 16);
    return size > 1u ? r >> (32u - (31u - clz32(size))) : 0u;
}

/* Stores to write-once streams that no kernel reads back soon (the leaf-ordered
 * triangles, per-primitive bounds): clang's non-temporal store, on x86 a streaming store
 * that skips reading each cache line in before overwriting it (a 63 MB triangle
 * stream: 3.2-5.1 ms plain, 1.5-1.7 ms streamed, PoCL here). No work-item of the same
 * kernel may read what it streamed. Streaming stores are weakly ordered: a kernel that
 * streams ends every work-item with STREAM_FENCE(), an mfence by each work-group's last
 * work-item (PoCL runs a group's work-items in order on one thread), so the group's
 * stores are visible before the command completes, whatever PoCL's own
 * synchronisation does (~1 fence per 64 work-items). Other compilers get plain stores. */
#if defined(__has_builtin)
#if __has_builtin(__builtin_nontemporal_store) && defined(__x86_64__)
#define STREAM_STORE(v, p) __builtin_nontemporal_store((v), (p))
#if __OPENCL_C_VERSION__ >= 200
#define STREAM_FENCE() do { if (get_local_id(0) == get_local_size(0) - 1) \
    atomic_work_item_fence(CLK_GLOBAL_MEM_FENCE, memory_order_seq_cst, memory_scope_device); \
    } while (0)
#else
#define STREAM_FENCE() do { if (get_local_id(0) == get_local_size(0) - 1) \
    mem_fence(CLK_GLOBAL_MEM_FENCE); } while (0)
#endif
#endif
#endif
#ifndef STREAM_STORE
#define STREAM_STORE(v, p) (*(p) = (v))
#define STREAM_FENCE() do { } while (0)
#endif

/* Software prefetch of what a gather reads GATHER_AHEAD items ahead: PoCL runs a
 * kernel's work-items one after another on a core, so the random reads of successive
 * items (boxes or faces in Morton or leaf order) otherwise overlap little. Measured
 * (interleaved in one process): gather_boxes 4.5 -> 3.9 ms and gather_triangles 5.0 ->
 * 3.9 on icosphere(8), ploc_init 2.0 -> 1.5 on Sponza, emit_pairs' child reads: LBVH's
 * finalize 16.0 -> 15.1 ms on icosphere(8) (binned SAH's, whose children lie nearer,
 * unchanged). Not where the reads are already near in order (prim_bounds: none), nor
 * for scattered writes (emit_pairs' node writes: 1.4x slower). clang's builtin, a
 * prefetcht0, on x86-64; elsewhere nothing. */
#if defined(__has_builtin) && defined(__x86_64__)
#if __has_builtin(__builtin_prefetch)
#define PREFETCH(p) __builtin_prefetch((const global void *)(p))
#endif
#endif
#ifndef PREFETCH
#define PREFETCH(p) ((void)0)
#endif
#define GATHER_AHEAD 32

/* The device triangle layout, read by both traversals and written by finalize
 * (geometry.cl gather_triangles) and refit.cl: the leaf-ordered triangles in blocks of 8,
 * each block 9 rows of 8 lanes, v0x v0y v0z v1x ... v2z (bvhcl.geometry.tri_blocks;
 * padding lanes zero), so a leaf's triangles are tested 8 at a time with float8
 * operations (leaf8.h). Component c of corner v of triangle k: */
#define TRI8_ROWS 9
inline size_t tri8_at(uint k, uint v, int c)
{
    return (size_t)(k >> 3) * (8 * TRI8_ROWS) + (uint)(8 * (3 * (int)v + c)) + (k & 7u);
}

/* Element i of a packed 3-vector array (vertices, faces, ray origins) by scalar loads:
 * PoCL 3.0 emits vload3 as an out-of-line call too (the refit gather ran ~20% faster
 * without it). */
inline float4 load_point(global const float *p, uint i)
{
    p += 3 * (size_t)i;
    return (float4)(p[0], p[1], p[2], 0.0f);
}

inline uint3 load_face(global const uint *f, uint i)
{
    f += 3 * (size_t)i;
    return (uint3)(f[0], f[1], f[2]);
}

inline float box_area(float4 lo, float4 hi)
{
    float4 d = hi - lo;
    d = d > (float4)(0.0f) ? d : (float4)(0.0f);
    return 2.0f * (d.x * d.y + d.y * d.z + d.z * d.x);
}

/* box_area of the box scaled by s (the build's power-of-two area scale, bvhcl.geometry
 * area_scale): builders compare areas of scene-sized boxes, which overflow float32 near
 * 1e19 units and vanish near 1e-19; scaled by a power of two the comparisons are
 * exactly those of box_area wherever box_area is finite and normal. Corners scaled
 * before the subtraction: an extent can overflow where the scaled corners do not. */
inline float scaled_area(float4 lo, float4 hi, float s)
{
    return box_area(lo * s, hi * s);
}

inline Box box_empty(void)
{
    Box b;
    b.lo = (float4)(INFINITY, INFINITY, INFINITY, 0.0f);
    b.hi = (float4)(-INFINITY, -INFINITY, -INFINITY, 0.0f);
    return b;
}

inline Box box_union(Box a, Box b)
{
    Box r;
    r.lo = vmin4(a.lo, b.lo);
    r.hi = vmax4(a.hi, b.hi);
    return r;
}

/* Float <-> uint mapping that preserves order, for sorting and integer atomics. */
inline uint float_to_ordered(float f)
{
    uint u = as_uint(f);
    return (u & 0x80000000u) ? ~u : (u | 0x80000000u);
}

inline float ordered_to_float(uint u)
{
    return as_float((u & 0x80000000u) ? (u & 0x7FFFFFFFu) : ~u);
}

inline float axis_of(float4 v, uint axis)
{
    return axis == 0 ? v.x : (axis == 1 ? v.y : v.z);
}

/* The axis of a node's longest centroid extent and that extent (0: all centroids
 * coincide), from the presorted lists (each axis's first and last entries in
 * [b, e)): midpoint.cl and sweep_sah.cl. Where an extent overflows (a scene from -3e38
 * to 3e38) all three compare in half units, where they are finite: in full units they
 * were all inf and the first axis won. Ties: the first axis. */
inline uint longest_centroid_axis(global const float4 *centroids, global const uint *order,
                                  uint n, uint b, uint e, float *ext_out)
{
    float lo[3], hi[3], ext[3];
    bool wide = false;
    for (uint a = 0; a < 3; ++a) {
        lo[a] = axis_of(centroids[order[a * n + b]], a);
        hi[a] = axis_of(centroids[order[a * n + e - 1]], a);
        ext[a] = hi[a] - lo[a];
        wide |= ext[a] == INFINITY;
    }
    uint best = 0;
    float best_ext = -1.0f;
    for (uint a = 0; a < 3; ++a) {
        float x = wide ? 0.5f * hi[a] - 0.5f * lo[a] : ext[a];
        if (x > best_ext) { best_ext = x; best = a; }
    }
    *ext_out = best_ext;
    return best;
}

#endif
