/* Ray setup, robust slab test and watertight ray/triangle test shared by the binary
 * (traverse.cl) and wide (traverse_wide.cl) traversals, so both give identical hits.
 * Include after `#pragma OPENCL FP_CONTRACT OFF`: watertightness needs it. */
#ifndef BVHCL_RAY_H
#define BVHCL_RAY_H
#include "bvh.h"

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define HAVE_FP64 1
#endif

/* 1 + 2 gamma(3): the far distance of a slab test widened so rounding never drops a
 * box that the ray really enters (Ize 2013; PBRT's gamma bound). Widened means away from
 * the near side: a negative far distance (a box behind the origin, reached with
 * tmin < 0) is scaled towards 0 instead, by at most 1 - 2 gamma(3) (scaling it by
 * ROBUST_FAR lost every flat box behind the origin). T: the float type of f. A far
 * distance >= 0 is scaled exactly as before; with tmin >= 0 a negative one fails
 * anyway, so hits with tmin >= 0 are unchanged. */
#define ROBUST_FAR 1.00000036f
#define ROBUST_FAR_NEG 0.9999995f
#define ROBUST_WIDEN(f, T) ((f) * ((f) < (T)(0.0f) ? (T)(ROBUST_FAR_NEG) : (T)(ROBUST_FAR)))

/* The triangle test runs in tri8's units: the tree's tri_scale s (a power of two,
 * bvhcl.geometry.tri_scale) times the mesh's. Scaling by a power of two is exact, and
 * U, V, W, det and T all scale by s^2, so t, u, v and every decision come out
 * bit-identical, except where the products of unscaled coordinates overflowed or
 * vanished: a scene beyond ~1e19 or below ~1e-19 units, where every ray missed.
 * torg = s * origin and sz = 1 / (s * d_kz); sx, sy are ratios and do not change.
 * Only trees with s != 1 compile this in (TRI_SCALED, bvhcl.traverse): the extra
 * origin cost the binary traversal 2-4% on ordinary scenes. */
#ifdef TRI_SCALED
#define RAY_TORG(r) ((r)->torg)
#else
#define RAY_TORG(r) ((r)->org)
#endif
typedef struct {
    float3 org, inv;      /* box tests (mesh units); triangle tests too unless TRI_SCALED */
#ifdef TRI_SCALED
    float3 torg;          /* triangle tests (tri8 units) */
#endif
    int3 neg;             /* direction component < 0: slabs swap near and far planes */
    int kx, ky, kz;       /* watertight test: kz = dominant axis */
    float sx, sy, sz;     /* shear constants */
} Ray;

inline float comp(float3 v, int k) { return k == 0 ? v.x : (k == 1 ? v.y : v.z); }

inline Ray ray_setup(float3 o, float3 d, float tri_scale)
{
    Ray r;
    d = d + (float3)(0.0f);          /* -0 -> +0: zero components get inv = +inf */
    r.org = o;
#ifdef TRI_SCALED
    r.torg = o * tri_scale;
#endif
    r.inv = (float3)(1.0f) / d;
    r.neg = d < (float3)(0.0f);      /* operators: isless and fabs are out-of-line calls */
    float3 ad = r.neg ? -d : d;
    r.kz = (ad.x >= ad.y && ad.x >= ad.z) ? 0 : (ad.y >= ad.z ? 1 : 2);
    r.kx = r.kz == 2 ? 0 : r.kz + 1;
    r.ky = r.kx == 2 ? 0 : r.kx + 1;
    float dz = comp(d, r.kz);
    if (dz < 0.0f) { int t = r.kx; r.kx = r.ky; r.ky = t; }
    r.sx = comp(d, r.kx) / dz;
    r.sy = comp(d, r.ky) / dz;
#ifdef TRI_SCALED
    r.sz = (1.0f / dz) * (1.0f / tri_scale);
#else
    r.sz = 1.0f / dz;
#endif
    return r;
}

/* NaN or Inf in a ray's origin or direction (x - x is NaN for both; operators, as
 * isfinite is an out-of-line call on PoCL 3.0; kernels build without fast-math). */
/* Every component zero or subnormal: the ray misses (check_rays' rule). Devices that
 * keep subnormals would otherwise divide by them: 1 / 1e-40 is inf, and the watertight
 * test's shear turned such a ray's hit into t = NaN. By the exponent bits, as a
 * flush-to-zero device would compare them with zero. */
inline bool ray_dir_zero(float3 d)
{
    return ((as_uint(d.x) | as_uint(d.y) | as_uint(d.z)) & 0x7F800000u) == 0u;
}

inline bool ray_not_finite(float3 o, float3 d)
{
    float3 a = o - o, b = d - d;
    return a.x != 0.0f || a.y != 0.0f || a.z != 0.0f || b.x != 0.0f || b.y != 0.0f ||
           b.z != 0.0f;
}

