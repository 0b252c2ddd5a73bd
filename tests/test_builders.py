"""The foundation's test matrix, run for every registered builder: validate(), the
independent contract walk, and hits against Embree (or brute force on small scenes)."""
import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes

from helpers import check_build, real_mesh_path

METHODS = bvhcl.methods()

PROCEDURAL = {
    "icosphere3": lambda: scenes.icosphere(3),
    "soup": lambda: scenes.random_soup(3000, seed=3),
    "flat_grid": lambda: scenes.grid(24, 24),
    "identical": lambda: scenes.identical(500),
    "offset_1e6": lambda: scenes.offset(scenes.icosphere(2), 1e6),
    "one_triangle": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]),
    "two_triangles": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]]),
    "default_scene": scenes.default_scene,
}

REAL = ["cornell_box", "suzanne", "utah_teapot", "cad_adis16480", "stanford_bunny"]


@pytest.mark.parametrize("scene", list(PROCEDURAL))
@pytest.mark.parametrize("method", METHODS)
def test_procedural(method, scene):
    mesh = PROCEDURAL[scene]()
    bvh = bvhcl.build(mesh, method=method)
    check_build(bvh, mesh, inward=scene.startswith("offset"))


@pytest.mark.parametrize("name", REAL)
@pytest.mark.parametrize("method", METHODS)
def test_real_mesh(method, name):
    path = real_mesh_path(name)
    if path is None:
        pytest.skip(f"{name} not in the shared meshes")
    mesh = bvhcl.Mesh.load(path)
    bvh = bvhcl.build(mesh, method=method)
    check_build(bvh, mesh, n_random=3000, camera=40)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("leaf_size", [1, 2, 8])
def test_leaf_size(method, leaf_size):
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=method, leaf_size=leaf_size)
    check_build(bvh, mesh, n_random=500, camera=16)
    st = bvh.stats()
    assert st["leaf_size_max"] <= max(bvh.policy.max_leaf_size, leaf_size)


@pytest.mark.parametrize("method", METHODS)
def test_empty_mesh(method):
    mesh = bvhcl.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    bvh = bvhcl.build(mesh, method=method)
    bvh.validate()
    hits = bvh.intersect(np.zeros((5, 3)), np.ones((5, 3)))
    assert (hits.prim == -1).all() and np.isinf(hits.t).all()
    assert not bvh.occluded(np.zeros((5, 3)), np.ones((5, 3))).any()


def _collinear_rays(corners, n=2000, seed=0):
    """Rays from random origins aimed at points of a zero-area triangle's segment."""
    rng = np.random.default_rng(seed)
    target = corners[0] + rng.random((n, 1)) * (corners[2] - corners[0])
    o = (target + rng.normal(size=(n, 3)) * 3).astype(np.float32)
    return o, (target - o).astype(np.float32)


# exactly collinear in float32 (p = x (1, 2, 3)), but not along an axis: the ray's shear
# rounds these corners to a sliver, which the watertight test hit (~12% of the rays)
COLLINEAR = np.array([[0.125, 0.25, 0.375], [0.5, 1.0, 1.5], [0.875, 1.75, 2.625]], np.float32)


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_faces_stay_and_never_hit(method):
    good = scenes.icosphere(2)
    nv = len(good.vertices)
    # zero-area (collinear) and repeated-index faces appended to a closed sphere, one
    # collinear off the axes (outside the sphere)
    off_axis = COLLINEAR + np.float32(3)
    v = np.concatenate([good.vertices, [[0, 0, 0], [0.5, 0, 0], [1, 0, 0]], off_axis])
    bad = np.array([[nv, nv + 1, nv + 2], [0, 0, 1], [3, 3, 3], [nv, nv, nv + 2],
                    [nv + 3, nv + 4, nv + 5]])
    mesh = bvhcl.Mesh(v, np.concatenate([good.faces, bad]))
    bvh = bvhcl.build(mesh, method=method)
    check_build(bvh, mesh, n_random=2000, camera=32, brute=False)
    assert bvh.stats()["degenerate_prims"] == 5
    # rays straight through the degenerate faces' points, and at the off-axis one
    o = np.array([[0.25, 0, -5], [0.5, 0, -5], [0, 0, -5]], np.float32)
    d = np.broadcast_to(np.array([0, 0, 1.0], np.float32), o.shape)
    co, cd = _collinear_rays(off_axis)
    o, d = np.concatenate([o, co]), np.concatenate([d, cd])
    wide = bvh.collapse(8)
    for hits in (bvh.intersect(o, d), wide.intersect(o, d), wide.intersect(o, d, packets=False)):
        assert not np.isin(hits.prim, np.arange(good.n_faces, mesh.n_faces)).any()


