"""Wide BVH4/BVH8: collapse from every registered builder with both methods, checked by
validate(), an independent walk of the wide-node contract, and hits against Embree
(or brute force) and against the binary tree they came from."""
import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes
from bvhcl.reference import EmbreeReference, compare_hits
from bvhcl.wide import INVALID

from helpers import check_rays, real_mesh_path

METHODS = bvhcl.methods()
WIDTHS = [4, 8]
COLLAPSE = ["sah", "greedy"]


def check_wide_contract(wb: bvhcl.WideBVH, mesh: bvhcl.Mesh):
    """Walks the wide tree from the root (independent of validate's vectorised checks):
    children after parents, empty slots as specified, exact containment, every face
    exactly once, recorded depth, leaves no larger than the binary tree allows."""
    W = wb.width
    nodes, ids = wb.nodes, wb.prim_ids
    assert nodes.dtype == bvhcl.wide_dtype(W) and nodes.dtype.itemsize == 32 * W
    if mesh.n_faces == 0:
        assert len(nodes) == 0
        return
    assert sorted(ids.tolist()) == list(range(mesh.n_faces))
    tri = mesh.vertices[mesh.faces]
    seen = np.zeros(len(nodes), bool)
    covered = np.zeros(mesh.n_faces, np.int64)
    stack = [(0, 0)]
    max_depth = 0
    while stack:
        i, dep = stack.pop()
        assert not seen[i], f"wide node {i} reached twice"
        seen[i] = True
        max_depth = max(max_depth, dep)
        nd = nodes[i]
        assert (nd["child"] != INVALID).any(), f"wide node {i} has no children"
        for j in range(W):
            c, n = int(nd["child"][j]), int(nd["count"][j])
            lo = np.array([nd["lo_x"][j], nd["lo_y"][j], nd["lo_z"][j]])
            hi = np.array([nd["hi_x"][j], nd["hi_y"][j], nd["hi_z"][j]])
            if n == 0 and c == INVALID:
                continue
            if n == 0:
                assert i < c < len(nodes)
                ch = nodes[c]
                v = ch["child"] != INVALID
                for k, ax in enumerate("xyz"):
                    assert lo[k] <= ch["lo_" + ax][v].min() and hi[k] >= ch["hi_" + ax][v].max()
                stack.append((c, dep + 1))
            else:
                assert c + n <= len(ids)
                covered[c:c + n] += 1
                pts = tri[ids[c:c + n]].reshape(-1, 3)
                assert (pts >= lo).all() and (pts <= hi).all(), f"leaf in node {i} misses a vertex"
    assert seen.all(), "unreachable wide nodes"
    assert (covered == 1).all()
    assert max_depth == wb.depth


def check_wide(wb, bvh, mesh, n_random=2000, camera=32, inward=False):
    wb.validate()
    check_wide_contract(wb, mesh)
    assert (wb.prim_ids == bvh.prim_ids).all()
    if mesh.n_faces == 0:
        return
    brute = mesh.n_faces <= 2000
    ref = None if brute else EmbreeReference(mesh)
    o, d = rays.camera_rays(mesh, camera, camera)
    make = rays.inward_rays if inward else rays.random_rays
    ro, rd = make(mesh, n_random, seed=2)
    for oo, dd in ((o, d), (ro, rd)):
        check_rays(wb, mesh, oo, dd, ref=ref, brute=brute)       # Embree / brute force
        binary = bvh.intersect(oo, dd)
        for packets in (True, False):                            # the binary tree's hits
            cmp = compare_hits(wb.intersect(oo, dd, packets=packets), binary)
            assert cmp["mismatches"] == 0, (packets, cmp)
            assert (wb.occluded(oo, dd, packets=packets) == bvh.occluded(oo, dd)).all()


@pytest.fixture(scope="module", params=METHODS)
def sphere_bvh(request):
    mesh = scenes.icosphere(3)
    return mesh, bvhcl.build(mesh, method=request.param)


@pytest.mark.parametrize("method", COLLAPSE)
@pytest.mark.parametrize("width", WIDTHS)
def test_every_builder(sphere_bvh, width, method):
    mesh, bvh = sphere_bvh
    wb = bvh.collapse(width=width, method=method)
    assert isinstance(wb, bvhcl.WideBVH) and wb.width == width
    check_wide(wb, bvh, mesh)
    st = wb.stats()
    assert 1 < st["fill_rate"] <= width and st["nodes"] == len(wb.nodes)
    assert st["depth"] == wb.depth < bvh.depth


