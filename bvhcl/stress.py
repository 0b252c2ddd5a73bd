"""Numerical stress: adversarial scenes and ray sets, the watertightness and precision
checks, and the table behind ``python -m bvhcl stress`` (:func:`main`).

Scenes are functions returning a :class:`~bvhcl.Mesh`; each takes a size argument so the
tests can use small versions of the scenes the CLI runs in full. Ray sets return
``(origins, directions)`` (float32) or ``(origins, directions, tmin, tmax)``.

Checks, per scene x builder x layout (binary, and wide4 / wide8 where bvhcl has wide BVHs):

- ``valid``: ``validate()`` passes.
- ``mismatch``: rays whose closest hit disagrees with Embree (same primitive, or the same
  t within 1e-5 when two faces tie), over camera, random/inward, axis-parallel, grazing,
  long and on-surface rays. Each disagreement is then settled by a float64 brute-force
  re-trace of that ray: ``bvhcl_wrong`` counts the ones where bvhcl is the odd one out.
- ``wt_miss``: closed scenes only; rays from interior points aimed exactly at vertices and
  at points on edges, which must all hit. Embree's misses on the same rays are counted too.
- ``ulp``: |t - t64| in float32 ulps of t64, where t64 is the float64 re-intersection of
  the same ray with the same primitive (median / max over all hits).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import rays as _rays
from . import scenes
from .mesh import Mesh

# --------------------------------------------------------------------------------------
# scenes


def offset_sphere(offset: float = 1e6, subdivisions: int = 3) -> Mesh:
    """Closed icosphere far from the origin. Its radius grows with the offset (1e-4 of it,
    at least 1) so that float32 still resolves it: at 1e7 the vertex spacing is 1.0."""
    radius = max(1.0, 1e-4 * offset)
    s = scenes.icosphere(subdivisions, radius)
    return Mesh(s.vertices.astype(np.float64) + offset, s.faces)


def scaled_sphere(scale: float = 1e-6, subdivisions: int = 3) -> Mesh:
    """Closed icosphere of radius `scale` at the origin (tiny and huge scales; beyond
    1e+-10 the unit sphere scaled in float64, as trimesh's float32 normalisation fails)."""
    if 1e-10 < scale < 1e10:
        return scenes.icosphere(subdivisions, scale)
    unit = scenes.icosphere(subdivisions)
    return Mesh(unit.vertices.astype(np.float64) * scale, unit.faces)


def mixed_sizes(n: int = 4000, seed: int = 0) -> Mesh:
    """Triangles whose areas span 1e8: edge lengths log-uniform in [1e-4, 1] in the unit
    cube, so a few big triangles overlap thousands of tiny ones."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (n, 1, 3))
    size = 10.0 ** rng.uniform(-4, 0, (n, 1, 1))
    return Mesh.from_triangles(a + size * rng.normal(size=(n, 3, 3)))


def degenerate_mix(subdivisions: int = 3, seed: int = 0) -> Mesh:
    """A closed icosphere with as many bad faces interleaved: zero area (collinear
    corners, on and off the surface), repeated indices (a, a, b) and (a, a, a)."""
    rng = np.random.default_rng(seed)
    s = scenes.icosphere(subdivisions)
    f = s.faces.astype(np.int64)
    nv, nf = len(s.vertices), len(f)
    a, b = f[:, 0], f[:, 1]
    mid = 0.5 * (s.vertices[a].astype(np.float64) + s.vertices[b])   # on edge a-b: collinear
    v = np.concatenate([s.vertices, mid])
    collinear = np.stack([a, b, nv + np.arange(nf)], axis=1)
    kinds = rng.integers(0, 3, nf)
    rep = np.where(kinds[:, None] == 0, np.stack([a, a, b], 1),
                   np.where(kinds[:, None] == 1, np.stack([a, a, a], 1), collinear))
    faces = np.empty((2 * nf, 3), np.int64)
    faces[0::2], faces[1::2] = f, rep     # good and bad faces side by side
    return Mesh(v, faces)


def identical_tris(n: int = 100_000) -> Mesh:
    """n copies of one triangle: identical boxes, centroids and Morton codes."""
    return scenes.identical(n)


def flat(n: int = 64) -> Mesh:
    """A flat scene: every vertex at z = 0.5 (a grid plus overlapping random triangles)."""
    g = scenes.grid(n, n, z=0.5)
    rng = np.random.default_rng(1)
    tri = rng.uniform(0, 1, (n * n // 2, 3, 3))
    tri[..., 2] = 0.5
    t = Mesh.from_triangles(tri)
    return Mesh(np.concatenate([g.vertices, t.vertices]),
                np.concatenate([g.faces, t.faces + len(g.vertices)]))


def slivers(n: int = 2000, aspect: float = 1e6, seed: int = 0) -> Mesh:
    """Long thin triangles, length 1 and width 1 / aspect, in random directions."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (n, 3))
    along = rng.normal(size=(n, 3))
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    side = np.cross(along, rng.normal(size=(n, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    return Mesh.from_triangles(np.stack([a, a + along, a + 0.5 * along + side / aspect], 1))


def coplanar_overlap(n: int = 1000, seed: int = 0) -> Mesh:
    """Overlapping triangles in two planes (z = 0 and x = 0.25): many exact t ties."""
    rng = np.random.default_rng(seed)
    tri = rng.uniform(0, 1, (n, 3, 3))
    tri[: n // 2, :, 2] = 0.0
    tri[n // 2:, :, 0] = 0.25
    return Mesh.from_triangles(tri)


def boxes(k: int = 6) -> Mesh:
    """k^3 closed axis-aligned boxes on a lattice (faces axis-aligned, edges shared)."""
    import trimesh
    parts = []
    for i in range(k):
        for j in range(k):
            for m in range(k):
                parts.append(trimesh.creation.box(extents=(0.5, 0.5, 0.5)).apply_translation((i, j, m)))
    return Mesh.from_trimesh(trimesh.util.concatenate(parts))


def big_floor(extent: float = 1e3, subdivisions: int = 3) -> Mesh:
    """A unit sphere above a floor of two triangles 2 * extent wide: rays from near the
    floor hit it at a t far below its corners' distances, where the watertight test's
    float32 t loses digits (kernels/ray.h refine_t)."""
    e = float(extent)
    floor = np.array([[[-e, -e, 0], [e, -e, 0], [e, e, 0]], [[-e, -e, 0], [e, e, 0], [-e, e, 0]]])
    s = scenes.icosphere(subdivisions)
    ball = s.vertices.astype(np.float64)[s.faces] + np.array([0.0, 0.0, 1.5])
    return Mesh.from_triangles(np.concatenate([floor, ball]))


def soup(n: int = 5000, seed: int = 0) -> Mesh:
    """Random triangle soup (bvhcl.scenes.random_soup)."""
    return scenes.random_soup(n, seed=seed, size=0.08)


def hull(name: str = "stanford_bunny") -> Mesh | None:
    """Convex hull of a real mesh (closed, irregular triangles); None without the mesh."""
    path = _real_mesh(name)
    if path is None:
        return None
    from scipy.spatial import ConvexHull
    v = Mesh.load(path).vertices.astype(np.float64)
    h = ConvexHull(v)
    return _orient_outward(Mesh(v, h.simplices))


def real(name: str) -> Mesh | None:
    path = _real_mesh(name)
    return Mesh.load(path) if path is not None else None


def _real_mesh(name):
    import os
    import pathlib
    d = pathlib.Path(os.environ.get("BVHCL_MESHES", pathlib.Path(__file__).resolve().parents[2] / "shared" / "meshes"))
    for p in sorted(d.glob(name + ".*")):
        if p.suffix in (".ply", ".obj", ".stl"):
            return p
    return None


def _orient_outward(mesh: Mesh) -> Mesh:
    """Convex mesh: flip faces whose normal points towards the centroid."""
    tri = mesh.triangles().astype(np.float64)
    c = mesh.vertices.astype(np.float64).mean(axis=0)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - c) < 0
    f = mesh.faces.copy()
    f[inward] = f[inward][:, ::-1]
    return Mesh(mesh.vertices, f)


@dataclass
class Case:
    name: str
    make: Callable[[], Mesh | None]
    closed: bool = False        # closed surface: the watertight test applies
    inward: bool = False        # agreement rays start outside (scenes far from the origin)


def cases(small: bool = False) -> list[Case]:
    """The stress scenes; small=True gives test-sized versions (a few thousand faces)."""
    sub = 2 if small else 3
    out = [
        Case("offset_1e3", lambda: offset_sphere(1e3, sub), True, True),
        Case("offset_1e5", lambda: offset_sphere(1e5, sub), True, True),
        Case("offset_1e7", lambda: offset_sphere(1e7, sub), True, True),
        Case("scale_1e-6", lambda: scaled_sphere(1e-6, sub), True),
        Case("scale_1e6", lambda: scaled_sphere(1e6, sub), True),
        # beyond float32's products: the device triangles get a tri_scale (ray.h)
        Case("scale_1e-25", lambda: scaled_sphere(1e-25, sub), True),
        Case("scale_1e25", lambda: scaled_sphere(1e25, sub), True),
        Case("mixed_sizes", lambda: mixed_sizes(1000 if small else 4000)),
        Case("degenerate_mix", lambda: degenerate_mix(sub), True),
        Case("identical", lambda: identical_tris(2000 if small else 10_000)),   # every ray tests them all
        Case("flat", lambda: flat(16 if small else 64)),
        Case("slivers", lambda: slivers(500 if small else 2000)),
        Case("coplanar", lambda: coplanar_overlap(300 if small else 1000)),
        Case("boxes", lambda: boxes(3 if small else 6), True),
        Case("soup", lambda: soup(1000 if small else 5000)),
        Case("big_floor", lambda: big_floor(1e3, sub)),
    ]
    if not small:
        out += [Case("hull_bunny", lambda: hull("stanford_bunny"), True),
                Case("fandisk", lambda: real("fandisk"), True),
                Case("armadillo", lambda: real("armadillo_decimated"), True)]
    return out


# --------------------------------------------------------------------------------------
# ray sets


def _box(mesh: Mesh):
    lo, hi = _rays.bounds(mesh)
    ext = np.maximum(hi - lo, 1e-3 * max((hi - lo).max(), 1e-30))
    return lo, hi, ext


def axis_parallel_rays(mesh: Mesh, n: int = 6000, seed: int = 0):
    """Rays along +-x, +-y, +-z (the other two components exactly 0), from outside the
    box; a third of the origins are snapped onto vertex coordinates, so rays run exactly
    along edges and through vertices of axis-aligned geometry."""
    rng = np.random.default_rng(seed)
    lo, hi, ext = _box(mesh)
    axis = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    o = rng.uniform(lo, hi, (n, 3))
    snap = rng.random(n) < 1 / 3
    if mesh.n_faces:
        v = mesh.vertices[mesh.faces[rng.integers(0, mesh.n_faces, n), rng.integers(0, 3, n)]]
        o[snap] = v[snap]
    rows = np.arange(n)
    o[rows, axis] = np.where(sign > 0, lo[axis] - 0.5 * ext[axis], hi[axis] + 0.5 * ext[axis])
    d = np.zeros((n, 3))
    d[rows, axis] = sign
    return o.astype(np.float32), d.astype(np.float32)


def grazing_rays(mesh: Mesh, n: int = 4000, seed: int = 0):
    """Rays that skim triangles: through a random point of a face, tilted 1e-3..1e-7 rad
    out of its plane (half of them exactly in the plane), starting outside the box."""
    rng = np.random.default_rng(seed)
    lo, hi, ext = _box(mesh)
    tri = mesh.triangles().astype(np.float64)
    k = rng.integers(0, mesh.n_faces, n)
    t = tri[k]
    w = rng.dirichlet((1, 1, 1), n)
    p = np.einsum("ij,ijk->ik", w, t)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    nrm = np.cross(e1, e2)
    tang = np.cross(nrm, rng.normal(size=(n, 3)))
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    tilt = np.where(rng.random(n) < 0.5, 0.0, 10.0 ** rng.uniform(-7, -3, n))
    d = tang + tilt[:, None] * nrm
    ok = np.isfinite(d).all(axis=1) & (np.abs(d).sum(axis=1) > 0)
    d[~ok] = (1.0, 0.0, 0.0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = p - d * 2.0 * np.linalg.norm(ext)
    return o.astype(np.float32), d.astype(np.float32)


def long_rays(mesh: Mesh, n: int = 2000, seed: int = 0, distance: float = 1e5):
    """Rays from `distance` scene diameters away, aimed at random points of the box."""
    rng = np.random.default_rng(seed)
    lo, hi, ext = _box(mesh)
    c = 0.5 * (lo + hi)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = c + distance * np.linalg.norm(ext) * u
    d = rng.uniform(lo, hi, (n, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def surface_rays(mesh: Mesh, n: int = 2000, seed: int = 0):
    """Rays that start on the surface (a random point of a random non-degenerate face)
    and leave in a random direction, with tmin = 1e-4 of the scene size so the start
    face is excluded. Returns (origins, directions, tmin, tmax)."""
    rng = np.random.default_rng(seed)
    good = np.flatnonzero(~mesh.degenerate_mask())
    lo, hi, ext = _box(mesh)
    if len(good) == 0:
        return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), 0.0, np.inf)
    tri = mesh.triangles()[good[rng.integers(0, len(good), n)]].astype(np.float64)
    w = rng.dirichlet((1, 1, 1), n)
    o = np.einsum("ij,ijk->ik", w, tri)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32), float(1e-4 * np.linalg.norm(ext)), np.inf


def winding_number(mesh: Mesh, points) -> np.ndarray:
    """Generalised winding number of each point (float64 solid angles, van Oosterom and
    Strackee): about 1 inside a closed outward-oriented mesh, 0 outside."""
    tri = mesh.triangles().astype(np.float64)
    out = np.zeros(len(points))
    for i, p in enumerate(np.asarray(points, np.float64)):
        a, b, c = tri[:, 0] - p, tri[:, 1] - p, tri[:, 2] - p
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la \
            + np.einsum("ij,ij->i", c, a) * lb
        out[i] = np.arctan2(num, den).sum() / (2 * np.pi)
    return out


def interior_points(mesh: Mesh, k: int = 8, seed: int = 0) -> np.ndarray:
    """Up to k points well inside a closed mesh (|winding number| within 1e-3 of 1),
    found by stepping inwards from face centroids; (0, 3) when none is found."""
    rng = np.random.default_rng(seed)
    lo, hi, ext = _box(mesh)
    c = 0.5 * (lo + hi)
    cand = [c]
    good = np.flatnonzero(~mesh.degenerate_mask())
    tri = mesh.triangles().astype(np.float64)
    diag = np.linalg.norm(ext)
    for f in rng.choice(good, min(len(good), 8 * k), replace=False):
        t = tri[f]
        nrm = np.cross(t[1] - t[0], t[2] - t[0])
        nrm /= np.linalg.norm(nrm)
        for step in (0.02, 0.005):
            cand.append(t.mean(axis=0) - step * diag * nrm)
    cand = np.asarray(cand)
    cand32 = cand.astype(np.float32).astype(np.float64)    # the points the rays will use
    w = winding_number(mesh, cand32)
    inside = cand32[np.abs(np.abs(w) - 1) < 1e-3]
    return inside[:k]


def watertight_rays(mesh: Mesh, n: int = 200_000, seed: int = 0, origins=None):
    """Rays from interior points aimed exactly at vertices (half) and at points on edges
    (half: midpoints and random points along the edge, computed in float64, then
    float32). Every one must hit a closed mesh. Returns (origins, directions)."""
    rng = np.random.default_rng(seed)
    if origins is None:
        origins = interior_points(mesh, seed=seed)
    if len(origins) == 0 or mesh.n_faces == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces
    o = np.asarray(origins, np.float64)[rng.integers(0, len(origins), n)]
    nv = n // 2
    target = np.empty((n, 3))
    target[:nv] = v[f[rng.integers(0, len(f), nv), rng.integers(0, 3, nv)]]
    k = rng.integers(0, len(f), n - nv)
    e = rng.integers(0, 3, n - nv)
    a, b = v[f[k, e]], v[f[k, (e + 1) % 3]]
    s = np.where(rng.random(n - nv) < 0.5, 0.5, rng.random(n - nv))
    target[nv:] = a + s[:, None] * (b - a)
    d = (target - o).astype(np.float32)
    keep = np.abs(d).sum(axis=1) > 0
    return o[keep].astype(np.float32), d[keep]


def tmin_greater_than_tmax(mesh: Mesh, n: int = 500, seed: int = 0):
    """Random rays with tmin > tmax: every one must miss."""
    o, d = _rays.random_rays(mesh, n, seed=seed)
    return o, d, 2.0, 1.0


# --------------------------------------------------------------------------------------
# checks


def reintersect64(mesh: Mesh, origins, directions, prim) -> np.ndarray:
    """float64 t of each ray against its own primitive `prim` (Moeller-Trumbore on the
    float32 inputs promoted to float64); NaN where prim < 0 or the plane is edge-on."""
    prim = np.asarray(prim)
    t64 = np.full(len(prim), np.nan)
    hit = prim >= 0
    if not hit.any():
        return t64
    tri = mesh.triangles()[prim[hit]].astype(np.float64)
    o = np.asarray(origins, np.float32)[hit].astype(np.float64)
    d = np.asarray(directions, np.float32)[hit].astype(np.float64)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    nrm = np.cross(e1, e2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t64[hit] = np.einsum("ij,ij->i", tri[:, 0] - o, nrm) / np.einsum("ij,ij->i", d, nrm)
    return t64


def ulp_errors(t32, t64) -> np.ndarray:
    """|t32 - t64| in units of the float32 spacing at t64 (finite pairs only)."""
    t32 = np.asarray(t32, np.float64)
    ok = np.isfinite(t32) & np.isfinite(t64)
    ref = np.asarray(t64)[ok]
    return np.abs(t32[ok] - ref) / np.spacing(np.abs(ref).astype(np.float32)).astype(np.float64)


EPS32 = 2.0 ** -24


def conditioning(mesh: Mesh, origins, directions, prim):
    """Per ray and primitive, in float64: t64 (plane intersection), margin (signed
    distance of that point inside the triangle, negative outside), and the first-order
    float32 error bounds of a ray/triangle test: tol_edge for the margin (grows as the
    ray turns edge-on) and tol_t for t (grows for slivers: |edge|^2 / projected area)."""
    prim = np.asarray(prim)
    n = len(prim)
    out = {k: np.full(n, np.nan) for k in ("t64", "margin", "tol_edge", "tol_t")}
    hit = prim >= 0
    if not hit.any():
        return out
    tri = mesh.triangles()[prim[hit]].astype(np.float64)
    o = np.asarray(origins, np.float32)[hit].astype(np.float64)
    d = np.asarray(directions, np.float32)[hit].astype(np.float64)
    dn = np.linalg.norm(d, axis=1)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(nrm, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        nh = nrm / area2[:, None]
        denom = np.einsum("ij,ij->i", d, nrm)
        t64 = np.einsum("ij,ij->i", tri[:, 0] - o, nrm) / denom
        p = o + t64[:, None] * d
        margin = np.full(len(o), np.inf)
        lmax = np.zeros(len(o))
        for i in range(3):
            a, b = tri[:, i], tri[:, (i + 1) % 3]
            e = b - a
            le = np.linalg.norm(e, axis=1)
            lmax = np.maximum(lmax, le)
            margin = np.minimum(margin, np.einsum("ij,ij->i", np.cross(e, p - a), nh) / le)
        cos = np.abs(denom) / (area2 * dn)
        scale = np.maximum(np.abs(o).max(axis=1), np.abs(tri).max(axis=(1, 2)))
        scale = scale + np.abs(t64) * dn
        err = 16 * EPS32 * scale
        out["t64"][hit] = t64
        out["margin"][hit] = np.where(area2 > 0, margin, -np.inf)
        out["tol_edge"][hit] = err / np.maximum(cos, 1e-300) + err
        out["tol_t"][hit] = (err * lmax ** 2 / np.maximum(area2 * cos, 1e-300) + err) / dn
    return out


def wrong_rays(mesh: Mesh, origins, directions, tmin, tmax, hits, truth) -> np.ndarray:
    """Rays where `hits` is wrong beyond float32 conditioning, judged against `truth`
    (float64 brute force): a claimed hit must lie on its triangle and at its t within
    the error bounds of `conditioning`; a hit that truth has and `hits` lacks (or a
    closer one) is only excused when truth's triangle is itself borderline."""
    n = len(hits.prim)
    tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    c = conditioning(mesh, origins, directions, hits.prim)
    q = conditioning(mesh, origins, directions, truth.prim)
    with np.errstate(invalid="ignore"):
        claim_ok = ((c["margin"] >= -c["tol_edge"])
                    & (np.abs(hits.t - c["t64"]) <= c["tol_t"] + 1e-5 * np.abs(c["t64"]))
                    & (c["t64"] >= tmin - c["tol_t"]) & (c["t64"] <= tmax + c["tol_t"]))
        q_border = ((q["margin"] <= q["tol_edge"]) | (np.abs(q["t64"] - tmin) <= q["tol_t"])
                    | (np.abs(q["t64"] - tmax) <= q["tol_t"]))
        h_hit, t_hit = hits.prim >= 0, truth.prim >= 0
        not_farther = hits.t <= truth.t + q["tol_t"] + c["tol_t"] + 1e-5 * np.abs(truth.t)
    ok = agree_mask(hits, truth)
    ok |= h_hit & ~np.isfinite(c["t64"])        # ray exactly in the plane: edge-on, either way
    ok |= ~h_hit & t_hit & ~np.isfinite(q["t64"])
    ok |= h_hit & ~t_hit & claim_ok
    ok |= ~h_hit & t_hit & q_border
    ok |= h_hit & t_hit & claim_ok & (not_farther | q_border)
    return ~ok


def settle(mesh: Mesh, origins, directions, tmin, tmax, ours, embree, idx) -> dict:
    """Re-trace the rays `idx` where bvhcl and Embree disagree by float64 brute force
    and judge each answer (wrong_rays)."""
    from .reference import brute_force
    from .traverse import Hits
    if len(idx) == 0:
        return {"bvhcl_wrong": 0, "embree_wrong": 0}
    o, d = np.asarray(origins)[idx], np.asarray(directions)[idx]
    lim = [x if np.ndim(x) == 0 else np.asarray(x)[idx] for x in (tmin, tmax)]
    with np.errstate(invalid="ignore"):
        truth = brute_force(mesh, o, d, lim[0], lim[1],
                            chunk=max(1, 2_000_000 // max(1, mesh.n_faces)))

    def sub(h):
        return Hits(h.t[idx], h.prim[idx], h.u[idx], h.v[idx])
    w_ours = wrong_rays(mesh, o, d, lim[0], lim[1], sub(ours), truth)
    w_emb = wrong_rays(mesh, o, d, lim[0], lim[1], sub(embree), truth)
    return {"bvhcl_wrong": int(w_ours.sum()), "embree_wrong": int(w_emb.sum()),
            "bvhcl_wrong_idx": np.asarray(idx)[w_ours], "embree_wrong_idx": np.asarray(idx)[w_emb]}


def agree_mask(a, b, rtol: float = 1e-5) -> np.ndarray:
    """Per-ray version of reference.compare_hits' agreement rule."""
    both = (a.prim >= 0) & (b.prim >= 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(both, np.abs(a.t.astype(np.float64) - b.t) /
                       np.maximum(np.abs(b.t.astype(np.float64)), 1e-30), 0.0)
    return ((a.prim < 0) & (b.prim < 0)) | (both & ((a.prim == b.prim) | (rel <= rtol)))


def ray_sets(mesh: Mesh, case: Case, n: int, seed: int = 0) -> dict:
    """The agreement ray sets for one scene: name -> (origins, directions, tmin, tmax)."""
    side = max(8, int(math.sqrt(n / 4)))
    make = _rays.inward_rays if case.inward else _rays.random_rays
    out = {
        "camera": (*_rays.camera_rays(mesh, side, side), 0.0, np.inf),
        "random": (*make(mesh, n // 4, seed=seed), 0.0, np.inf),
        "axis": (*axis_parallel_rays(mesh, n // 4, seed=seed), 0.0, np.inf),
        "grazing": (*grazing_rays(mesh, n // 8, seed=seed), 0.0, np.inf),
        "long": (*long_rays(mesh, n // 16, seed=seed), 0.0, np.inf),
    }
    if not case.inward:    # float32 origins far out cannot sit on the surface
        out["surface"] = surface_rays(mesh, n // 16, seed=seed)
    return out


def layouts(bvh):
    """(name, queryable tree) for the binary BVH and every wide layout bvhcl has."""
    import bvhcl
    yield "binary", bvh
    if hasattr(bvhcl, "WideBVH"):
        for w in (4, 8):
            try:
                yield f"wide{w}", bvh.collapse(w)
            except Exception as e:     # reported in the table, not raised
                yield f"wide{w}", e


@dataclass
class Row:
    case: str
    method: str
    layout: str
    faces: int = 0
    built: str = "no"
    valid: str = "-"
    depth: int = 0
    rays: int = 0
    mismatch: int = 0
    bvhcl_wrong: int = 0
    embree_wrong: int = 0
    wt_rays: int = 0
    wt_miss: int = -1
    embree_wt_miss: int = -1
    ulp_median: float = float("nan")
    ulp_max: float = float("nan")
    embree_ulp_max: float = float("nan")
    error: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return (self.built == "yes" and self.valid == "yes" and self.bvhcl_wrong == 0
                and self.wt_miss <= 0)


def _concat(sets):
    o = np.concatenate([s[0] for s in sets])
    d = np.concatenate([s[1] for s in sets])
    lims = []
    for j in (2, 3):
        lims.append(np.concatenate([np.broadcast_to(np.float32(s[j]), len(s[0])) for s in sets]))
    return o, d, lims[0], lims[1]


def run_case(case: Case, methods, n_rays: int = 20_000, wt_rays: int = 200_000, seed: int = 0,
             device=None, log=None) -> list[Row]:
    """Every method and layout on one scene; one Embree reference serves them all."""
    from .bvh import build
    from .reference import EmbreeReference
    mesh = case.make()
    if mesh is None:
        return []
    ref = EmbreeReference(mesh)
    sets = ray_sets(mesh, case, n_rays, seed)
    o, d, tmin, tmax = _concat(list(sets.values()))
    # precision is measured on all but the grazing rays, whose t is ill-conditioned
    conditioned = np.concatenate([np.full(len(v[0]), k != "grazing") for k, v in sets.items()])
    want = ref.intersect(o, d, tmin, tmax)
    emb_prim = np.where(conditioned, want.prim, -1)
    emb_ulp = ulp_errors(want.t, reintersect64(mesh, o, d, emb_prim))
    if case.closed:
        wo, wd = watertight_rays(mesh, wt_rays, seed=seed)
        emb_wt = int((ref.intersect(wo, wd).prim < 0).sum())
    rows = []
    for method in methods:
        t0 = time.perf_counter()
        row = Row(case.name, method, "binary", mesh.n_faces)
        try:
            bvh = build(mesh, method=method, device=device)
        except Exception as e:
            row.error = f"{type(e).__name__}: {e}"
            rows.append(row)
            continue
        for layout, tree in layouts(bvh):
            r = Row(case.name, method, layout, mesh.n_faces)
            rows.append(r)
            if isinstance(tree, Exception):
                r.error = f"{type(tree).__name__}: {tree}"
                continue
            r.built = "yes"
            try:
                tree.validate()
                r.valid = "yes"
            except Exception as e:
                r.valid, r.error = "NO", f"{type(e).__name__}: {e}"
            r.depth = int(getattr(tree, "depth", 0))
            try:
                hits = tree.intersect(o, d, tmin, tmax)
                r.rays = len(o)
                bad = np.flatnonzero(~agree_mask(hits, want))
                r.mismatch = len(bad)
                s = settle(mesh, o, d, tmin, tmax, hits, want, bad)
                r.bvhcl_wrong, r.embree_wrong = s["bvhcl_wrong"], s["embree_wrong"]
                ulp = ulp_errors(hits.t, reintersect64(mesh, o, d, np.where(conditioned, hits.prim, -1)))
                if len(ulp):
                    r.ulp_median, r.ulp_max = float(np.median(ulp)), float(ulp.max())
                r.embree_ulp_max = float(emb_ulp.max()) if len(emb_ulp) else float("nan")
                r.extra["ulp"] = ulp
                if case.closed:
                    r.wt_rays = len(wo)
                    r.wt_miss = int((tree.intersect(wo, wd).prim < 0).sum())
                    r.embree_wt_miss = emb_wt
            except Exception as e:
                r.error = f"{type(e).__name__}: {e}"
                r.valid = "NO" if r.valid == "yes" else r.valid
        if log:
            log(f"  {case.name} {method}: {time.perf_counter() - t0:.1f}s")
    return rows


COLUMNS = ("case", "method", "layout", "faces", "built", "valid", "depth", "rays", "mismatch",
           "bvhcl_wrong", "embree_wrong", "wt_rays", "wt_miss", "embree_wt_miss",
           "ulp_median", "ulp_max", "embree_ulp_max")


def format_table(rows: list[Row]) -> str:
    """A markdown table, one line per case x method x layout."""
    def cell(r, c):
        v = getattr(r, c)
        if c.startswith("wt") or c == "embree_wt_miss":
            return "-" if v < 0 or (c == "wt_rays" and v == 0) else str(v)
        if isinstance(v, float):
            return "-" if math.isnan(v) else (f"{v:.2f}" if v < 100 else f"{v:.3g}")
        return str(v)
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(cell(r, c) for c in COLUMNS) + " |")
        if r.error:
            lines.append(f"|  ↳ error: {r.error[:200]} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m bvhcl stress [--small] [--cases a,b] [--methods m,n] [--rays N]
    [--watertight-rays N] [--seed S] [--device D]``: prints the stress table and the
    watertight / precision summary; exit status 1 if any build is invalid, any ray is
    wrong where Embree is right, or any watertight ray misses."""
    import bvhcl
    p = argparse.ArgumentParser(prog="bvhcl stress", description=main.__doc__)
    p.add_argument("--small", action="store_true", help="test-sized scenes")
    p.add_argument("--cases", default=None, help="comma-separated case names (default all)")
    p.add_argument("--methods", default=None, help="comma-separated builders (default all)")
    from .cli import DEVICE_HELP, device_spec, positive_int
    p.add_argument("--rays", type=positive_int, default=20_000, help="agreement rays per case")
    p.add_argument("--watertight-rays", type=positive_int, default=10_000_000,
                   help="watertight rays in total, split over the closed cases")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", type=device_spec, default=None, help=DEVICE_HELP)
    a = p.parse_args(argv)
    all_cases = cases(small=a.small)
    if a.cases:
        want = a.cases.split(",")
        unknown = set(want) - {c.name for c in all_cases}
        if unknown:
            p.error(f"unknown case(s) {', '.join(sorted(unknown))}; have "
                    + ", ".join(c.name for c in all_cases))
        all_cases = [c for c in all_cases if c.name in want]
    methods = a.methods.split(",") if a.methods else bvhcl.methods()
    unknown = set(methods) - set(bvhcl.methods())
    if unknown:
        p.error(f"unknown method(s) {', '.join(sorted(unknown))}; have "
                + ", ".join(bvhcl.methods()))
    device = bvhcl.get_device(a.device)       # a bad --device: one error line, not a row each
    n_closed = max(1, sum(c.closed for c in all_cases))
    per_case_wt = max(1000, a.watertight_rays // n_closed)
    rows = []
    t0 = time.perf_counter()
    for c in all_cases:
        print(f"{c.name} ...", file=sys.stderr, flush=True)
        rows += run_case(c, methods, a.rays, per_case_wt, a.seed, device,
                         log=lambda s: print(s, file=sys.stderr, flush=True))
    print(format_table(rows))
    print()
    print(summary(rows))
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0 if all(r.ok for r in rows) else 1


def summary(rows: list[Row]) -> str:
    lines = []
    by = {}
    for r in rows:
        if r.wt_rays:
            k = (r.method, r.layout)
            t = by.setdefault(k, [0, 0])
            t[0] += r.wt_rays
            t[1] += r.wt_miss
    emb = {}
    for r in rows:
        if r.wt_rays:
            emb[r.case] = (r.wt_rays, r.embree_wt_miss)
    e_rays, e_miss = sum(v[0] for v in emb.values()), sum(v[1] for v in emb.values())
    lines.append("watertight (rays from inside closed meshes at vertices and edge points):")
    for (m, lay), (n, miss) in by.items():
        lines.append(f"  bvhcl {m}/{lay}: {miss} misses in {n} rays")
    lines.append(f"  embree: {e_miss} misses in {e_rays} rays"
                 + "".join(f"; {c}: {v[1]}" for c, v in emb.items() if v[1]))
    ulps = [r.extra["ulp"] for r in rows if "ulp" in r.extra and len(r.extra["ulp"])]
    if ulps:
        u = np.concatenate(ulps)
        q = np.percentile(u, [50, 90, 99, 99.9])
        lines.append(f"t precision vs float64 re-intersection ({len(u)} hits, grazing rays excluded): median "
                     f"{q[0]:.2f}, p90 {q[1]:.2f}, p99 {q[2]:.2f}, p99.9 {q[3]:.2f}, "
                     f"max {u.max():.3g} ulps")
    adv = [r for r in rows if r.embree_wrong]
    if adv:
        lines.append("rays where Embree disagrees with float64 and bvhcl does not: "
                     + ", ".join(f"{r.case}/{r.method}/{r.layout}: {r.embree_wrong}" for r in adv))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
