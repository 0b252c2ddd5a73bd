"""SAH builders (sweep_sah, binned_sah): stress scenes, quality ordering, options and the
leaf policy. The foundation matrix (tests/test_builders.py) covers the common checks."""
import numpy as np
import pytest

import bvhcl
from bvhcl import scenes
from bvhcl.builders import binned_sah

from helpers import check_build, real_mesh_path

SAH = ["sweep_sah", "binned_sah"]


def slivers(n=4000, aspect=1e6, seed=7):
    """Long thin triangles: length ~1, width 1/aspect, random directions and places."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 4, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w = np.cross(d, rng.normal(size=(n, 3)))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    tri = np.stack([a, a + d, a + 0.5 * d + w / aspect], axis=1)
    return bvhcl.Mesh.from_triangles(tri)


STRESS = {
    "identical_100k": lambda: scenes.identical(100_000),
    "flat": lambda: scenes.grid(60, 60),
    "slivers": slivers,
    "offset_1e6": lambda: scenes.offset(scenes.icosphere(4), 1e6),
}


@pytest.mark.parametrize("scene", list(STRESS))
@pytest.mark.parametrize("method", SAH)
def test_stress_scenes(method, scene):
    mesh = STRESS[scene]()
    bvh = bvhcl.build(mesh, method=method)
    if scene.startswith("identical"):
        # every hit ray tests all coinciding triangles (in Embree too): few rays, and from
        # outside, so t is not so small that the two watertight tests round apart
        check_build(bvh, mesh, n_random=60, camera=6, brute=False, inward=True)
    else:
        check_build(bvh, mesh, n_random=1500, camera=24, brute=False,
                    inward=scene.startswith("offset"))
    st = bvh.stats()
    assert st["leaf_size_max"] <= bvh.policy.max_leaf_size
    # depth stays near log2(n / leaf): identical centroids get median splits
    assert bvh.depth <= 2 * np.log2(mesh.n_faces) + 8


def test_identical_triangles_are_balanced():
    mesh = scenes.identical(100_000)
    for method in SAH:
        bvh = bvhcl.build(mesh, method=method)
        assert bvh.depth <= int(np.ceil(np.log2(100_000 / 4))) + 1, method


QUALITY = {
    "icosphere4": lambda: scenes.icosphere(4),
    "soup": lambda: scenes.random_soup(6000, seed=11),
    "default_scene": scenes.default_scene,
    "slivers": lambda: slivers(3000),
}


@pytest.mark.parametrize("scene", list(QUALITY))
def test_sweep_not_worse_than_binned(scene):
    mesh = QUALITY[scene]()
    sweep = bvhcl.build(mesh, method="sweep_sah").stats()["sah"]
    binned = bvhcl.build(mesh, method="binned_sah").stats()["sah"]
    midpoint = bvhcl.build(mesh, method="midpoint").stats()["sah"]
    # greedy top-down SAH: the exact sweep is not guaranteed best, but close to it
    assert sweep <= binned * 1.01, (sweep, binned)
    assert sweep < midpoint, (sweep, midpoint)


@pytest.mark.parametrize("name", ["stanford_bunny", "cad_adis16480"])
def test_real_mesh_quality(name):
    # the targets: 32 bins within 2% of the sweep, 8 bins within 5%.
    # cad_adis16480: the mesh where one large-area node decided 3.8% of the tree's cost
    # before the exact split (binned_sah.py); there binned beats the greedy sweep
    path = real_mesh_path(name)
    if path is None:
        pytest.skip(f"{name} not in the shared meshes")
    mesh = bvhcl.Mesh.load(path)
    sweep = bvhcl.build(mesh, method="sweep_sah").stats()["sah"]
    binned = bvhcl.build(mesh, method="binned_sah").stats()["sah"]
    assert binned <= sweep * 1.02, (sweep, binned)
    assert bvhcl.build(mesh, method="binned_sah", bins=8).stats()["sah"] <= sweep * 1.05
    if name == "stanford_bunny":
        assert sweep <= binned * 1.01, (sweep, binned)


@pytest.mark.parametrize("bins", [4, 32])
@pytest.mark.parametrize("scene", ["soup", "icosphere2", "slivers"])
def test_exact_split_is_sweeps(monkeypatch, scene, bins):
    # every node of at most EXACT_MAX primitives split exactly: the sweep's whole tree
    mesh = {"soup": lambda: scenes.random_soup(800, seed=3), "icosphere2": lambda: scenes.icosphere(2),
            "slivers": lambda: slivers(600)}[scene]()
    assert mesh.n_faces <= binned_sah.EXACT_MAX
    monkeypatch.setattr(binned_sah, "EXACT_AREA", 1e-30)
    monkeypatch.setattr(binned_sah, "EXACT_DENSITY", 0.0)        # nor density
    monkeypatch.setattr(binned_sah, "EXACT_BUDGET", 1 << 16)     # nor budget
    exact = bvhcl.build(mesh, method="binned_sah", bins=bins)
    exact.validate()
    sweep = bvhcl.build(mesh, method="sweep_sah").stats()["sah"]
    assert exact.stats()["sah"] == pytest.approx(sweep, rel=1e-6)
    monkeypatch.setattr(binned_sah, "EXACT_AREA", 0.0)       # 0: never exact
    assert bvhcl.build(mesh, method="binned_sah", bins=bins).stats()["sah"] > sweep * (1 + 1e-4)


def test_small_scenes_get_the_sweeps_tree():
    """Scenes of at most EXACT_SCENE primitives split every node exactly: the shared
    Cornell box (36 triangles, walls across the scene) was 1.155x sweep SAH's cost."""
    meshes = [scenes.random_soup(binned_sah.EXACT_SCENE, seed=5), scenes.icosphere(1)]
    path = real_mesh_path("cornell_box")
    if path is not None:
        meshes.append(bvhcl.Mesh.load(path))
    for mesh in meshes:
        assert mesh.n_faces <= binned_sah.EXACT_SCENE
        binned = bvhcl.build(mesh, method="binned_sah")
        binned.validate()
        sweep = bvhcl.build(mesh, method="sweep_sah").stats()["sah"]
        assert binned.stats()["sah"] == pytest.approx(sweep, rel=1e-6)