@pytest.mark.parametrize("width", WIDTHS)
def test_default_scene(width):
    mesh = scenes.default_scene()
    bvh = bvhcl.build(mesh, method=METHODS[0])
    for method in COLLAPSE:
        check_wide(bvh.collapse(width, method), bvh, mesh, n_random=3000, camera=40)


STRESS = {
    "identical": lambda: scenes.identical(300),
    "flat_grid": lambda: scenes.grid(20, 20),
    "offset_1e6": lambda: scenes.offset(scenes.icosphere(2), 1e6),
    "one_triangle": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]),
    "two_triangles": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]],
                                        [[0, 1, 2], [1, 3, 2]]),
}


@pytest.mark.parametrize("scene", list(STRESS))
@pytest.mark.parametrize("method", METHODS)
def test_stress(method, scene):
    mesh = STRESS[scene]()
    bvh = bvhcl.build(mesh, method=method)
    for width in WIDTHS:
        for cm in COLLAPSE:
            check_wide(bvh.collapse(width, cm), bvh, mesh, n_random=500, camera=16,
                       inward=scene.startswith("offset"))


def test_empty_mesh():
    mesh = bvhcl.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    bvh = bvhcl.build(mesh, method=METHODS[0])
    for width in WIDTHS:
        wb = bvh.collapse(width)
        wb.validate()
        assert len(wb.nodes) == 0 and wb.stats()["nodes"] == 0
        hits = wb.intersect(np.zeros((4, 3)), np.ones((4, 3)))
        assert (hits.prim == -1).all() and np.isinf(hits.t).all()
        assert not wb.occluded(np.zeros((4, 3)), np.ones((4, 3))).any()


@pytest.mark.parametrize("method", METHODS)
def test_sah_collapse_not_worse_than_greedy(method):
    for mesh in (scenes.icosphere(3), scenes.default_scene()):
        bvh = bvhcl.build(mesh, method=method)
        for width in WIDTHS:
            sah = bvh.collapse(width, "sah").stats()["sah"]
            greedy = bvh.collapse(width, "greedy").stats()["sah"]
            assert sah <= greedy * (1 + 1e-5), (width, sah, greedy)


def test_shadow_rays_and_limits():
    """any-hit with tmin/tmax segments (shadow rays), and per-ray limits."""
    mesh = scenes.default_scene()
    bvh = bvhcl.build(mesh, method=METHODS[0])
    ref = EmbreeReference(mesh)
    o, d = rays.camera_rays(mesh, 32, 32)
    h = bvh.intersect(o, d)
    so, sd, tmin, tmax = rays.shadow_rays(mesh, h.t, o, d)
    want = ref.occluded(so, sd, tmin, tmax)
    rng = np.random.default_rng(0)
    tmax_a = rng.uniform(0.1, 20, len(o)).astype(np.float32)
    for width in WIDTHS:
        wb = bvh.collapse(width)
        got = wb.occluded(so, sd, tmin, tmax)
        assert (got != want).sum() <= 1, (got != want).sum()
        assert (got == bvh.occluded(so, sd, tmin, tmax)).all()
        cmp = compare_hits(wb.intersect(o, d, 0.0, tmax_a), ref.intersect(o, d, 0.0, tmax_a))
        assert cmp["mismatches"] == 0, cmp


def test_save_load_round_trip(tmp_path):
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    o, d = rays.random_rays(mesh, 500, seed=4)
    for width in WIDTHS:
        wb = bvh.collapse(width, "sah")
        path = tmp_path / f"w{width}.npz"
        wb.save(path)
        back = bvhcl.wide.load_wide(path)
        assert back.width == width and back.depth == wb.depth and back.method == "sah"
        assert (back.nodes == wb.nodes).all() and (back.prim_ids == wb.prim_ids).all()
        assert compare_hits(back.intersect(o, d), wb.intersect(o, d))["mismatches"] == 0
    # a corrupt file names what is wrong
    import json
    with np.load(tmp_path / "w8.npz") as z:
        data = {k: z[k] for k in z.files}
    data["nodes"]["child"][0, 0] = 0          # a self-reference
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ValueError, match="corrupt"):
        bvhcl.wide.load_wide(tmp_path / "bad.npz")
    meta = json.loads(str(data["meta"]))
    meta["version"] = 99
    data["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v99.npz", **data)
    with pytest.raises(ValueError, match="version"):
        bvhcl.wide.load_wide(tmp_path / "v99.npz")