/* Robust slab test. NaN only arises as 0 * inf for a zero direction component with the
 * origin on a slab plane, and is read as "inside" (near -inf, far +inf): conservative.
 * Written with operators, not fmax/fmin/select: PoCL 3.0 emits those builtins as
 * out-of-line calls in this loop. `a > b ? a : b` keeps b when a is NaN, and the running
 * value b is never NaN, so the results are those of the fmax/fmin formulation. */
#define RAY_MAX(a, b) ((a) > (b) ? (a) : (b))
#define RAY_MIN(a, b) ((a) < (b) ? (a) : (b))

inline bool box_hit(global const float4 *nodes4, uint node, const Ray *r, float tmin,
                    float tmax, float *tnear)
{
    float3 lo = nodes4[2 * node].xyz;
    float3 hi = nodes4[2 * node + 1].xyz;
    float3 tn = ((r->neg ? hi : lo) - r->org) * r->inv;
    float3 tf = ((r->neg ? lo : hi) - r->org) * r->inv;
    float n = RAY_MAX(tn.z, RAY_MAX(tn.y, RAY_MAX(tn.x, tmin)));
    float f = RAY_MIN(tf.z, RAY_MIN(tf.y, RAY_MIN(tf.x, INFINITY)));
    f = RAY_MIN(ROBUST_WIDEN(f, float), tmax);
    *tnear = n;
    return n <= f;
}

/* Whether a watertight test's float T (det > 0 after the flip; za, zb, zc the corners'
 * sheared distances along the ray, sz * Az ...) cannot decide the hit. T is a weighted
 * sum of those distances, so its rounding error is at most ~max|z| det 2^-24, which
 * exceeds t itself when a triangle is far larger than its distance (a floor 1e6 wide at
 * distance 1: 6% of t). Where max|z| det is more than T_COARSE times |T| (an error
 * beyond ~2^-16 of t), T decides neither a hit it would accept (its float t would
 * become the best that later triangles are compared with; not for ANY_HIT, where an
 * accepted hit ends the ray) nor one within E = max|z| (the sum of U, V and W's product
 * magnitudes) 2^-20 of the range's bounds (tmin, tmax: the best hit so far). Everywhere else
 * the float decision stands: on ordinary triangles, and for a shadow ray's own surface
 * at t ~ 0, clearly below its tmin. By operators, lane by lane as leaf8.h's float8 form
 * (traverse_packet.cl's too). */
#define T_COARSE 256.0f
#define T_ERROR 9.5367431640625e-07f            /* 2^-20 */
#define ABS_F(x) ((x) < 0.0f ? -(x) : (x))
inline bool t_coarse(float za, float zb, float zc, float det, float T, float tmin, float tmax,
                     float Ax, float Ay, float Bx, float By, float Cx, float Cy)
{
    float zm = RAY_MAX(ABS_F(za), RAY_MAX(ABS_F(zb), ABS_F(zc)));
    if (!(zm * det > T_COARSE * ABS_F(T))) return false;
    /* U, V, W's own rounding scales with their products, not with det: a grazing ray
     * on a tilted floor has det far below them (a reviewer's: t 133.44 for 135.64) */
    float pu = ABS_F(Cx * By) + ABS_F(Cy * Bx) + ABS_F(Ax * Cy) + ABS_F(Ay * Cx) +
               ABS_F(Bx * Ay) + ABS_F(By * Ax);
    float e = zm * pu * T_ERROR, lo = tmin * det, hi = tmax * det;
    bool near_bound = ABS_F(T - lo) <= e || ABS_F(T - hi) <= e;
#ifdef ANY_HIT
    return near_bound;             /* no best to keep: an accepted hit ends the ray */
#else
    return near_bound || (T >= lo && T < hi);
#endif
}

/* A t decided inside [tmin, tmax) kept there after its float rounding: the range's edge
 * where it rounds outside (nextafter(tmax, -inf) by operators: the builtin is an
 * out-of-line call on PoCL 3.0). tri_hit's double decisions and refine_t. */
inline float into_range(float t, float tmin, float tmax)
{
    if (t < tmin) t = tmin;
    if (t >= tmax)
        t = as_float(tmax > 0.0f ? as_uint(tmax) - 1u :
                     (tmax == 0.0f ? 0x80000001u : as_uint(tmax) + 1u));
    return t;
}

/* Watertight ray/triangle test (Woop, Benthin, Wald 2013) of triangle k of tri8, read
 * by component so the ray's axis permutation costs no branches. Accepts
 * tmin <= t < tmax. */