def test_collinear_triangle_is_never_hit():
    """Zero area as Mesh.degenerate_mask decides it is never hit by any traversal, after
    a build, a load (host triangle blocks) and a refit that makes a triangle collinear."""
    mesh = bvhcl.Mesh(COLLINEAR, [[0, 1, 2]])
    assert mesh.degenerate_mask().tolist() == [True]
    assert bvhcl.analyze(mesh)["degenerate"] == 1
    o, d = _collinear_rays(COLLINEAR)
    bvh = bvhcl.build(mesh)
    wide = bvh.collapse(8)
    for name, hit in [("binary", bvh.intersect(o, d).prim >= 0), ("occluded", bvh.occluded(o, d)),
                      ("BVH8", wide.intersect(o, d).prim >= 0),
                      ("BVH8 single", wide.intersect(o, d, packets=False).prim >= 0),
                      ("BVH8 occluded", wide.occluded(o, d))]:
        assert not hit.any(), name
    # the same ray set hits the triangle moved off its line: the rays do reach it
    off = COLLINEAR.copy()
    off[1] += np.float32(0.25) * np.array([1, -1, 0], np.float32)
    moved = bvhcl.build(bvhcl.Mesh(off, [[0, 1, 2]]))
    assert (moved.intersect(o, d).prim >= 0).sum() > 100
    # refit: the moved triangle made collinear again on the device
    moved.refit(COLLINEAR)
    assert not (moved.intersect(o, d).prim >= 0).any()
    assert not (moved.collapse(8).intersect(o, d).prim >= 0).any()


def test_collinear_triangle_never_hit_after_load(tmp_path):
    mesh = bvhcl.Mesh(COLLINEAR, [[0, 1, 2]])
    o, d = _collinear_rays(COLLINEAR, seed=1)
    path = tmp_path / "tree.npz"
    bvhcl.build(mesh).save(path)
    assert not (bvhcl.load(path).intersect(o, d).prim >= 0).any()


@pytest.mark.parametrize("method", METHODS)
def test_deterministic(method):
    mesh = scenes.random_soup(2000, seed=5)
    a = bvhcl.build(mesh, method=method)
    b = bvhcl.build(mesh, method=method)
    assert (a.nodes.tobytes() == b.nodes.tobytes()) and (a.prim_ids == b.prim_ids).all()


@pytest.mark.parametrize("faces", [0, 1, 4])
@pytest.mark.parametrize("method, option", [("binned_sah", {"bins": 0}),
                                            ("lbvh", {"morton_bits": "x"}),
                                            ("lbvh", {"treelet_rounds": -1}),
                                            ("ploc", {"radius": 10 ** 6}),
                                            ("ploc", {"morton_bits": 31})])
def test_options_checked_on_tiny_meshes(faces, method, option):
    """Meshes of at most leaf_size faces (one leaf, no builder run) and empty ones check
    the builder's options as any other: a bad one is never stored or saved."""
    mesh = scenes.random_soup(faces, seed=1) if faces else \
        bvhcl.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match=next(iter(option))):
        bvhcl.build(mesh, method=method, **option)


def test_unknown_method_and_option():
    mesh = scenes.icosphere(1)
    with pytest.raises(ValueError, match="unknown builder"):
        bvhcl.build(mesh, method="nope")
    with pytest.raises(ValueError, match="unknown option"):
        bvhcl.build(mesh, method="midpoint", bins=3)
    with pytest.raises(ValueError, match="leaf_size"):
        bvhcl.build(mesh, method="midpoint", leaf_size=0)
    with pytest.raises(ValueError, match="traversal_cost"):
        bvhcl.build(mesh, method="midpoint", traversal_cost=-1)
    # not a name at all: a ValueError naming the argument, not "unhashable type: 'list'"
    with pytest.raises(ValueError, match=r"method: unknown builder \['lbvh'\]"):
        bvhcl.build(mesh, ["lbvh"])
    with pytest.raises(ValueError, match=r"quality: expected one of .*got \['high'\]"):
        bvhcl.build(mesh, "auto", quality=["high"])


