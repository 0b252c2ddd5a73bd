/* Wide BVH traversal of ray packets (bvhcl.wide, packets=True): each work-item traces 8
 * consecutive rays, one per float8 lane, where traverse_wide.cl traces one ray and puts
 * a node's children in the lanes. A node visit tests its WIDTH children one at a time
 * against the packet's rays; a leaf tests its triangles one at a time against them. On
 * coherent rays (a camera's in raster order, the shadow rays of its hits) the rays of
 * a packet enter mostly the same nodes, so a node's fetch, its stack entry and its
 * branches are paid once for 8 rays, and partly filled nodes and leaves leave no lanes
 * idle.
 *
 * A packet runs as one only when its rays agree in direction signs and in the axis
 * permutation of the watertight test ("uniform"): then the near planes and triangle
 * corners are picked by scalar index, and every lane's arithmetic is the single-ray
 * traversal's (box_hit's slab test; tri_hit's triangle test, lane by lane; a leaf's
 * triangles 8 to a block, each block tested against the best hit from before it and
 * giving its nearest triangle, ties to the lowest index, as leaf_hit; lanes on an
 * edge in float decided by tri_hit itself). Otherwise (incoherent rays: random
 * directions almost never agree) each ray goes alone through wide_walk.h from the root,
 * and so does any ray from a node that at most SOLO_MAX of the packet's rays enter. So
 * hits are traverse_wide.cl's up to ties between triangles at equal t in different
 * leaves, which a packet may reach in another order. Closest hit visits children near
 * to far by the nearest distance at which one of the packet's rays enters them.
 * Options: WIDTH, ANY_HIT, WANT_UV, COUNT_STEPS (per ray: the node visits and triangle
 * tests it took part in), STACK_SIZE (as wide_walk.h), SOLO_MAX. Results: ray.h's
 * store_result. */
#pragma OPENCL FP_CONTRACT OFF  /* watertightness: no fused multiply-adds */
#include "bvh.h"
#include "ray.h"
#include "leaf8.h"
#include "wide_walk.h"

#ifndef SOLO_MAX
#define SOLO_MAX 2      /* a node entered by at most this many rays: they go on alone */
#endif
#define NODE_ROWS 8     /* lo_x lo_y lo_z hi_x hi_y hi_z child count, WIDTH values each */
#define LANES8 ((int8)(0, 1, 2, 3, 4, 5, 6, 7))

/* lane mask (0 / -1) of an 8-bit lane set */
inline int8 lanes_of(uint bits)
{
    return -(((int8)((int)bits) >> LANES8) & (int8)(1));
}

/* component k (0, 1, 2) per lane */
inline float8 comp8(int8 k, float8 x, float8 y, float8 z)
{
    return k == (int8)(0) ? x : (k == (int8)(1) ? y : z);
}

/* The packet's rays lane by lane, with ray_setup's values (ray.h Ray, one per lane). */
typedef struct {
    float8 ox, oy, oz, ix, iy, iz;      /* box tests */
    int8 nx, ny, nz;                    /* direction component < 0 (mask) */
    int8 kx, ky, kz;                    /* watertight test's axis permutation */
    float8 sx, sy, sz;                  /* shear constants */
    float8 tox, toy, toz;               /* triangle-test origin, permuted (kx, ky, kz) */
    /* a uniform packet's shared signs and permutation, as scalar indices */
    uint px, py, pz;                    /* near plane rows: 0 / 1 / 2 (lo) or 3 / 4 / 5 (hi) */
    uint ukx, uky, ukz;
} Packet;

/* lane j's Ray, as ray_setup makes it for that ray */
inline Ray lane_ray(const Packet *pk, uint j, float tri_scale)
{
    Ray r;
    r.org = (float3)(((const float *)&pk->ox)[j], ((const float *)&pk->oy)[j],
                     ((const float *)&pk->oz)[j]);
    r.inv = (float3)(((const float *)&pk->ix)[j], ((const float *)&pk->iy)[j],
                     ((const float *)&pk->iz)[j]);
#ifdef TRI_SCALED
    r.torg = r.org * tri_scale;
#endif
    r.neg = (int3)(((const int *)&pk->nx)[j], ((const int *)&pk->ny)[j],
                   ((const int *)&pk->nz)[j]);
    r.kx = ((const int *)&pk->kx)[j];
    r.ky = ((const int *)&pk->ky)[j];
    r.kz = ((const int *)&pk->kz)[j];
    r.sx = ((const float *)&pk->sx)[j];
    r.sy = ((const float *)&pk->sy)[j];
    r.sz = ((const float *)&pk->sz)[j];
    return r;
}

