"""Query semantics: limits, any hit, barycentrics, steps, axis rays, bad rays."""
import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes
from bvhcl.reference import EmbreeReference, brute_force, compare_hits

METHODS = bvhcl.methods()


@pytest.fixture(scope="module")
def sphere():
    mesh = scenes.icosphere(3)
    return mesh, {m: bvhcl.build(mesh, method=m) for m in METHODS}


@pytest.mark.parametrize("method", METHODS)
def test_tmin_tmax(sphere, method):
    mesh, bvhs = sphere
    bvh = bvhs[method]
    o, d = rays.random_rays(mesh, 2000, seed=4)
    rng = np.random.default_rng(0)
    tmin = rng.uniform(0, 0.5, len(o)).astype(np.float32)
    tmax = (tmin + rng.uniform(0, 2, len(o))).astype(np.float32)
    got = bvh.intersect(o, d, tmin, tmax)
    want = brute_force(mesh, o, d, tmin, tmax)
    assert compare_hits(got, want)["mismatches"] == 0
    hit = got.prim >= 0
    assert (got.t[hit] >= tmin[hit]).all() and (got.t[hit] < tmax[hit]).all()
    occ = bvh.occluded(o, d, tmin, tmax)
    assert (occ == (want.prim >= 0)).all()
    # tmin > tmax never hits
    assert (bvh.intersect(o, d, 1.0, 0.5).prim == -1).all()


@pytest.mark.parametrize("method", METHODS)
def test_barycentrics_match_embree(sphere, method):
    mesh, bvhs = sphere
    o, d = rays.camera_rays(mesh, 32, 32)
    got = bvhs[method].intersect(o, d)
    want = EmbreeReference(mesh).intersect(o, d)
    same = (got.prim == want.prim) & (got.prim >= 0)
    assert same.sum() > 200
    assert np.abs(got.u[same] - want.u[same]).max() < 1e-4
    assert np.abs(got.v[same] - want.v[same]).max() < 1e-4
    # reconstructing the hit point from u, v agrees with origin + t * direction
    tri = mesh.vertices[mesh.faces[got.prim[same]]].astype(np.float64)
    u, v = got.u[same, None], got.v[same, None]
    p_uv = (1 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]
    p_t = o[same] + got.t[same, None] * d[same]
    assert np.abs(p_uv - p_t).max() < 1e-4
    no_uv = bvhs[method].intersect(o, d, uv=False)
    assert (no_uv.prim == got.prim).all() and (no_uv.u == 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_steps(sphere, method):
    mesh, bvhs = sphere
    o, d = rays.camera_rays(mesh, 16, 16)
    h = bvhs[method].intersect(o, d, return_steps=True)
    assert h.steps.shape == (len(o), 2)
    hit = h.prim >= 0
    assert (h.steps[hit, 0] >= 1).all() and (h.steps[hit, 1] >= 1).all()
    assert h.steps[:, 0].max() <= len(bvhs[method].nodes)


def test_axis_parallel_rays_on_box():
    """Axis-parallel rays (zero direction components), including rays that lie exactly in
    the planes of box faces and through edges and vertices of a closed box mesh."""
    import trimesh
    box = bvhcl.Mesh.from_trimesh(trimesh.creation.box(extents=(2, 2, 2)))
    bvh = bvhcl.build(box, method=METHODS[0])
    grid = np.array([-1.0, -0.5, 0.0, 0.5, 1.0], np.float32)
    X, Y = np.meshgrid(grid, grid)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    o_list, d_list = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            o = np.zeros((len(pts), 3), np.float32)
            others = [a for a in range(3) if a != axis]
            o[:, others] = pts
            o[:, axis] = -5 * sign
            d = np.zeros(3, np.float32)
            d[axis] = sign
            o_list.append(o)
            d_list.append(np.broadcast_to(d, o.shape))
    o, d = np.concatenate(o_list), np.concatenate(d_list)
    got = bvh.intersect(o, d)
    # every ray meets the closed box (interior, edges and corners alike) at t = 4
    assert (got.prim >= 0).all()
    assert np.allclose(got.t, 4.0)
    assert bvh.occluded(o, d).all()


@pytest.mark.parametrize("layout", ["binary", "wide4", "wide8", "empty"])
@pytest.mark.parametrize("bad", ["origin_nan", "direction_inf", "float64_overflow"])
def test_rays_with_nan_or_inf_are_refused_by_every_layout(layout, bad):
    """The trace kernels flag non-finite rays themselves (no host pass over the rays);
    the error names the array, the count and the first bad ray, as the host check did,
    for closest and any hit, and for trees with no nodes too (no kernel runs there)."""
    mesh = scenes.icosphere(2) if layout != "empty" else bvhcl.Mesh(
        np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))
    bvh = bvhcl.build(mesh, method="binned_sah")
    tree = bvh.collapse(int(layout[-1])) if layout.startswith("wide") else bvh
    o = np.zeros((300, 3), np.float64) - 3.0
    d = np.ones((300, 3), np.float64)
    name = "origins" if bad == "origin_nan" else "directions"
    arr = o if name == "origins" else d
    arr[[57, 200]] = {"origin_nan": np.nan, "direction_inf": np.inf,
                      "float64_overflow": 1e39}[bad]
    for query in (tree.intersect, tree.occluded):
        with pytest.raises(ValueError, match=rf"{name}: 2 rays have NaN or Inf .*first is ray 57"):
            query(o, d)
    good = tree.intersect(np.zeros((5, 3)) - 3.0, np.ones((5, 3)))   # and it still works
    assert (good.prim >= 0).all() == (layout != "empty")