@pytest.mark.parametrize("method", METHODS)
def test_scaled_costs_build_the_same_tree(method):
    """Every SAH decision depends on C_trav / C_isect alone: costs scaled together give
    the same tree, binary and wide, and an SAH scaled with them (the kernels' float32
    costs times scaled areas overflowed from ~1e14: 455 nodes instead of 845 on
    icosphere(3)). The ratio is bounded so the smaller cost stays a normal float32."""
    from bvhcl.cost import sah_cost_device
    mesh = scenes.icosphere(3)
    ref = bvhcl.build(mesh, method=method, traversal_cost=1.5, intersection_cost=1.0)
    for k in (1e-30, 1e16, 1e30):
        got = bvhcl.build(mesh, method=method, traversal_cost=1.5 * k, intersection_cost=k)
        assert got.nodes.tobytes() == ref.nodes.tobytes(), k
        assert got.stats()["sah"] == pytest.approx(k * ref.stats()["sah"], rel=1e-9)
        assert got.collapse(8).nodes.tobytes() == ref.collapse(8).nodes.tobytes(), k
        dev, bufs = got._device_buffers()
        assert sah_cost_device(dev, bufs[0], got.n_nodes, got.cost) == pytest.approx(
            got.stats()["sah"], rel=1e-5)
    with pytest.raises(ValueError, match=r"traversal_cost / intersection_cost: expected from"):
        bvhcl.build(mesh, method=method, traversal_cost=1e-300)


def test_an_empty_mesh_has_timings():
    """A mesh without faces builds no tree and launches nothing, but reports timings as a
    one-leaf build does (the CLI's demo read timings["wall"] and crashed on it)."""
    for faces in (0, 2):
        mesh = bvhcl.Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]] * faces).reshape(-1, 3))
        assert bvhcl.build(mesh, method="lbvh").timings == {"total": 0.0, "wall": 0.0}


def test_too_many_faces_is_a_clear_error(monkeypatch):
    """Primitive ids and counts are 30-bit on the device: larger meshes are refused before
    anything is built (the limit is lowered here; 2^30 faces would need ~50 GB)."""
    import bvhcl.bvh
    monkeypatch.setattr(bvhcl.bvh, "MAX_FACES", 100)
    with pytest.raises(ValueError, match="mesh: 320 faces; bvhcl builds at most 99"):
        bvhcl.build(scenes.icosphere(2))


@pytest.mark.parametrize("method", bvhcl.methods())
@pytest.mark.parametrize("exponent", [-100, -66, 66, 100, 127])
def test_trees_do_not_depend_on_the_scene_scale(method, exponent):
    """Builders compare areas in units scaled by a power of two (geometry.area_scale):
    a mesh scaled by 2^k (exact in float32) gets the same tree, its boxes scaled by 2^k.
    Unscaled, float32 areas overflowed near 1e19 units and vanished near 1e-19 (sweep
    SAH's tree of icosphere(4) at 1e20: SAH 741 against 33)."""
    mesh = scenes.icosphere(4)
    unit = bvhcl.build(mesh, method=method)
    scaled_mesh = bvhcl.Mesh(np.ldexp(mesh.vertices.astype(np.float32), exponent), mesh.faces)
    scaled = bvhcl.build(scaled_mesh, method=method)
    scaled.validate()
    assert np.array_equal(scaled.prim_ids, unit.prim_ids)
    for field in ("first", "count"):
        assert np.array_equal(scaled.nodes[field], unit.nodes[field]), field
    assert np.array_equal(scaled.nodes["lo"], np.ldexp(unit.nodes["lo"], exponent))
    assert scaled.stats()["sah"] == pytest.approx(unit.stats()["sah"], rel=1e-6)


@pytest.mark.parametrize("method", bvhcl.methods())
@pytest.mark.parametrize("stray", [1e25, np.nan, np.inf])
def test_an_unused_far_vertex_does_not_change_the_tree(method, stray):
    """area_scale reads every vertex: NaN/Inf ones (allowed where no face uses them) are
    skipped, and a finite one far out only shifts the scale within its headroom (2^40
    above the largest coordinate's own 2^0..2^41 range: areas stay normal down to
    ~1e-31 of it)."""
    mesh = scenes.icosphere(4)
    base = bvhcl.build(mesh, method=method)
    v = np.vstack([mesh.vertices.astype(np.float64), [[stray, 0.0, 0.0]]])
    with_stray = bvhcl.build(bvhcl.Mesh(v, mesh.faces), method=method)
    assert np.array_equal(with_stray.prim_ids, base.prim_ids)
    assert np.array_equal(with_stray.nodes["count"], base.nodes["count"])
    assert with_stray.stats()["sah"] == pytest.approx(base.stats()["sah"], rel=1e-9)