@pytest.mark.parametrize("scale", [1e18, 1e19, 1e20, 1e30])
def test_exact_split_never_worse_at_huge_scales(monkeypatch, scale):
    # areas overflow float32: the exact split must fall back to the bins' choice (its
    # inf costs would pick slabs along x), and be off when the root's area overflows
    for mesh in (scenes.icosphere(3), scenes.random_soup(800, seed=3)):
        big = bvhcl.Mesh(mesh.vertices.astype(np.float64) * scale, mesh.faces)
        with_exact = bvhcl.build(big, method="binned_sah")
        with_exact.validate()
        monkeypatch.setattr(binned_sah, "EXACT_AREA", 0.0)
        without = bvhcl.build(big, method="binned_sah").stats()["sah"]
        monkeypatch.undo()
        assert with_exact.stats()["sah"] <= without * (1 + 1e-6), (scale, mesh.n_faces)


def test_exact_split_budget_bounds_the_work(monkeypatch):
    # triangles spanning the whole scene: every small node qualifies by area, and the
    # budget (about EXACT_BUDGET levels per subtree) is what keeps the build cheap
    # there (not timed here: 0 turns the exact splits off, unbounded gives the sweep)
    rng = np.random.default_rng(0)
    mesh = bvhcl.Mesh.from_triangles(rng.uniform(-1, 1, (1000, 3, 3)))   # one small subtree
    monkeypatch.setattr(binned_sah, "EXACT_DENSITY", 0.0)
    sah = {}
    for budget in (0, binned_sah.EXACT_BUDGET, 1 << 16):
        monkeypatch.setattr(binned_sah, "EXACT_BUDGET", budget)
        bvh = bvhcl.build(mesh, method="binned_sah")
        bvh.validate()
        sah[budget] = bvh.stats()["sah"]
    sweep = bvhcl.build(mesh, method="sweep_sah").stats()["sah"]
    assert sah[1 << 16] == pytest.approx(sweep, rel=1e-6)   # unbounded: the sweep's tree
    monkeypatch.setattr(binned_sah, "EXACT_AREA", 0.0)
    assert sah[0] == bvhcl.build(mesh, method="binned_sah").stats()["sah"]   # 0: none
    assert sah[0] > sah[1 << 16] * 1.001