def test_validate_names_broken_node():
    mesh = scenes.icosphere(2)
    wb = bvhcl.build(mesh, method=METHODS[0]).collapse(4)
    nodes = wb.nodes.copy()
    leaf = np.argwhere(nodes["count"] > 0)[0]
    nodes["hi_x"][leaf[0], leaf[1]] = nodes["lo_x"][leaf[0], leaf[1]] - 1   # shrink a leaf
    bad = bvhcl.WideBVH(mesh, nodes, wb.prim_ids, 4, wb.depth, "sah", "?", wb.cost, wb.policy)
    with pytest.raises(bvhcl.InvalidBVH, match=f"wide node {leaf[0]}"):
        bad.validate()


def test_bad_arguments():
    bvh = bvhcl.build(scenes.icosphere(1), method=METHODS[0])
    for width in (2, 16, 4.0, "8", True):
        with pytest.raises(ValueError, match="width"):
            bvh.collapse(width=width)
    with pytest.raises(ValueError, match="method"):
        bvh.collapse(width=8, method="optimal")
    with pytest.raises(ValueError, match="width"):
        bvhcl.wide_dtype(3)
    wb = bvh.collapse(8)
    with pytest.raises(ValueError, match="directions"):
        wb.intersect(np.zeros((3, 3)), np.zeros((3, 2)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["stanford_bunny", "crytek_sponza"])
def test_real_mesh(name):
    path = real_mesh_path(name)
    if path is None:
        pytest.skip(f"{name} not in the shared meshes")
    mesh = bvhcl.Mesh.load(path)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    check_wide(bvh.collapse(8, "sah"), bvh, mesh, n_random=3000, camera=40)


@pytest.mark.oclgrind
def test_kernels_under_oclgrind(capfd, monkeypatch):
    """collapse.cl, traverse_wide.cl and traverse_packet.cl on a tiny scene in the
    Oclgrind simulator, which reports out-of-bounds accesses and races on stderr. The
    collapsed trees must equal PoCL's. Hits are not compared: Oclgrind mis-evaluates
    some of the vector-mask arithmetic in the leaf tests (its hits differ while PoCL's
    match Embree and brute force), so this test is for memory safety of the traversals:
    random rays (forced into packets, which go ray by ray, and one by one) and camera
    rays (packets, the last one partial)."""
    ocl = [d for d in bvhcl.devices() if "oclgrind" in d.name.lower()]
    if not ocl:
        pytest.skip("Oclgrind platform not installed")
    dev = ocl[0]
    mesh = scenes.icosphere(1)
    bvh = bvhcl.build(mesh, method=METHODS[0], device=dev)
    host = bvhcl.build(mesh, method=METHODS[0])
    o, d = rays.random_rays(mesh, 48, seed=1)
    co, cd = rays.camera_rays(mesh, 7, 6)
    for width in WIDTHS:
        for cm in COLLAPSE:
            wb = bvhcl.wide.collapse(bvh, width, cm, device=dev)
            wb.validate()
            if (host.nodes == bvh.nodes).all():
                assert (wb.nodes == host.collapse(width, cm).nodes).all()
            for packets in (True, False):
                monkeypatch.setattr(bvhcl.wide, "coherent", lambda d: True)
                wb.intersect(o, d, device=dev, packets=packets)
                wb.occluded(o, d, device=dev, packets=packets)
                monkeypatch.undo()
            wb.intersect(co, cd, device=dev)
            wb.occluded(co, cd, device=dev)
    err = capfd.readouterr().err
    assert "Invalid" not in err and "race" not in err.lower(), err[:2000]


@pytest.mark.parametrize("scale", [1e-30, 1e-20, 1e20, 1e30])
def test_collapse_sah_does_not_depend_on_the_scene_scale(scale):
    """The collapse's areas are taken in units of the root's largest extent: at 1e20
    units float32 areas overflowed (the SAH collapse came out at 872 against 31 for a
    tree the greedy one makes at 33), at 1e-30 they vanished (no collapse choice at
    all). The wide tree of a scaled binary tree is then as good as at unit scale, and
    the SAH collapse no worse than the greedy one."""
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh, method="lbvh")
    big = bvhcl.Mesh((mesh.vertices.astype(np.float64) * scale).astype(np.float32), mesh.faces)
    scaled = bvhcl.build(big, method="lbvh")
    for w in (4, 8):
        want = bvh.collapse(w).stats()["sah"]
        got = scaled.collapse(w)
        got.validate()
        # the scaled binary tree may differ (scaling by 1e20 rounds the vertices), so
        # compare each collapse with its own binary tree's greedy collapse and its SAH
        assert got.stats()["sah"] <= scaled.collapse(w, method="greedy").stats()["sah"] * (1 + 1e-6)
        if scaled.stats()["sah"] == pytest.approx(bvh.stats()["sah"], rel=1e-4):
            assert got.stats()["sah"] == pytest.approx(want, rel=1e-4)