def test_option_errors_after_the_upload_do_not_crash():
    # a builder checks its options after build() queued the upload kernels, which read
    # the temporary Mesh's arrays in place on a CPU device: the error used to free them
    # under the running kernel (a segfault within a few hundred tries)
    rng = np.random.default_rng(0)
    tri = (rng.random((20000, 1, 3)) * 10 + rng.random((20000, 3, 3))).astype(np.float32)
    bad = [("binned_sah", {"bins": 1}), ("lbvh", {"morton_bits": 1}), ("ploc", {"radius": 0})]
    for _ in range(15):
        for method, opts in bad:
            with pytest.raises(ValueError):
                bvhcl.build(tri, method=method, **opts)


@pytest.mark.parametrize("kw, msg", [({"traversal_cost": "x"}, "traversal_cost: expected a number"),
                                     ({"intersection_cost": True}, "intersection_cost: expected"),
                                     ({"leaf_size": 2.0}, "leaf_size: expected an integer"),
                                     ({"max_leaf_size": 100}, "max_leaf_size: expected"),
                                     ({"method": "lbvh", "morton_bits": 30.0}, "morton_bits"),
                                     ({"method": "ploc", "morton_bits": 63.0}, "morton_bits")])
def test_option_types_are_named(kw, msg):
    with pytest.raises(ValueError, match=msg):
        bvhcl.build(scenes.icosphere(1), **kw)


@pytest.mark.parametrize("method", bvhcl.methods())
@pytest.mark.parametrize("z", [3.2e38, -3.3e38])
def test_scenes_near_the_float_range_end_build_good_trees(method, z):
    """Centroids are halves summed (kernels/geometry.cl, binned_sah.cl centre): lo + hi
    overflowed past FLT_MAX / 2, every centroid went to inf and the trees degenerated
    (icosphere(3) at z = 3e38: SAH 1.3-2.6x the same mesh's at the origin). The mesh
    moved there is rounded to float32's grid there (2^104, ~1e-5 of its size), so the
    trees may differ a little."""
    sphere = scenes.icosphere(4)
    v = np.ldexp(sphere.vertices.astype(np.float64), 120)
    here = bvhcl.build(bvhcl.Mesh(v, sphere.faces), method=method)
    v[:, 2] += z - (v[:, 2].max() if z > 0 else v[:, 2].min())
    far = bvhcl.build(bvhcl.Mesh(v, sphere.faces), method=method)
    far.validate()
    assert np.isfinite(far.nodes["lo"]).all() and np.isfinite(far.nodes["hi"]).all()
    assert far.stats()["sah"] <= 1.06 * here.stats()["sah"]


def _spheres_along_x():
    s = scenes.icosphere(3)
    v0 = s.vertices.astype(np.float64) * 0.25
    v = np.concatenate([v0 + [x, 0, 0] for x in np.linspace(-3, 3, 7)])
    return v, np.concatenate([s.faces + k * len(v0) for k in range(7)])


def _soup():
    tri = np.random.default_rng(11).uniform(-3, 3, (800, 3, 3))
    return tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3)


@pytest.mark.parametrize("method", bvhcl.methods())
@pytest.mark.parametrize("scene", [_spheres_along_x, _soup])
def test_scenes_wider_than_the_float_range_build_the_trees_they_would_small(method, scene):
    """Seven spheres from x = -2.8e38 to +2.8e38, and a soup as wide on every axis: the
    scene's extent is past FLT_MAX, so c - lo, hi - lo and lo + hi overflowed in the
    builders (binned SAH's bins, the Morton codes, PLOC's top sort key, midpoint's and
    sweep SAH's longest axis; now in half units there). Binned SAH's tree had SAH 270
    against 14, LBVH's 1.11x. The scene is the small one scaled by 2^126, exactly, so
    the trees must be the same and the hits of the rays scaled alike too."""
    v, f = scene()
    small = bvhcl.build(bvhcl.Mesh(v, f), method=method)
    wide = bvhcl.build(bvhcl.Mesh(np.ldexp(v, 126), f), method=method)
    wide.validate()
    assert np.array_equal(wide.prim_ids, small.prim_ids)
    for k in ("first", "count"):
        assert np.array_equal(wide.nodes[k], small.nodes[k])
    for k in ("lo", "hi"):
        assert np.array_equal(wide.nodes[k], np.ldexp(small.nodes[k], 126))
    o, d = rays.random_rays(small.mesh, 2000, seed=3)
    a, b = small.intersect(o, d), wide.intersect(np.ldexp(o, 126), np.ldexp(d, 126))
    assert (a.prim >= 0).sum() > 500
    assert np.array_equal(a.prim, b.prim) and np.array_equal(a.t, b.t)