/* A packet's per-lane state: the hit so far, rays still searching (any hit: until their
 * first hit), and the step counters. */
typedef struct {
    float8 tmin, best, bu, bv;
    int8 best_k, live, n_nodes, n_tris;
    bool overflow;
} Lanes;

/* One leaf's triangles against the rays in `mask` of a uniform packet, leaf_hit's rules
 * per lane (see the top). */
ALWAYS_INLINE void leaf_packet(global const float8 *tri8, uint first, uint count,
                               const Packet *pk, int8 mask, Lanes *s, float tri_scale)
{
    const float8 zero = (float8)(0.0f);
    const uint kx = 8 * pk->ukx, ky = 8 * pk->uky, kz = 8 * pk->ukz;
    uint end = first + count;
    for (uint b = first >> 3; 8 * b < end; ++b) {
        global const float *q = (global const float *)(tri8 + (size_t)b * TRI8_ROWS);
        uint k0 = 8 * b > first ? 8 * b : first, k1 = 8 * b + 8 < end ? 8 * b + 8 : end;
        float8 block_best = s->best;
        float8 m = (float8)(INFINITY), mu = zero, mv = zero;   /* the block's nearest */
        int8 mk = (int8)(-1);
        uint edge_bits[8], coarse_bits[8], any_edge = 0;
        mask &= s->live;
        for (uint k = k0; k < k1; ++k) {
            uint l = k & 7u;
            float8 Az = (float8)(q[kz + l]) - pk->toz;
            float8 Bz = (float8)(q[24 + kz + l]) - pk->toz;
            float8 Cz = (float8)(q[48 + kz + l]) - pk->toz;
            float8 Ax = ((float8)(q[kx + l]) - pk->tox) - pk->sx * Az;
            float8 Ay = ((float8)(q[ky + l]) - pk->toy) - pk->sy * Az;
            float8 Bx = ((float8)(q[24 + kx + l]) - pk->tox) - pk->sx * Bz;
            float8 By = ((float8)(q[24 + ky + l]) - pk->toy) - pk->sy * Bz;
            float8 Cx = ((float8)(q[48 + kx + l]) - pk->tox) - pk->sx * Cz;
            float8 Cy = ((float8)(q[48 + ky + l]) - pk->toy) - pk->sy * Cz;
            float8 U = Cx * By - Cy * Bx;
            float8 V = Ax * Cy - Ay * Cx;
            float8 W = Bx * Ay - By * Ax;
            int8 in = mask;
#ifdef HAVE_FP64
            int8 edge = in & ((U == zero) | (V == zero) | (W == zero));
            edge_bits[k - k0] = MASK8(edge);
            any_edge |= edge_bits[k - k0];
            in &= ~edge;
#endif
            s->n_tris -= in;         /* edge lanes count in tri_hit's loop below */
            int8 ok = in & ~(((U < zero) | (V < zero) | (W < zero)) &
                             ((U > zero) | (V > zero) | (W > zero)));
            float8 det = U + V + W;
            ok &= (det >= (float8)(FLT_MIN)) | (det <= (float8)(-FLT_MIN));
            float8 za = pk->sz * Az, zb = pk->sz * Bz, zc = pk->sz * Cz;
            float8 T = U * za + V * zb + W * zc;
            int8 flip = det < zero;
            det = flip ? -det : det;
            T = flip ? -T : T;
#ifdef HAVE_FP64
            /* too coarse a T (ray.h t_coarse): tri_hit decides in double, as on edges */
            int8 coarse = t_coarse8(ok, za, zb, zc, det, T, s->tmin, block_best, Ax, Ay, Bx,
                                    By, Cx, Cy);
            ok &= ~coarse;
            coarse_bits[k - k0] = MASK8(coarse);
            any_edge |= coarse_bits[k - k0];
#endif
            ok &= (T >= s->tmin * det) & (T < block_best * det);          /* NaN T fails */
            if (!MASK8(ok)) continue;
            float8 inv_det = (float8)(1.0f) / det;
            float8 t = T * inv_det;
            /* the first accepted, then only nearer ones: leaf_hit's nearest, lowest
             * index on ties, a t that rounds to inf included */
            int8 take = ok & ((t < m) | (mk < (int8)(0)));
            float8 sgn = flip ? (float8)(-1.0f) : (float8)(1.0f);    /* det's sign */
            m = take ? t : m;
            mk = take ? (int8)((int)k) : mk;
            mu = take ? sgn * V * inv_det : mu;
            mv = take ? sgn * W * inv_det : mv;
        }
        int8 got = mk >= (int8)(0);
        s->best = got ? m : s->best;
        s->best_k = got ? mk : s->best_k;
        s->bu = got ? mu : s->bu;
        s->bv = got ? mv : s->bv;
#ifdef ANY_HIT
        s->live &= ~got;
        mask &= ~got;
#endif
#ifdef HAVE_FP64
        for (uint k = k0; any_edge && k < k1; ++k) {
            uint counted = edge_bits[k - k0];
            uint eb = (counted | coarse_bits[k - k0]) & MASK8(mask);
            while (eb) {
                uint j = lowest_bit8(eb);
                eb &= eb - 1u;
                Ray r = lane_ray(pk, j, tri_scale);
                float t, u, v;
                ((int *)&s->n_tris)[j] += (counted >> j) & 1u;   /* coarse: counted above */
                if (tri_hit((global const float *)tri8, k, &r, ((float *)&s->tmin)[j],
                            ((float *)&s->best)[j], &t, &u, &v)) {
                    ((float *)&s->best)[j] = t; ((int *)&s->best_k)[j] = (int)k;
                    ((float *)&s->bu)[j] = u; ((float *)&s->bv)[j] = v;
#ifdef ANY_HIT
                    ((int *)&s->live)[j] = 0;
                    ((int *)&mask)[j] = 0;
#endif
                }
            }
        }
#endif
        if (!MASK8(mask)) return;
    }
}