ALWAYS_INLINE bool tri_hit(global const float *tri8, uint k, const Ray *r, float tmin, float tmax,
                    float *t_out, float *u_out, float *v_out)
{
    float3 to = RAY_TORG(r);
    float ox = comp(to, r->kx), oy = comp(to, r->ky), oz = comp(to, r->kz);
    float Az = tri8[tri8_at(k, 0, r->kz)] - oz, Bz = tri8[tri8_at(k, 1, r->kz)] - oz;
    float Cz = tri8[tri8_at(k, 2, r->kz)] - oz;
    float Ax = (tri8[tri8_at(k, 0, r->kx)] - ox) - r->sx * Az;
    float Ay = (tri8[tri8_at(k, 0, r->ky)] - oy) - r->sy * Az;
    float Bx = (tri8[tri8_at(k, 1, r->kx)] - ox) - r->sx * Bz;
    float By = (tri8[tri8_at(k, 1, r->ky)] - oy) - r->sy * Bz;
    float Cx = (tri8[tri8_at(k, 2, r->kx)] - ox) - r->sx * Cz;
    float Cy = (tri8[tri8_at(k, 2, r->ky)] - oy) - r->sy * Cz;
    float U = Cx * By - Cy * Bx;
    float V = Ax * Cy - Ay * Cx;
    float W = Bx * Ay - By * Ax;
#ifdef HAVE_FP64
    if (U == 0.0f || V == 0.0f || W == 0.0f) {   /* on an edge in float: decide in double */
        U = (float)((double)Cx * (double)By - (double)Cy * (double)Bx);
        V = (float)((double)Ax * (double)Cy - (double)Ay * (double)Cx);
        W = (float)((double)Bx * (double)Ay - (double)By * (double)Ax);
    }
#endif
    if ((U < 0.0f || V < 0.0f || W < 0.0f) && (U > 0.0f || V > 0.0f || W > 0.0f)) return false;
    float det = U + V + W;
    /* degenerate, edge-on, or det so small (subnormal) that 1/det overflows: NaN t
     * (|det| >= FLT_MIN by operators: fabs is an out-of-line call on PoCL 3.0) */
    if (!(det >= FLT_MIN || det <= -FLT_MIN)) return false;
    float T = U * (r->sz * Az) + V * (r->sz * Bz) + W * (r->sz * Cz);
    float sgn = det < 0.0f ? -1.0f : 1.0f;      /* back-facing: flip det, T and u, v */
    det = sgn * det;
    T = sgn * T;
    float inv_det = 1.0f / det;
    *u_out = sgn * V * inv_det;   /* Embree: p = (1-u-v) v0 + u v1 + v v2 */
    *v_out = sgn * W * inv_det;
#ifdef HAVE_FP64
    if (t_coarse(r->sz * Az, r->sz * Bz, r->sz * Cz, det, T, tmin, tmax, Ax, Ay, Bx, By, Cx,
                 Cy)) {
        /* T is a weighted sum of the corners' distances along the ray, far larger than
         * t here: float loses (extent / t) 2^-24 of it, so the range and, through the
         * best t, the nearest hit are decided in double, from the same sheared corners
         * (float inputs: their differences and products exact or nearly) */
        double dz = (double)r->sz;
        double az = (double)tri8[tri8_at(k, 0, r->kz)] - oz;
        double bz = (double)tri8[tri8_at(k, 1, r->kz)] - oz;
        double cz = (double)tri8[tri8_at(k, 2, r->kz)] - oz;
        double ax = ((double)tri8[tri8_at(k, 0, r->kx)] - ox) - (double)r->sx * az;
        double ay = ((double)tri8[tri8_at(k, 0, r->ky)] - oy) - (double)r->sy * az;
        double bx = ((double)tri8[tri8_at(k, 1, r->kx)] - ox) - (double)r->sx * bz;
        double by = ((double)tri8[tri8_at(k, 1, r->ky)] - oy) - (double)r->sy * bz;
        double cx = ((double)tri8[tri8_at(k, 2, r->kx)] - ox) - (double)r->sx * cz;
        double cy = ((double)tri8[tri8_at(k, 2, r->ky)] - oy) - (double)r->sy * cz;
        double u = cx * by - cy * bx, v = ax * cy - ay * cx, w = bx * ay - by * ax;
        double dd = u + v + w, tt = (u * az + v * bz + w * cz) * dz;
        if (dd < 0.0) { dd = -dd; tt = -tt; }
        if (!(dd > 0.0 && tt >= (double)tmin * dd && tt < (double)tmax * dd)) return false;
        *t_out = into_range((float)(tt / dd), tmin, tmax);   /* in range in double */
        return *t_out < tmax;
    }
#endif
    /* written so that a NaN T (a tiny direction: sz * Az overflows to +-inf on both
     * sides of the origin) fails too */
    if (!(T >= tmin * det && T < tmax * det)) return false;
    *t_out = T * inv_det;
    return true;
}

