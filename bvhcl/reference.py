"""Ground truth: the same queries answered by Embree (embreex) and by brute force."""
from __future__ import annotations

import time

import numpy as np

from .mesh import as_mesh
from .traverse import Hits, check_rays

EMBREE_MISS_T = 1e37   # embreex reports this tfar on a miss


class EmbreeReference:
    """Embree scene over a mesh. embreex builds lazily on the first query, so the
    constructor commits with one ray and reports that as ``build_seconds`` (the mesh
    copy-in is ``copy_seconds``). embreex fixes tnear at 0: tmin is applied by moving the
    origin to origin + tmin * direction (exact for tmin = 0)."""

    def __init__(self, mesh):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh
        mesh = as_mesh(mesh)
        self.mesh = mesh
        t0 = time.perf_counter()
        self.scene = rtcs.EmbreeScene()
        if mesh.n_faces:
            TriangleMesh(self.scene, mesh.vertices, mesh.faces.astype(np.int32))
        t1 = time.perf_counter()
        self.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
        t2 = time.perf_counter()
        self.copy_seconds = t1 - t0
        self.build_seconds = t2 - t1

    def _prepare(self, origins, directions, tmin, tmax):
        o, d, (tmin_a, tmin_s), (tmax_a, tmax_s) = check_rays(origins, directions, tmin, tmax)
        tmin_v = tmin_a if tmin_a is not None else np.full(len(o), tmin_s, np.float32)
        tmax_v = tmax_a if tmax_a is not None else np.full(len(o), tmax_s, np.float32)
        shifted = np.any(tmin_v != 0)
        if shifted:
            o = (o + tmin_v[:, None] * d).astype(np.float32)
        dist = np.minimum(tmax_v - tmin_v, np.float32(EMBREE_MISS_T)).astype(np.float32)
        return o, d, tmin_v, dist

    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf) -> Hits:
        o, d, tmin_v, dist = self._prepare(origins, directions, tmin, tmax)
        if self.mesh.n_faces == 0 or len(o) == 0:
            n = len(o)
            z = np.zeros(n, np.float32)
            return Hits(np.full(n, np.inf, np.float32), np.full(n, -1, np.int32), z, z.copy())
        r = self.scene.run(o, d, dists=dist.copy(), output=1)
        prim = r["primID"].astype(np.int32)
        hit = prim >= 0
        t = np.where(hit, r["tfar"] + tmin_v, np.inf).astype(np.float32)
        return Hits(t, prim, np.where(hit, r["u"], 0).astype(np.float32),
                    np.where(hit, r["v"], 0).astype(np.float32))

    def occluded(self, origins, directions, tmin=0.0, tmax=np.inf) -> np.ndarray:
        o, d, _, dist = self._prepare(origins, directions, tmin, tmax)
        if self.mesh.n_faces == 0 or len(o) == 0:
            return np.zeros(len(o), bool)
        return self.scene.run(o, d, dists=dist.copy(), query="OCCLUDED") >= 0


def brute_force(mesh, origins, directions, tmin=0.0, tmax=np.inf, chunk=256) -> Hits:
    """Closest hits by testing every triangle in float64 (Moeller-Trumbore); for small
    scenes. Degenerate triangles are never hit; hits satisfy tmin <= t < tmax."""
    mesh = as_mesh(mesh)
    o, d, (tmin_a, tmin_s), (tmax_a, tmax_s) = check_rays(origins, directions, tmin, tmax)
    n = len(o)
    tmin_v = (tmin_a if tmin_a is not None else np.full(n, tmin_s)).astype(np.float64)
    tmax_v = (tmax_a if tmax_a is not None else np.full(n, tmax_s)).astype(np.float64)
    tri = mesh.triangles().astype(np.float64)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    t_out = np.full(n, np.inf)
    p_out = np.full(n, -1, np.int64)
    u_out = np.zeros(n)
    v_out = np.zeros(n)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    for s in range(0, n, chunk):
        oo, dd = o64[s:s + chunk, None], d64[s:s + chunk, None]
        pvec = np.cross(dd, e2[None])
        det = np.einsum("ijk,jk->ij", pvec, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = oo - v0[None]
            u = np.einsum("ijk,ijk->ij", tvec, pvec) * inv
            qvec = np.cross(tvec, e1[None])
            v = np.einsum("ijk,ijk->ij", dd, qvec) * inv
            t = np.einsum("jk,ijk->ij", e2, qvec) * inv
        ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
        ok &= (t >= tmin_v[s:s + chunk, None]) & (t < tmax_v[s:s + chunk, None])
        t = np.where(ok, t, np.inf)
        if t.shape[1] == 0:
            continue
        best = np.argmin(t, axis=1)
        rows = np.arange(len(best))
        bt = t[rows, best]
        hit = np.isfinite(bt)
        t_out[s:s + chunk] = bt
        p_out[s:s + chunk] = np.where(hit, best, -1)
        u_out[s:s + chunk] = np.where(hit, u[rows, best], 0)
        v_out[s:s + chunk] = np.where(hit, v[rows, best], 0)
    return Hits(t_out.astype(np.float32), p_out.astype(np.int32), u_out.astype(np.float32),
                v_out.astype(np.float32))


def compare_hits(a: Hits, b: Hits, rtol: float = 1e-5) -> dict:
    """Rays agree when both miss, hit the same primitive, or hit at the same t within
    rtol (two faces tie on a shared edge or vertex). Returns counts and the largest
    relative t error among rays where both hit."""
    both = (a.prim >= 0) & (b.prim >= 0)
    miss_a, miss_b = a.prim < 0, b.prim < 0
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(both, np.abs(a.t.astype(np.float64) - b.t) /
                       np.maximum(np.abs(b.t.astype(np.float64)), 1e-30), 0.0)
    agree = (miss_a & miss_b) | (both & ((a.prim == b.prim) | (rel <= rtol)))
    return {
        "rays": int(len(a.prim)),
        "mismatches": int((~agree).sum()),
        "mismatch_fraction": float((~agree).mean()) if len(agree) else 0.0,
        "only_a_hit": int((~miss_a & miss_b).sum()),
        "only_b_hit": int((miss_a & ~miss_b).sum()),
        "max_rel_t_error": float(rel[both & (a.prim == b.prim)].max(initial=0.0)),
        "first_mismatch": int(np.flatnonzero(~agree)[0]) if (~agree).any() else -1,
    }
