/* The leaf test shared by both traversals: a leaf's triangles 8 at a time from tri8
 * (bvh.h's layout, tri8_at), and the lane-mask helpers it and the wide traversal use. Include
 * after ray.h. */
#ifndef BVHCL_LEAF8_H
#define BVHCL_LEAF8_H

/* Lane bits of a comparison mask (lanes 0 or -1): bit j set where lane j is. On x86
 * (PoCL compiles for the host, with its feature macros) one movmskps reads the sign
 * bits; elsewhere an AND with the lane bits and an OR reduction, which LLVM compiles
 * to ~7 shuffles and ORs (BVH8 random rays on Sponza 7.2-7.3 -> 7.8-8.2 Mrays/s with the
 * former; Oclgrind and other devices take the latter). */
#if defined(__clang__) && defined(__AVX__)
#define MASK8(m) ((uint)__builtin_ia32_movmskps256(as_float8(m)))
#define MASK4(m) ((uint)__builtin_ia32_movmskps(as_float4(m)))
#else
inline uint mask8_bits(int8 m)
{
    uint8 v = as_uint8(m) & (uint8)(1, 2, 4, 8, 16, 32, 64, 128);
    uint4 a = v.lo | v.hi;
    uint2 b = a.lo | a.hi;
    return b.x | b.y;
}
inline uint mask4_bits(int4 m)
{
    uint4 v = as_uint4(m) & (uint4)(1, 2, 4, 8);
    uint2 b = v.lo | v.hi;
    return b.x | b.y;
}
#define MASK8(m) mask8_bits(m)
#define MASK4(m) mask4_bits(m)
#endif
#define ABS8(x) as_float8(as_uint8(x) & (uint8)(0x7FFFFFFFu))

/* ray.h's t_coarse, lane by lane (the same operations: the same decisions), for the
 * lanes of ok; most blocks end at the first check */
inline int8 t_coarse8(int8 ok, float8 za, float8 zb, float8 zc, float8 det, float8 T,
                      float8 tmin, float8 tmax, float8 Ax, float8 Ay, float8 Bx, float8 By,
                      float8 Cx, float8 Cy)
{
    float8 zm = OP_MAX(ABS8(za), OP_MAX(ABS8(zb), ABS8(zc)));
    int8 coarse = ok & (zm * det > (float8)(T_COARSE) * ABS8(T));
    if (!MASK8(coarse)) return coarse;
    float8 pu = ABS8(Cx * By) + ABS8(Cy * Bx) + ABS8(Ax * Cy) + ABS8(Ay * Cx) +
                ABS8(Bx * Ay) + ABS8(By * Ax);
    float8 e = zm * pu * T_ERROR, lo = tmin * det, hi = tmax * det;
    int8 near_bound = (ABS8(T - lo) <= e) | (ABS8(T - hi) <= e);
#ifdef ANY_HIT
    return coarse & near_bound;
#else
    return coarse & (((T >= lo) & (T < hi)) | near_bound);
#endif
}

/* set bits of an 8-bit mask (popcount is an out-of-line call on PoCL) */
inline uint bit_count8(uint b)
{
    b = b - ((b >> 1) & 0x55u);
    b = (b & 0x33u) + ((b >> 2) & 0x33u);
    return (b + (b >> 4)) & 0x0Fu;
}

/* index of the lowest set bit of a nonzero 8-bit mask */
inline uint lowest_bit8(uint b)
{
    return bit_count8((b & (0u - b)) - 1u);
}

/* the least / greatest of 8 floats, by operators (fmin and friends are out-of-line calls
 * on PoCL) */
inline float hmin8(float8 v)
{
    float4 a = OP_MIN(v.lo, v.hi);
    float2 b = OP_MIN(a.lo, a.hi);
    return OP_MIN(b.x, b.y);
}

inline float hmax8(float8 v)
{
    float4 a = OP_MAX(v.lo, v.hi);
    float2 b = OP_MAX(a.lo, a.hi);
    return OP_MAX(b.x, b.y);
}

/* Watertight test of one leaf's triangles, 8 at a time: tri_hit's arithmetic lane by
 * lane (same operations, same order, FP_CONTRACT off, so each lane's U, V, W, T and det
 * are bit-identical to tri_hit's). A leaf [first, first + count) spans whole or
 * partial blocks, masked. Lanes on an edge in float (U, V or W == 0) are decided by
 * tri_hit itself (its fp64 rule). Closest hit: the nearest accepted lane (ties: lowest
 * index), as tri_hit's loop would pick up to ties of equal t. Returns true on a hit. */