@pytest.mark.parametrize("bad", [0, 1, binned_sah.MAX_BINS + 1, 2.5, "32", True, None])
def test_bins_validated(bad):
    with pytest.raises(ValueError, match="bins"):
        bvhcl.build(scenes.icosphere(1), method="binned_sah", bins=bad)


def test_sweep_has_no_bins_option():
    with pytest.raises(ValueError, match="unknown option"):
        bvhcl.build(scenes.icosphere(1), method="sweep_sah", bins=8)


@pytest.mark.parametrize("bins", [2, 8, binned_sah.MAX_BINS])
def test_bins_range_builds(bins):
    mesh = scenes.random_soup(3000, seed=2)
    bvh = bvhcl.build(mesh, method="binned_sah", bins=bins)
    check_build(bvh, mesh, n_random=1000, camera=16)
    assert bvh.options["bins"] == bins


@pytest.mark.parametrize("method", SAH)
def test_cost_options_change_the_tree(method):
    mesh = scenes.random_soup(5000, seed=4)
    base = bvhcl.build(mesh, method=method)
    trav = bvhcl.build(mesh, method=method, traversal_cost=8.0)
    isect = bvhcl.build(mesh, method=method, intersection_cost=8.0)
    sb, st, si = base.stats(), trav.stats(), isect.stats()
    # expensive traversal: fewer, larger leaves; expensive intersection: the opposite
    assert st["leaves"] < sb["leaves"] and st["leaf_size_mean"] > sb["leaf_size_mean"]
    assert si["leaf_size_mean"] <= sb["leaf_size_mean"]
    assert st["traversal_cost"] == 8.0 and si["intersection_cost"] == 8.0
    for bvh in (trav, isect):
        check_build(bvh, mesh, n_random=800, camera=12)


@pytest.mark.parametrize("method", SAH)
@pytest.mark.parametrize("leaf_size,max_leaf", [(1, 1), (2, 3), (4, 16)])
def test_leaf_policy(method, leaf_size, max_leaf):
    for mesh in (scenes.random_soup(4000, seed=9), scenes.identical(700)):
        # traversal expensive: SAH wants big leaves, max_leaf_size must cap them
        bvh = bvhcl.build(mesh, method=method, leaf_size=leaf_size, max_leaf_size=max_leaf,
                          traversal_cost=50.0)
        bvh.validate()
        st = bvh.stats()
        assert st["leaf_size_max"] <= max_leaf, st["leaf_size_hist"]
        # nodes of <= leaf_size primitives are never split
        assert min(st["leaf_size_hist"]) >= 1


@pytest.mark.parametrize("method", SAH)
def test_deterministic_large(method):
    mesh = scenes.random_soup(30_000, seed=8)   # exercises binned SAH's large-node phase
    a = bvhcl.build(mesh, method=method)
    b = bvhcl.build(mesh, method=method)
    assert a.nodes.tobytes() == b.nodes.tobytes() and (a.prim_ids == b.prim_ids).all()


def test_binned_large_phase_matches_small_phase_quality():
    # the same mesh built with and without the level-by-level phase: both valid, and
    # the per-level (large-node) code chooses splits as well as the sequential one
    mesh = scenes.random_soup(20_000, seed=12)
    old = binned_sah.SMALL_MIN, binned_sah.SMALL_MAX
    try:
        binned_sah.SMALL_MIN = binned_sah.SMALL_MAX = 20_000
        seq = bvhcl.build(mesh, method="binned_sah")
        binned_sah.SMALL_MIN = binned_sah.SMALL_MAX = 256
        lvl = bvhcl.build(mesh, method="binned_sah")
    finally:
        binned_sah.SMALL_MIN, binned_sah.SMALL_MAX = old
    for bvh in (seq, lvl):
        check_build(bvh, mesh, n_random=1000, camera=16)
    a, b = seq.stats()["sah"], lvl.stats()["sah"]
    assert abs(a - b) <= 0.01 * a, (a, b)