#if defined(HAVE_FP64) && !defined(ANY_HIT)
/* The closest hit's t again, in double, from the triangle's plane: Woop's T sums
 * products of the corners' distances from the origin, so a triangle large against its
 * distance (a floor under the origin) loses digits in float (Sponza, random rays: t
 * relative error p99 3.9e-6, max 1.4e-2, where Embree's are 1.7e-7 and 4.0e-4). In
 * double the float inputs' differences and the plane normal are exact or nearly, so t
 * comes out correctly rounded but for extreme cases. Which triangle is hit is still
 * the watertight test's decision, so the result is kept inside [tmin, tmax). */
inline float refine_t(global const float *tri8, float tri_scale, uint k, float3 o, float3 d,
                      float tmin, float tmax, float t)
{
    /* tri8's corners back in mesh units: dividing by a power of two is exact in double */
#ifdef TRI_SCALED
    double is = 1.0 / (double)tri_scale;
#else
    const double is = 1.0;
#endif
    double ax = tri8[tri8_at(k, 0, 0)] * is, ay = tri8[tri8_at(k, 0, 1)] * is;
    double az = tri8[tri8_at(k, 0, 2)] * is;
    double ux = tri8[tri8_at(k, 1, 0)] * is - ax, uy = tri8[tri8_at(k, 1, 1)] * is - ay;
    double uz = tri8[tri8_at(k, 1, 2)] * is - az;
    double vx = tri8[tri8_at(k, 2, 0)] * is - ax, vy = tri8[tri8_at(k, 2, 1)] * is - ay;
    double vz = tri8[tri8_at(k, 2, 2)] * is - az;
    double nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
    double den = nx * (double)d.x + ny * (double)d.y + nz * (double)d.z;
    double num = nx * (ax - (double)o.x) + ny * (ay - (double)o.y) + nz * (az - (double)o.z);
    float tp = (float)(num / den);
    /* the test's own t where double gives no answer (den 0: edge-on in double; inf,
     * NaN) or where the test found the origin exactly on the plane (T = 0: keep 0) */
    if (!(tp > -INFINITY && tp < INFINITY) || t == 0.0f) tp = t;
    /* the watertight test accepted the hit in [tmin, tmax): a t that rounds outside
     * (its own or the plane's) is reported at the range's edge */
    return into_range(tp, tmin, tmax);
}
#endif

/* Both traversals' closest hit t after the loop: refine_t's where it applies (fp64,
 * closest hit), the loop's otherwise. Ray i is reloaded here: kept live through the
 * traversal loop, it cost registers. */
inline float final_t(global const float *tri8, float tri_scale, int best_k, float best,
                     global const float *origins, global const float *directions, uint i,
                     global const float *tmin_arr, global const float *tmax_arr,
                     float tmin_s, float tmax_s)
{
#if defined(HAVE_FP64) && !defined(ANY_HIT)
    if (best_k >= 0)
        return refine_t(tri8, tri_scale, (uint)best_k, load_point(origins, i).xyz,
                        load_point(directions, i).xyz, tmin_arr ? tmin_arr[i] : tmin_s,
                        tmax_arr ? tmax_arr[i] : tmax_s, best);
#endif
    return best;
}

/* Ray i's result as both traversals return it, in four planes of n_rays values each
 * (t, prim as int bits, u, v), so the host reads all results with one command and hands
 * the planes out as they are (interleaved per ray, splitting them cost the host ~0.6 ms
 * per 262k rays). A miss is (inf, -1, 0, 0); any hit (ANY_HIT) stores 1 or 0 as prim; a
 * stack overflow stores prim = -2 rather than lose hits silently, a ray with NaN or Inf
 * (ray_not_finite; not traced) prim = -3, for the host's error. + 0.0f: a hit exactly
 * at the origin reports t = +0, never -0. */
inline void store_result(global float *out, global uint *out_steps, uint i, uint n_rays,
                         int best_k, float best, global const uint *prim_ids, bool overflow,
                         bool bad_ray, float bu, float bv, uint steps_nodes, uint steps_tris)
{
#ifdef ANY_HIT
    int prim = best_k >= 0 ? 1 : 0;
#else
    int prim = best_k >= 0 ? (int)prim_ids[best_k] : -1;
#endif
#ifndef WANT_UV
    bu = 0.0f;
    bv = 0.0f;
#endif
    out[i] = best_k >= 0 ? best + 0.0f : INFINITY;
    out[(size_t)n_rays + i] = as_float(bad_ray ? -3 : (overflow ? -2 : prim));
    out[2 * (size_t)n_rays + i] = bu;
    out[3 * (size_t)n_rays + i] = bv;
#ifdef COUNT_STEPS
    out_steps[2 * i] = steps_nodes;
    out_steps[2 * i + 1] = steps_tris;
#endif
}

#endif