def test_zero_direction_misses_and_bad_rays():
    bvh = bvhcl.build(scenes.icosphere(1), method=METHODS[0])
    h = bvh.intersect(np.zeros((2, 3)), np.zeros((2, 3)))
    assert (h.prim == -1).all() and np.isinf(h.t).all()
    with pytest.raises(ValueError, match=r"directions: 1 rays have NaN or Inf .*first is ray 1"):
        bvh.intersect(np.zeros((2, 3)), [[1, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(ValueError, match="origins: expected shape"):
        bvh.intersect(np.zeros((2, 4)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="same shape"):
        bvh.intersect(np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="tmax: expected a scalar or shape"):
        bvh.intersect(np.zeros((2, 3)), np.ones((2, 3)), tmax=np.ones(3))
    with pytest.raises(ValueError, match="tmin: is NaN"):
        bvh.occluded(np.zeros((2, 3)), np.ones((2, 3)), tmin=np.nan)
    # broadcasting one origin to many directions
    h = bvh.intersect([0, 0, 0], np.eye(3))
    assert (h.prim >= 0).all()


def test_float64_input_converted_once():
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    o, d = rays.random_rays(mesh, 500, seed=9)
    a = bvh.intersect(o.astype(np.float64), d.astype(np.float64))
    b = bvh.intersect(o, d)
    assert (a.prim == b.prim).all() and (a.t == b.t).all()


def test_hit_at_the_origin_is_plus_zero():
    """A ray starting on the triangle hits at t = +0 from either side (the sign flip of
    a back-facing determinant must not leak out as t = -0)."""
    mesh = bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    bvh = bvhcl.build(mesh, leaf_size=1)
    o = np.array([[0.25, 0.25, 0.0], [0.25, 0.25, 0.0]], np.float32)
    d = np.array([[0, 0, 1], [0, 0, -1]], np.float32)
    for tree in (bvh, bvh.collapse(4), bvh.collapse(8)):
        h = tree.intersect(o, d)
        assert (h.prim == 0).all() and (h.t == 0).all() and not np.signbit(h.t).any()


@pytest.mark.parametrize("size", [1e-19, 1e-20, 1e-21])
def test_subnormal_determinant_is_a_miss_in_every_layout(size):
    """Triangles so small that the watertight test's determinant nears or falls below
    FLT_MIN: where 1/det would overflow both traversals' leaf tests reject the triangle
    (tri_hit's |det| >= FLT_MIN; the 8-wide test once checked det != 0 only and reported
    a hit at t = inf), and they agree with Embree at every size."""
    s = np.float32(size)
    v = np.array([[-s, -s, 1], [s, -s, 1], [0, s, 1]], np.float32)
    mesh = bvhcl.Mesh(v, np.array([[0, 1, 2]]))
    bvh = bvhcl.build(mesh, method="binned_sah")
    o, d = np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32)
    want = EmbreeReference(mesh).intersect(o, d)
    for tree in (bvh, bvh.collapse(4), bvh.collapse(8)):
        for tmax in (np.inf, 10.0):
            h = tree.intersect(o, d, tmax=tmax)
            assert h.prim[0] == want.prim[0], (type(tree).__name__, tmax, h.t[0], h.prim[0])
            assert (h.prim[0] >= 0) == (h.t[0] < tmax) == bool(tree.occluded(o, d, tmax=tmax)[0])
            if h.prim[0] >= 0:
                assert h.t[0] == pytest.approx(1.0)