/* The rays of lane set `lanes`, each alone (wide_walk.h) from `node` with its hit so
 * far. */
ALWAYS_INLINE void walk_solo(uint lanes, global const float *wnodes, global const float8 *tri8,
                             uint node, const Packet *pk, Lanes *s, float tri_scale)
{
    while (lanes) {
        uint j = lowest_bit8(lanes);
        lanes &= lanes - 1u;
        Ray r = lane_ray(pk, j, tri_scale);
        float b = ((float *)&s->best)[j], u = ((float *)&s->bu)[j], v = ((float *)&s->bv)[j];
        int k = ((int *)&s->best_k)[j];
        uint sn = 0, st = 0;
        bool of = false;
        wide_walk((global const floatW *)wnodes, tri8, node, &r, ((float *)&s->tmin)[j], &b, &k,
                  &u, &v, &sn, &st, &of);
        ((float *)&s->best)[j] = b; ((int *)&s->best_k)[j] = k;
        ((float *)&s->bu)[j] = u; ((float *)&s->bv)[j] = v;
        ((int *)&s->n_nodes)[j] += (int)sn; ((int *)&s->n_tris)[j] += (int)st;
        s->overflow |= of;
#ifdef ANY_HIT
        if (k >= 0) ((int *)&s->live)[j] = 0;
#endif
    }
}

/* A uniform packet from the root. Each node is visited by the rays that entered it
 * (`lanes`); a node that at most SOLO_MAX of them enter is left to them alone, where
 * the packet's tests would mostly run idle (triangles small against the rays' spacing,
 * where a packet's rays part early). */
