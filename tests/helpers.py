"""Checks shared by the test files: the node contract re-checked independently of
BVH.validate(), and hit agreement with Embree / brute force."""
from __future__ import annotations

import os
import pathlib

import numpy as np

import bvhcl
from bvhcl import rays
from bvhcl.reference import EmbreeReference, brute_force, compare_hits

MESH_DIR = pathlib.Path(os.environ.get("BVHCL_MESHES", pathlib.Path(__file__).resolve().parents[2] / "shared" / "meshes"))


def real_mesh_path(name: str):
    for p in sorted(MESH_DIR.glob(name + ".*")):
        if p.suffix in (".ply", ".obj", ".stl"):
            return p
    return None


def check_contract(bvh: bvhcl.BVH, mesh: bvhcl.Mesh):
    """Walks the tree from the root (a different path from validate's vectorised
    checks): children after parents, exact containment, every face once, depth."""
    nodes, ids = bvh.nodes, bvh.prim_ids
    if mesh.n_faces == 0:
        assert len(nodes) == 0 and len(ids) == 0
        return
    assert nodes.dtype == bvhcl.NODE_DTYPE and nodes.dtype.itemsize == 32
    assert ids.dtype == np.uint32
    assert sorted(ids.tolist()) == list(range(mesh.n_faces))
    tri = mesh.vertices[mesh.faces]
    seen = np.zeros(len(nodes), bool)
    covered = np.zeros(mesh.n_faces, np.int64)
    stack = [(0, 0)]
    max_depth = 0
    while stack:
        i, d = stack.pop()
        assert not seen[i], f"node {i} reached twice"
        seen[i] = True
        max_depth = max(max_depth, d)
        nd = nodes[i]
        if nd["count"] == 0:
            c = int(nd["first"])
            assert c > i and c + 1 < len(nodes)
            for ch in (c, c + 1):
                assert (nodes[ch]["lo"] >= nd["lo"]).all() and (nodes[ch]["hi"] <= nd["hi"]).all()
                stack.append((ch, d + 1))
        else:
            s, e = int(nd["first"]), int(nd["first"] + nd["count"])
            assert e <= len(ids)
            covered[s:e] += 1
            pts = tri[ids[s:e]].reshape(-1, 3)
            assert (pts >= nd["lo"]).all() and (pts <= nd["hi"]).all(), f"leaf {i} misses a vertex"
    assert seen.all(), "unreachable nodes"
    assert (covered == 1).all()
    assert max_depth == bvh.depth


def check_rays(bvh: bvhcl.BVH, mesh: bvhcl.Mesh, origins, directions, ref=None, tmin=0.0,
               tmax=np.inf, brute=False):
    """Closest and any hits against Embree (or brute force); returns the comparison."""
    hits = bvh.intersect(origins, directions, tmin, tmax)
    if brute:
        want = brute_force(mesh, origins, directions, tmin, tmax)
    else:
        ref = ref or EmbreeReference(mesh)
        want = ref.intersect(origins, directions, tmin, tmax)
    cmp = compare_hits(hits, want)
    assert cmp["mismatches"] == 0, cmp
    hit = hits.prim >= 0
    assert np.isfinite(hits.t[hit]).all() and np.isinf(hits.t[~hit]).all()
    occ = bvh.occluded(origins, directions, tmin, tmax)
    assert (occ == hit).all() or ((occ != hit).sum() <= cmp["rays"] * 1e-4), "occluded disagrees"
    return cmp


def check_build(bvh, mesh, n_random=4000, camera=48, brute=None, inward=False):
    """validate(), the independent contract walk, and hits on camera + random rays
    (inward=True: random rays from outside the scene, for scenes far from the origin
    where random origins land on the surface within float precision)."""
    bvh.validate()
    check_contract(bvh, mesh)
    if mesh.n_faces == 0:
        return
    brute = mesh.n_faces <= 2000 if brute is None else brute
    ref = None if brute else EmbreeReference(mesh)
    o, d = rays.camera_rays(mesh, camera, camera)
    check_rays(bvh, mesh, o, d, ref=ref, brute=brute)
    make = rays.inward_rays if inward else rays.random_rays
    o, d = make(mesh, n_random, seed=1)
    check_rays(bvh, mesh, o, d, ref=ref, brute=brute)


def handoff_paths(dev, monkeypatch):
    """Yields twice with `dev` set to build first by its acq_rel hand-off path (CL3.0) and
    then by the OpenCL 1.2 atomics path (kernels/handoff.h); programs are cached per
    -cl-std, so each path compiles its own."""
    for std in ("CL3.0", "CL1.2"):
        monkeypatch.setattr(dev, "cl_std", std)
        yield std


def nested_triangles(n, ratio):
    """n right triangles sharing a corner, each `ratio` times the last and 1e-3 above
    it: PLOC merges one of them per level (deep trees)."""
    s = ratio ** np.arange(n)
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    tri = base[None] * s[:, None, None] + np.array([0, 0, 1e-3]) * np.arange(n)[:, None, None]
    return bvhcl.Mesh.from_triangles(tri)