ALWAYS_INLINE bool leaf_hit(global const float8 *tri8, uint first, uint count, const Ray *r,
                            float tmin, float *best, int *best_k, float *bu, float *bv,
                            uint *n_tested)
{
    const float3 to = RAY_TORG(r);
    const float ox = comp(to, r->kx), oy = comp(to, r->ky), oz = comp(to, r->kz);
    const float8 vox = (float8)(ox), voy = (float8)(oy), voz = (float8)(oz);
    const float8 vsx = (float8)(r->sx), vsy = (float8)(r->sy), vsz = (float8)(r->sz);
    const int8 lanes = (int8)(0, 1, 2, 3, 4, 5, 6, 7);
    bool any = false;
    uint end = first + count;
    for (uint b = first >> 3; 8 * b < end; ++b) {
        global const float8 *q = tri8 + (size_t)b * TRI8_ROWS;
        int8 idx = (int8)(8 * b) + lanes;
        int8 in = (idx >= (int8)((int)first)) & (idx < (int8)((int)end));
        float8 Az = q[r->kz] - voz, Bz = q[3 + r->kz] - voz, Cz = q[6 + r->kz] - voz;
        float8 Ax = (q[r->kx] - vox) - vsx * Az;
        float8 Ay = (q[r->ky] - voy) - vsy * Az;
        float8 Bx = (q[3 + r->kx] - vox) - vsx * Bz;
        float8 By = (q[3 + r->ky] - voy) - vsy * Bz;
        float8 Cx = (q[6 + r->kx] - vox) - vsx * Cz;
        float8 Cy = (q[6 + r->ky] - voy) - vsy * Cz;
        float8 U = Cx * By - Cy * Bx;
        float8 V = Ax * Cy - Ay * Cx;
        float8 W = Bx * Ay - By * Ax;
        const float8 zero = (float8)(0.0f);
#ifdef HAVE_FP64
        int8 edge = in & ((U == zero) | (V == zero) | (W == zero));
        in &= ~edge;
#endif
        int8 ok = in & ~(((U < zero) | (V < zero) | (W < zero)) & ((U > zero) | (V > zero) | (W > zero)));
        float8 det = U + V + W;
        /* |det| >= FLT_MIN, as tri_hit: a subnormal det would give inf (a "hit" at inf) */
        ok &= (det >= (float8)(FLT_MIN)) | (det <= (float8)(-FLT_MIN));
        float8 za = vsz * Az, zb = vsz * Bz, zc = vsz * Cz;
        float8 T = U * za + V * zb + W * zc;
        int8 flip = det < zero;
        det = flip ? -det : det;
        T = flip ? -T : T;
#ifdef HAVE_FP64
        /* lanes whose float T is too coarse to decide on (ray.h t_coarse): tri_hit
         * decides them in double, below, as edge lanes */
        int8 coarse = t_coarse8(ok, za, zb, zc, det, T, (float8)(tmin), (float8)(*best), Ax, Ay,
                                Bx, By, Cx, Cy);
        ok &= ~coarse;
#endif
        ok &= (T >= (float8)(tmin) * det) & (T < (float8)(*best) * det);   /* NaN T fails */
        *n_tested += (uint)bit_count8(MASK8(in));
        if (MASK8(ok)) {
            float8 inv_det = (float8)(1.0f) / det;
            float8 t = T * inv_det;
            float8 tm = ok ? t : (float8)(INFINITY);
            float m = hmin8(tm);
            uint j = lowest_bit8(MASK8(ok & (tm == (float8)(m))));
            float8 sgn = flip ? (float8)(-1.0f) : (float8)(1.0f);    /* det's sign */
            int8 pick = lanes == (int8)((int)j);        /* other lanes may be inf/NaN */
            float8 uu = pick ? sgn * V * inv_det : zero, vv = pick ? sgn * W * inv_det : zero;
            float4 u4 = uu.lo + uu.hi, v4 = vv.lo + vv.hi;
            float2 u2 = u4.lo + u4.hi, v2 = v4.lo + v4.hi;
            *best = m;
            *best_k = (int)(8 * b + j);
            *bu = u2.x + u2.y;
            *bv = v2.x + v2.y;
            any = true;
#ifdef ANY_HIT
            return true;
#endif
        }
#ifdef HAVE_FP64
        uint counted = MASK8(edge), eb = counted | MASK8(coarse);
        for (uint j = 0; eb && j < 8; ++j) {
            if (!(eb & (1u << j))) continue;
            eb &= ~(1u << j);
            float t, u, v;
            *n_tested += (counted >> j) & 1u;      /* coarse lanes were counted above */
            if (tri_hit((global const float *)tri8, 8 * b + j, r, tmin, *best, &t, &u, &v)) {
                *best = t; *best_k = (int)(8 * b + j); *bu = u; *bv = v;
                any = true;
#ifdef ANY_HIT
                return true;
#endif
            }
        }
#endif
    }
    return any;
}

#endif
