/* Bottom-up hand-off between work-items (finalize.cl raw_bottom_up, lbvh.cl
 * lbvh_apetrei, collapse.cl bin_bottom_up, treelet.cl treelet_walk): one work-item per
 * leaf walks towards the
 * root; at each node the second child to arrive (visit counter) combines both children's
 * results, one of which another work-item wrote. For that read to be defined, not merely working in practice:
 * - OpenCL C 2.0 and later, with acq_rel atomics at device scope: the counter increment
 *   is an acq_rel read-modify-write, so everything the first arriver wrote before it
 *   happens-before what the second reads after it; the exchanged data stay plain loads
 *   and stores (on x86 the increment is the same locked add as atomic_inc).
 * - OpenCL C 1.2 (Oclgrind, some GPUs): its memory model orders no plain accesses
 *   between work-items, so the exchanged words themselves are written and read with
 *   atomics (atomic_xchg, atomic_or with 0), fenced on both sides of the counter.
 * Every access to exchanged data inside such a kernel goes through handoff_store_* /
 * handoff_load_*; data read only by later kernels may stay plain. */
#ifndef BVHCL_HANDOFF_H
#define BVHCL_HANDOFF_H

#if __OPENCL_C_VERSION__ >= 200 && (__OPENCL_C_VERSION__ < 300 || \
    (defined(__opencl_c_atomic_order_acq_rel) && defined(__opencl_c_atomic_scope_device)))
#define HANDOFF_ACQ_REL 1
/* PoCL 3.0 emits atomic_fetch_add_explicit as an out-of-line call, one per node a walk
 * climbs; clang's __atomic_fetch_add with __ATOMIC_ACQ_REL is the same acq_rel
 * read-modify-write at a wider (system) scope, inline: on x86 the same lock xadd
 * (icosphere(8)'s LBVH walk 18.1 -> 16.7 ms). Only where measured: clang for x86-64. */
#if defined(__clang__) && defined(__x86_64__)
#define HANDOFF_CLANG_ATOMIC 1
#endif
#endif

/* The value of *counter before this arrival: 0 for the first child, 1 for the second. */
inline uint handoff_arrive(global uint *counter)
{
#if defined(HANDOFF_ACQ_REL) && defined(HANDOFF_CLANG_ATOMIC)
    return __atomic_fetch_add((volatile global uint *)counter, 1u, __ATOMIC_ACQ_REL);
#elif defined(HANDOFF_ACQ_REL)
    return atomic_fetch_add_explicit((volatile global atomic_uint *)counter, 1u,
                                     memory_order_acq_rel, memory_scope_device);
#else
    mem_fence(CLK_GLOBAL_MEM_FENCE);
    uint before = atomic_inc((volatile global uint *)counter);
    mem_fence(CLK_GLOBAL_MEM_FENCE);
    return before;
#endif
}

inline void handoff_store_uint(global uint *p, uint v)
{
#ifdef HANDOFF_ACQ_REL
    *p = v;
#else
    atomic_xchg((volatile global uint *)p, v);
#endif
}

inline uint handoff_load_uint(global const uint *p)
{
#ifdef HANDOFF_ACQ_REL
    return *p;
#else
    return atomic_or((volatile global uint *)p, 0u);
#endif
}

inline void handoff_store_float(global float *p, float v)
{
    handoff_store_uint((global uint *)p, as_uint(v));
}

inline float handoff_load_float(global const float *p)
{
    return as_float(handoff_load_uint((global const uint *)p));
}

inline void handoff_store_float4(global float4 *p, float4 v)
{
#ifdef HANDOFF_ACQ_REL
    *p = v;
#else
    global float *f = (global float *)p;
    handoff_store_float(f, v.x); handoff_store_float(f + 1, v.y);
    handoff_store_float(f + 2, v.z); handoff_store_float(f + 3, v.w);
#endif
}

inline float4 handoff_load_float4(global const float4 *p)
{
#ifdef HANDOFF_ACQ_REL
    return *p;
#else
    global const float *f = (global const float *)p;
    return (float4)(handoff_load_float(f), handoff_load_float(f + 1),
                    handoff_load_float(f + 2), handoff_load_float(f + 3));
#endif
}

inline void handoff_store_uint2(global uint2 *p, uint2 v)
{
#ifdef HANDOFF_ACQ_REL
    *p = v;
#else
    handoff_store_uint((global uint *)p, v.x);
    handoff_store_uint((global uint *)p + 1, v.y);
#endif
}

inline uint2 handoff_load_uint2(global const uint2 *p)
{
#ifdef HANDOFF_ACQ_REL
    return *p;
#else
    return (uint2)(handoff_load_uint((global const uint *)p),
                   handoff_load_uint((global const uint *)p + 1));
#endif
}

#endif