ALWAYS_INLINE void walk_packet(global const float *wnodes, global const float8 *tri8,
                               const Packet *pk, Lanes *s, float tri_scale)
{
    uint stack_node[STACK_SIZE];
    float stack_t[STACK_SIZE];
    uint stack_lanes[STACK_SIZE];
    uint sp = 0;
    uint node = 0;
    uint lanes = MASK8(s->live);
    for (;;) {
        global const float *p = wnodes + (size_t)node * (NODE_ROWS * WIDTH);
        global const uint *pc = (global const uint *)(p + 6 * WIDTH);
        int8 lm = lanes_of(lanes);
        float dist[WIDTH];
        int8 hits[WIDTH];
        uint inner_bits = 0, leaf_bits = 0;
        for (uint c = 0; c < WIDTH; ++c) {
            if (pc[c] == INVALID_INDEX) continue;
            /* box_hit per lane, the near plane of an axis lo or, for a negative
             * direction component, hi */
            float8 nx = (float8)(p[pk->px * WIDTH + c]), fx = (float8)(p[(3 - pk->px) * WIDTH + c]);
            float8 ny = (float8)(p[pk->py * WIDTH + c]), fy = (float8)(p[(5 - pk->py) * WIDTH + c]);
            float8 nz = (float8)(p[pk->pz * WIDTH + c]), fz = (float8)(p[(7 - pk->pz) * WIDTH + c]);
            float8 tn = OP_MAX((nx - pk->ox) * pk->ix, s->tmin);
            tn = OP_MAX((ny - pk->oy) * pk->iy, tn);
            tn = OP_MAX((nz - pk->oz) * pk->iz, tn);
            float8 tf = OP_MIN((fx - pk->ox) * pk->ix, (float8)(INFINITY));
            tf = OP_MIN((fy - pk->oy) * pk->iy, tf);
            tf = OP_MIN((fz - pk->oz) * pk->iz, tf);
            tf = OP_MIN(ROBUST_WIDEN(tf, float8), s->best);
            int8 h = (tn <= tf) & lm;
            if (!MASK8(h)) continue;
            hits[c] = h;
            dist[c] = hmin8(h ? tn : (float8)(INFINITY));
            if (pc[WIDTH + c]) leaf_bits |= 1u << c; else inner_bits |= 1u << c;
        }
        s->n_nodes -= lm;
#ifdef ANY_HIT
        while (leaf_bits) {
            uint c = lowest_bit8(leaf_bits);
            leaf_bits &= leaf_bits - 1u;
            leaf_packet(tri8, pc[c], pc[WIDTH + c], pk, hits[c], s, tri_scale);
        }
        if (!MASK8(s->live)) return;
        if (sp + bit_count8(inner_bits) > STACK_SIZE) { s->overflow = true; return; }
        while (inner_bits) {
            uint c = lowest_bit8(inner_bits);
            inner_bits &= inner_bits - 1u;
            stack_node[sp] = pc[c];
            stack_t[sp] = -INFINITY;
            stack_lanes[sp] = MASK8(hits[c]);
            sp++;
        }
#else
        /* leaves nearest first, each while it starts before one of its rays' best hits */
        while (leaf_bits) {
            uint j = lowest_bit8(leaf_bits);
            float dj = dist[j];
            for (uint c = j + 1; c < WIDTH; ++c)
                if ((leaf_bits & (1u << c)) && dist[c] < dj) { dj = dist[c]; j = c; }
            leaf_bits &= ~(1u << j);
            if (dj > hmax8(hits[j] ? s->best : (float8)(-INFINITY))) continue;
            leaf_packet(tri8, pc[j], pc[WIDTH + j], pk, hits[j], s, tri_scale);
        }
        /* inner children on the stack farthest first: the nearest is popped next */
        uint n_in = bit_count8(inner_bits);
        if (sp + n_in > STACK_SIZE) { s->overflow = true; return; }
        while (inner_bits) {
            uint j = lowest_bit8(inner_bits);
            float dj = dist[j];
            for (uint c = j + 1; c < WIDTH; ++c)
                if ((inner_bits & (1u << c)) && dist[c] >= dj) { dj = dist[c]; j = c; }
            inner_bits &= ~(1u << j);
            stack_node[sp] = pc[j];
            stack_t[sp] = dj;
            stack_lanes[sp] = MASK8(hits[j]);
            sp++;
        }
#endif
        /* pop the nearest node that one of its rays may still enter */
        for (;;) {
            if (sp == 0) return;
            sp--;
            uint ln = stack_lanes[sp] & MASK8(s->live);
            if (!ln || stack_t[sp] > hmax8(lanes_of(ln) ? s->best : (float8)(-INFINITY)))
                continue;
            if (bit_count8(ln) <= SOLO_MAX) {
                walk_solo(ln, wnodes, tri8, stack_node[sp], pk, s, tri_scale);
                continue;
            }
            node = stack_node[sp];
            lanes = ln;
            break;
        }
    }
}

