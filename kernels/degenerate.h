/* Zero-area triangles as bvhcl.Mesh.degenerate_mask decides them, on the device: where
 * triangles are gathered for traversal (geometry.cl gather_triangles, refit.cl
 * gather_slot) and counted (analysis.cl). Its own header so that only these files
 * enable doubles. Include after bvh.h. */
#ifndef BVHCL_DEGENERATE_H
#define BVHCL_DEGENERATE_H

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define DEGENERATE_FP64 1
/* (q - p) x (r - p) in double, by the host's operations (numpy in float64 from the
 * float32 corners, no fused multiply-adds): exactly zero where the host's test says so
 * (cross_is_zero), and geometry.cl's lost-face rule. */
inline double3 cross_double(float4 p, float4 q, float4 r)
{
#pragma OPENCL FP_CONTRACT OFF
    double ux = (double)q.x - (double)p.x, uy = (double)q.y - (double)p.y;
    double uz = (double)q.z - (double)p.z, vx = (double)r.x - (double)p.x;
    double vy = (double)r.y - (double)p.y, vz = (double)r.z - (double)p.z;
    return (double3)(uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx);
}

inline bool cross_is_zero(float4 p, float4 q, float4 r)
{
    double3 c = cross_double(p, q, r);
    return c.x == 0.0 && c.y == 0.0 && c.z == 0.0;
}
#else
/* without doubles an estimate (products of small edges can round to zero): it only
 * counts (analysis.cl), traced_corners then leaves triangles as they are */
inline bool cross_is_zero(float4 p, float4 q, float4 r)
{
#pragma OPENCL FP_CONTRACT OFF
    float4 u = q - p, v = r - p;
    return u.y * v.z - u.z * v.y == 0.0f && u.z * v.x - u.x * v.z == 0.0f &&
           u.x * v.y - u.y * v.x == 0.0f;
}
#endif

/* Zero area: the edges' cross product vanishes from each corner in turn (from one
 * corner alone, rounding can lose a coordinate far smaller than the others). Repeated
 * corners are zero area too. */
inline bool zero_area(float4 a, float4 b, float4 c)
{
    return cross_is_zero(a, b, c) && cross_is_zero(b, c, a) && cross_is_zero(c, a, b);
}

/* The corners a traversal reads for a triangle: a zero-area one collapsed to its first
 * corner, where the watertight test's U, V and W are exactly 0 for every ray, so it is
 * never hit (as given, collinear corners can round to a sliver after the ray's shear
 * and be hit). Boxes keep the corners as given. Devices without doubles keep every
 * triangle as it is: their float estimate would also collapse tiny valid triangles. */
inline void traced_corners(float4 *a, float4 *b, float4 *c)
{
#ifdef DEGENERATE_FP64
    if (zero_area(*a, *b, *c)) *b = *c = *a;
#endif
}

#endif