def test_timings_report_stages():
    bvh = bvhcl.build(scenes.random_soup(20_000, seed=1), method="binned_sah")
    for stage in ("bounds", "bin", "partition", "small", "finalize"):
        assert stage in bvh.timings and bvh.timings[stage] >= 0


@pytest.mark.parametrize("lookahead", [0, 3])
def test_level_lookahead(monkeypatch, lookahead):
    # the large-node phase enqueues levels before it knows they have nodes; waiting for
    # every level (0) or running several levels past the last (3) gives the same tree
    mesh = scenes.random_soup(20_000, seed=13)
    ref = bvhcl.build(mesh, method="binned_sah")
    monkeypatch.setattr(binned_sah, "LOOKAHEAD", lookahead)
    bvh = bvhcl.build(mesh, method="binned_sah")
    assert bvh.nodes.tobytes() == ref.nodes.tobytes()
    assert bvh.prim_ids.tobytes() == ref.prim_ids.tobytes()
    check_build(bvh, mesh, n_random=500, camera=8)


def test_many_large_levels(monkeypatch):
    # a low small-subtree threshold and small tasks: many levels of the large-node
    # phase, several tasks per node, and the small list filled from most of them
    mesh = scenes.random_soup(20_000, seed=14)
    monkeypatch.setattr(binned_sah, "SMALL_MIN", 64)
    monkeypatch.setattr(binned_sah, "SMALL_MAX", 64)
    monkeypatch.setattr(binned_sah, "TASK_SIZE", 512)
    bvh = bvhcl.build(mesh, method="binned_sah")
    bvh.validate()
    check_build(bvh, mesh, n_random=500, camera=8)
    assert bvh.stats()["sah"] < 1.05 * bvhcl.build(mesh, method="sweep_sah").stats()["sah"]


OCLGRIND_SCRIPT = r'''
# The builders alone, then the raw tree's primitive order checked on the host.
import numpy as np, bvhcl
from bvhcl import scenes
from bvhcl.builders import LeafPolicy, binned_sah as B, get_builder
from bvhcl.cost import CostModel
from bvhcl.device import Timer
from bvhcl.geometry import upload
B.SMALL_MIN = B.SMALL_MAX = 64          # force the level-by-level phase on tiny scenes
B.TASK_SIZE = 128                       # and several tasks per node
dev = bvhcl.get_device("oclgrind")
for mesh in [scenes.random_soup(500, seed=1), scenes.identical(300)]:
    geom = upload(dev, mesh, Timer())
    for method, opts in [("binned_sah", {"bins": 2}), ("binned_sah", {}), ("sweep_sah", {})]:
        tree = get_builder(method).build(geom, LeafPolicy(), CostModel(), Timer(), **opts)
        order = dev.read(tree.prim_order, np.uint32, mesh.n_faces)
        assert sorted(order.tolist()) == list(range(mesh.n_faces)), method
        assert tree.n_raw <= 2 * mesh.n_faces - 1
print("ok")
'''


@pytest.mark.oclgrind
def test_large_phase_clean_under_oclgrind():
    import os
    import subprocess
    import sys
    from test_oclgrind import oclgrind_device, reports
    if oclgrind_device() is None:
        pytest.skip("Oclgrind platform not installed")
    env = dict(os.environ, OCLGRIND_DATA_RACES="1")
    env.pop("BVHCL_DEVICE", None)
    p = subprocess.run([sys.executable, "-c", OCLGRIND_SCRIPT], env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0 and p.stdout.strip().endswith("ok"), p.stderr[-3000:]
    assert not reports(p.stderr), reports(p.stderr)