/* x, y, z of 8 consecutive points (3 floats each) from p */
inline void load_points8(global const float *p, float8 *x, float8 *y, float8 *z)
{
    float8 a = (float8)(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7]);
    float8 b = (float8)(p[8], p[9], p[10], p[11], p[12], p[13], p[14], p[15]);
    float8 c = (float8)(p[16], p[17], p[18], p[19], p[20], p[21], p[22], p[23]);
    *x = (float8)(a.s0, a.s3, a.s6, b.s1, b.s4, b.s7, c.s2, c.s5);
    *y = (float8)(a.s1, a.s4, a.s7, b.s2, b.s5, c.s0, c.s3, c.s6);
    *z = (float8)(a.s2, a.s5, b.s0, b.s3, b.s6, c.s1, c.s4, c.s7);
}

/* 8 rays' values of an optional per-ray array a (else the scalar s) */
inline float8 load_lanes(global const float *a, float s, uint r0, uint n)
{
    if (!a) return (float8)(s);
    if (r0 + 8 <= n)
        return (float8)(a[r0], a[r0 + 1], a[r0 + 2], a[r0 + 3], a[r0 + 4], a[r0 + 5],
                        a[r0 + 6], a[r0 + 7]);
    float8 v;
    for (uint j = 0; j < 8; ++j) ((float *)&v)[j] = a[r0 + j < n ? r0 + j : r0];
    return v;
}

/* Work-item g traces rays 8g .. 8g + 7 (launched over ceil(n_rays / 8) work-items). */
kernel void trace_packet(global const float *wnodes, uint n_nodes, global const float8 *tri8,
                         float tri_scale, global const uint *prim_ids,
                         global const float *origins, global const float *directions,
                         uint n_rays, global const float *tmin_arr,
                         global const float *tmax_arr, float tmin_s, float tmax_s,
                         global float *out, global uint *out_steps)
{
    uint r0 = get_global_id(0) * 8u;
    if (r0 >= n_rays) return;
    /* lane j: ray r0 + j (the last packet's missing rays repeat ray r0, not traced) */
    float8 ox, oy, oz, dx, dy, dz;
    if (r0 + 8 <= n_rays) {
        load_points8(origins + 3 * (size_t)r0, &ox, &oy, &oz);
        load_points8(directions + 3 * (size_t)r0, &dx, &dy, &dz);
    } else {
        for (uint j = 0; j < 8; ++j) {
            uint i = r0 + j < n_rays ? r0 + j : r0;
            float3 o = load_point(origins, i).xyz, d = load_point(directions, i).xyz;
            ((float *)&ox)[j] = o.x; ((float *)&oy)[j] = o.y; ((float *)&oz)[j] = o.z;
            ((float *)&dx)[j] = d.x; ((float *)&dy)[j] = d.y; ((float *)&dz)[j] = d.z;
        }
    }
    const float8 zero = (float8)(0.0f);
    /* ray_not_finite and ray_dir_zero, per lane */
    int8 bad = ((ox - ox) != zero) | ((oy - oy) != zero) | ((oz - oz) != zero) |
               ((dx - dx) != zero) | ((dy - dy) != zero) | ((dz - dz) != zero);
    int8 dir_zero = ((as_int8(dx) | as_int8(dy) | as_int8(dz)) & (int8)(0x7F800000)) ==
                    (int8)(0);
    Lanes s;
    s.live = (LANES8 < (int8)((int)(n_rays - r0))) & ~bad & ~dir_zero &
             (int8)(n_nodes > 0 ? -1 : 0);
    /* ray_setup, lane by lane */
    Packet pk;
    dx = dx + zero; dy = dy + zero; dz = dz + zero;      /* -0 -> +0: inv = +inf */
    pk.ox = ox; pk.oy = oy; pk.oz = oz;
    pk.ix = (float8)(1.0f) / dx; pk.iy = (float8)(1.0f) / dy; pk.iz = (float8)(1.0f) / dz;
    pk.nx = dx < zero; pk.ny = dy < zero; pk.nz = dz < zero;
    float8 ax = pk.nx ? -dx : dx, ay = pk.ny ? -dy : dy, az = pk.nz ? -dz : dz;
    int8 kz0 = (ax >= ay) & (ax >= az), kz1 = ~kz0 & (ay >= az);
    pk.kz = kz0 ? (int8)(0) : (kz1 ? (int8)(1) : (int8)(2));
    pk.kx = pk.kz == (int8)(2) ? (int8)(0) : pk.kz + (int8)(1);
    pk.ky = pk.kx == (int8)(2) ? (int8)(0) : pk.kx + (int8)(1);
    float8 dzk = comp8(pk.kz, dx, dy, dz);
    int8 swap = dzk < zero;
    int8 kx = pk.kx;
    pk.kx = swap ? pk.ky : pk.kx;
    pk.ky = swap ? kx : pk.ky;
    pk.sx = comp8(pk.kx, dx, dy, dz) / dzk;
    pk.sy = comp8(pk.ky, dx, dy, dz) / dzk;
#ifdef TRI_SCALED
    pk.sz = ((float8)(1.0f) / dzk) * (float8)(1.0f / tri_scale);
    float8 tx = ox * (float8)(tri_scale), ty = oy * (float8)(tri_scale);
    float8 tz = oz * (float8)(tri_scale);
#else
    pk.sz = (float8)(1.0f) / dzk;
    float8 tx = ox, ty = oy, tz = oz;
#endif
    pk.tox = comp8(pk.kx, tx, ty, tz);
    pk.toy = comp8(pk.ky, tx, ty, tz);
    pk.toz = comp8(pk.kz, tx, ty, tz);
    s.tmin = load_lanes(tmin_arr, tmin_s, r0, n_rays);
    /* a lane without a ray keeps best = -inf: no box or triangle test accepts it */
    s.best = s.live ? load_lanes(tmax_arr, tmax_s, r0, n_rays) : (float8)(-INFINITY);
    s.best_k = (int8)(-1);
    s.bu = zero; s.bv = zero;
    s.n_nodes = (int8)(0); s.n_tris = (int8)(0);
    s.overflow = false;
    uint live = MASK8(s.live);
    if (live) {
        /* uniform: every live lane has the first live lane's signs and permutation */
        uint j0 = lowest_bit8(live);
        int8 same = ~s.live |
            ((pk.nx == (int8)(((int *)&pk.nx)[j0])) & (pk.ny == (int8)(((int *)&pk.ny)[j0])) &
             (pk.nz == (int8)(((int *)&pk.nz)[j0])) & (pk.kx == (int8)(((int *)&pk.kx)[j0])) &
             (pk.ky == (int8)(((int *)&pk.ky)[j0])));
        pk.px = ((int *)&pk.nx)[j0] ? 3u : 0u;
        pk.py = ((int *)&pk.ny)[j0] ? 4u : 1u;
        pk.pz = ((int *)&pk.nz)[j0] ? 5u : 2u;
        pk.ukx = (uint)((int *)&pk.kx)[j0];
        pk.uky = (uint)((int *)&pk.ky)[j0];
        pk.ukz = (uint)((int *)&pk.kz)[j0];
        if (MASK8(same) == 0xFFu && bit_count8(live) > SOLO_MAX)
            walk_packet(wnodes, tri8, &pk, &s, tri_scale);
        else
            walk_solo(live, wnodes, tri8, 0u, &pk, &s, tri_scale);
    }
    for (uint j = 0; j < 8 && r0 + j < n_rays; ++j) {
        uint i = r0 + j;
        int k = ((int *)&s.best_k)[j];
        float t = final_t((global const float *)tri8, tri_scale, k, ((float *)&s.best)[j],
                          origins, directions, i, tmin_arr, tmax_arr, tmin_s, tmax_s);
        store_result(out, out_steps, i, n_rays, k, t, prim_ids, s.overflow,
                     ((int *)&bad)[j] != 0, ((float *)&s.bu)[j], ((float *)&s.bv)[j],
                     (uint)((int *)&s.n_nodes)[j], (uint)((int *)&s.n_tris)[j]);
    }
}
