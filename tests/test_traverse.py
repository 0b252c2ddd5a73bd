"""Query semantics: limits, any hit, barycentrics, steps, axis rays, bad rays."""
import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes
from bvhcl.reference import EmbreeReference, brute_force, compare_hits
from bvhcl.refit import changed_faces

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


@pytest.mark.parametrize("method", ["binned_sah", "lbvh"])
def test_negative_tmin_finds_hits_behind_the_origin(method):
    """tmin < 0 reaches hits behind the origin in every layout and both queries. The slab
    test widened a negative far distance away from 0, which shrank the interval: a flat
    box behind the origin (near = far) was never entered and every hit in a flat scene
    behind the rays was lost (reviewer's repro: a square at z = 0, ray up from z = 1,
    tmin = -10: t = inf instead of -1)."""
    rng = np.random.default_rng(3)
    flat = scenes.grid(16, 16)                                   # z = 0, x, y in [0, 1]
    o = np.column_stack([rng.uniform(0.01, 0.99, (400, 2)), rng.uniform(0.5, 3, 400)])
    o = o.astype(np.float32)
    d = np.broadcast_to(np.float32([0, 0, 1]), o.shape)
    closed = scenes.icosphere(3)                                  # from inside, looking out
    oc = rng.uniform(-0.3, 0.3, (400, 3)).astype(np.float32)
    dc = rng.normal(size=(400, 3))
    dc = (dc / np.linalg.norm(dc, axis=1, keepdims=True)).astype(np.float32)
    for mesh, oo, dd in ((flat, o, d), (closed, oc, dc)):
        want = brute_force(mesh, oo, dd, tmin=-10.0, tmax=0.0)
        sure = want.prim >= 0           # float64 Moeller-Trumbore can slip through an edge
        assert sure.mean() > 0.98
        bvh = bvhcl.build(mesh, method=method)
        trees = [(bvh, {})] + [(bvh.collapse(w, cm), {"packets": p}) for w in (4, 8)
                               for cm in ("sah", "greedy") for p in (True, False)]
        for tree, kw in trees:
            got = tree.intersect(oo, dd, tmin=-10.0, tmax=0.0, **kw)
            assert (got.prim >= 0).all(), (tree, kw)       # watertight: every ray hits
            assert (got.prim[sure] == want.prim[sure]).all(), (tree, kw)
            assert np.allclose(got.t[sure], want.t[sure], rtol=1e-5, atol=1e-6)
            assert tree.occluded(oo, dd, tmin=-10.0, tmax=0.0, **kw).all()
            if mesh is flat:            # the plane ahead of rays turned down is not behind
                assert (tree.intersect(oo, -dd, tmin=-10.0, tmax=0.0, **kw).prim == -1).all()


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
    with pytest.raises(ValueError, match="tmax: expected a real number or array, got None"):
        bvh.intersect(np.zeros((2, 3)), np.ones((2, 3)), tmax=None)
    # a Python int beyond int64 is a real number (numpy alone would make it an object)
    far = bvh.intersect(np.zeros((2, 3)), np.ones((2, 3)), tmax=2 ** 70)
    assert (far.prim == bvh.intersect(np.zeros((2, 3)), np.ones((2, 3))).prim).all()
    # ... but not one beyond float range (an unnamed OverflowError before)
    with pytest.raises(ValueError, match="tmin: an integer of 401 digits is beyond float"):
        bvh.intersect(np.zeros((2, 3)), np.ones((2, 3)), tmin=10 ** 400)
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
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bvh = bvhcl.build(mesh, method="binned_sah")
    # a build says so where 3 x the largest cross component (4 s^2) is below FLT_MIN,
    # in unscaled scenes too (until stop 25 only scaled ones were checked)
    said = [w for w in caught if "too small to be hit" in str(w.message)]
    assert len(said) == (4 * float(s) ** 2 * 3 < 2.0 ** -126), caught
    o, d = np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32)
    want = EmbreeReference(mesh).intersect(o, d)
    for tree in (bvh, bvh.collapse(4), bvh.collapse(8)):
        for tmax in (np.inf, 10.0):
            h = tree.intersect(o, d, tmax=tmax)
            assert h.prim[0] == want.prim[0], (type(tree).__name__, tmax, h.t[0], h.prim[0])
            assert (h.prim[0] >= 0) == (h.t[0] < tmax) == bool(tree.occluded(o, d, tmax=tmax)[0])
            if h.prim[0] >= 0:
                assert h.t[0] == pytest.approx(1.0)


def test_subnormal_direction_misses_in_every_layout():
    """A direction whose components are all zero or subnormal is a zero direction
    (check_rays' rule) on a device that keeps subnormals too: 1 / 1e-40 is inf, and the
    shear turned such a ray's hit into t = NaN. A tiny normal direction still hits."""
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh)
    o = np.array([[0, 0, -5.0]] * 4, np.float32)
    d = np.array([[0, 0, 1e-40], [0, 2e-39, 0], [1e-40, 1e-40, 1e-40], [0, 0, 1e-30]],
                 np.float32)
    for tree in (bvh, bvh.collapse(4), bvh.collapse(8)):
        h = tree.intersect(o, d)
        assert (h.prim[:3] == -1).all() and np.isinf(h.t[:3]).all()
        assert h.prim[3] >= 0 and h.t[3] == pytest.approx(brute_force(mesh, o[3:], d[3:]).t[0],
                                                           rel=1e-6)
        assert tree.occluded(o, d).tolist() == [False, False, False, True]


@pytest.mark.parametrize("scale, unit_dirs", [(1e25, False), (1e-25, False), (1e37, False),
                                              (1e15, True), (1e30, True), (1e36, True),
                                              (1e-30, True)])
def test_extreme_scene_scales_trace_like_float64(scale, unit_dirs, tmp_path):
    """Scenes far beyond 1e19 or below 1e-19 units (and, with unit directions, beyond
    1e13): the triangle test's products overflowed or vanished in mesh units and every
    ray missed; the device triangles are now stored times a power of two (tri_scale)
    and the rays scaled alike, exactly. Every layout, a refit, a partial refit and a
    saved tree agree with float64 brute force."""
    base = scenes.icosphere(2)
    mesh = bvhcl.Mesh(base.vertices.astype(np.float64) * scale, base.faces)
    rng = np.random.default_rng(11)
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (3 * scale * u).astype(np.float32)            # from 3 radii out, through the sphere
    d = rng.uniform(-0.5, 0.5, (3000, 3)) - 3 * u
    d = (d / np.linalg.norm(d, axis=1, keepdims=True) if unit_dirs else scale * d)
    d = d.astype(np.float32)
    bvh = bvhcl.build(mesh)
    assert bvh.tri_scale != 1.0
    want = brute_force(mesh, o, d)
    assert (want.prim >= 0).sum() > 1000

    def check(tree, m, want):
        got = tree.intersect(o, d)
        cmp = compare_hits(got, want)
        assert cmp["mismatches"] == 0, cmp
        assert cmp["max_rel_t_error"] < 1e-6
        hit = (got.prim >= 0) & (got.prim == want.prim)
        assert np.allclose(got.u[hit], want.u[hit], atol=1e-4)
        assert (tree.occluded(o, d) == (want.prim >= 0)).all()

    for tree in (bvh, bvh.collapse(4), bvh.collapse(8, "greedy")):
        check(tree, mesh, want)
    bvh.save(tmp_path / "t.npz")
    check(bvhcl.load(tmp_path / "t.npz"), mesh, want)
    moved = (mesh.vertices.astype(np.float64) * 1.25).astype(np.float32)
    want_moved = brute_force(bvhcl.Mesh(moved, mesh.faces), o, d)
    check(bvh.refit(moved), None, want_moved)
    wide = bvhcl.build(mesh).collapse(8)
    check(wide.refit(moved), None, want_moved)
    part = bvhcl.build(mesh)
    half = moved.copy()
    half[: len(half) // 2] = mesh.vertices[: len(half) // 2]
    part.refit(half, changed=changed_faces(mesh, half))
    check(part, None, brute_force(bvhcl.Mesh(half, mesh.faces), o, d))


def test_ordinary_scenes_keep_unscaled_triangles():
    assert bvhcl.build(scenes.icosphere(2)).tri_scale == 1.0
    m = scenes.icosphere(2)
    assert bvhcl.build(bvhcl.Mesh(m.vertices + np.float32(1e7), m.faces)).tri_scale == 1.0


def test_a_floor_far_larger_than_its_distance_decides_in_double():
    """A numerical review's case: a floor +-1e6 wide seen from height 1, a unit triangle
    0.03 above it on the ray. The watertight test's float T is a sum of the corners'
    distances along the ray, here 1e6 times t: its t erred by 6%, so the floor (t = 1)
    hid the triangle (t = 0.97), tmin = 0.95 lost the floor, and a tmax 1% past it lost
    21% of hits. Such tests now decide in double (ray.h t_coarse), in every layout, for
    closest and any hit; ordinary triangles keep the float decision."""
    L = 1e6
    floor = [[[-L, -L, 0], [L, -L, 0], [L, L, 0]], [[-L, -L, 0], [L, L, 0], [-L, L, 0]]]
    rng = np.random.default_rng(0)
    n = 2000
    o = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.ones(n)])
    d = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), np.zeros(n)]) - o
    d[:, 2] = -1
    o, d = o.astype(np.float32), d.astype(np.float32)       # the floor at t = 1 exactly
    z = 0.03                                               # a triangle above it, on ray 0
    p = o[0, :2].astype(np.float64) + (1 - z) * d[0, :2]
    small = [[[p[0] - 1, p[1] - 1, z], [p[0] + 1, p[1] - 1, z], [p[0], p[1] + 1, z]]]
    for tris, want_t0 in ((floor, 1.0), (floor + small, 0.97)):
        mesh = bvhcl.Mesh.from_triangles(np.array(tris, np.float32))
        bvh = bvhcl.build(mesh)
        for tree, kw in [(bvh, {})] + [(bvh.collapse(w), {"packets": p})
                                      for w in (4, 8) for p in (True, False)]:
            h = tree.intersect(o[:1], d[:1], **kw)
            assert h.t[0] == pytest.approx(want_t0, rel=1e-6), (len(tris), tree, kw)
            if len(tris) == 2:
                assert (tree.intersect(o, d, tmin=0.95, **kw).prim >= 0).all(), (tree, kw)
                assert (tree.intersect(o, d, tmax=1.01, **kw).prim >= 0).all(), (tree, kw)
                assert tree.occluded(o, d, tmax=1.01, **kw).all(), (tree, kw)
                assert not tree.occluded(o, d, tmax=0.99, **kw).any(), (tree, kw)
                assert not tree.occluded(o, d, tmin=1.01, **kw).any(), (tree, kw)


def test_float64_limits_keep_the_half_open_range():
    # t = 4 exactly; limits a hair above 4 in float64 round to 4 in float32 to nearest,
    # which let tmin = 4 + 1e-9 through and dropped tmax = 4 + 1e-9: rounded up, the
    # test tmin <= t < tmax holds as in float64
    mesh = bvhcl.Mesh([[0, 0, 4], [1, 0, 4], [0, 1, 4]], [[0, 1, 2]])
    o, d = [[0.25, 0.25, 0]], [[0, 0, 1]]
    for tree in (bvhcl.build(mesh, leaf_size=1),) + tuple(bvhcl.build(mesh, leaf_size=1).collapse(w)
                                                          for w in (4, 8)):
        assert tree.intersect(o, d).t[0] == 4.0
        assert tree.intersect(o, d, tmin=4 + 1e-9).prim[0] == -1
        assert tree.intersect(o, d, tmin=np.array([4 + 1e-9])).prim[0] == -1
        assert tree.intersect(o, d, tmax=4 + 1e-9).prim[0] == 0
        assert tree.intersect(o, d, tmax=np.array([4 + 1e-9])).prim[0] == 0
        assert not tree.occluded(o, d, tmin=4 + 1e-9)[0] and tree.occluded(o, d, tmax=4 + 1e-9)[0]
        assert tree.intersect(o, d, tmin=4.0).prim[0] == 0 and tree.intersect(o, d, tmax=4.0).prim[0] == -1


def test_scaled_scene_keeps_small_detail():
    # one triangle 1e20 away makes the scene huge; the unit sphere beside it must keep
    # its products normal (scaling the largest coordinate to ~1 lost every hit on it)
    sph = scenes.icosphere(2)
    far = 1e20
    V = np.vstack([sph.vertices, [[far, far, far], [1.5 * far, far, far], [far, 1.5 * far, far]]])
    F = np.vstack([sph.faces, [[len(sph.vertices), len(sph.vertices) + 1, len(sph.vertices) + 2]]])
    mesh = bvhcl.Mesh(V.astype(np.float64), F)
    o, d = rays.random_rays(sph, 2000, seed=5)
    want = brute_force(mesh, o, d)
    for method in ("binned_sah", "lbvh"):
        bvh = bvhcl.build(mesh, method=method)
        assert bvh.tri_scale < 1.0
        for tree in (bvh, bvh.collapse(8)):
            assert compare_hits(tree.intersect(o, d), want)["mismatches"] == 0


@pytest.mark.parametrize("far, lost", [(1e20, False), (1e22, False), (1e25, True), (1e30, True)])
def test_detail_lost_to_a_far_triangle_is_warned(far, lost):
    """Beyond float32's range for both (a unit sphere beside a triangle 1e25 away), the
    sphere cannot be hit in the scaled units: a RuntimeWarning says so, naming the faces;
    where the hits are all found, no warning."""
    import warnings
    sph = scenes.icosphere(2)
    V = np.vstack([sph.vertices, [[far, far, -far], [far, 0.9 * far, -far], [0.9 * far, far, -far]]])
    F = np.vstack([sph.faces, [[len(sph.vertices), len(sph.vertices) + 1, len(sph.vertices) + 2]]])
    mesh = bvhcl.Mesh(V.astype(np.float64), F)
    # the one-leaf path (no kernel: the host's test) on two of the sphere's faces
    few = bvhcl.Mesh(V.astype(np.float64), F[[0, 1, -1]])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bvh = bvhcl.build(mesh)
        bvhcl.build(few)
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    o, d = rays.random_rays(sph, 2000, seed=5)
    hits = (bvh.intersect(o, d).prim >= 0).sum()
    if lost:
        assert len(msgs) == 2 and hits == 0
        assert f"{sph.n_faces} of {mesh.n_faces} faces" in msgs[0] and "2 of 3 faces" in msgs[1]
        assert "(first: face 0)" in msgs[1]
        first = int(msgs[0].split("first: face ")[1].split(")")[0])   # a sphere face
        assert first < sph.n_faces
    else:
        assert msgs == [] and hits > 1000


@pytest.mark.parametrize("far, radius", [(1.0, 1e-20), (1e10, 1e-20), (1e30, 1e-30)])
def test_tiny_detail_lost_unscaled_or_to_underflow_is_warned(far, radius):
    """A numerical review's cases: a sphere of radius 1e-20 at the origin beside a unit
    triangle (tri_scale 1, which was never checked: 15 of 1000 rays from the centre hit,
    against 1000 in float64, without a word), the same beside a triangle 1e10 away, and
    a 1e-30 sphere beside one at 1e30, whose edges vanish in the scaled units (the check
    judged edges after scaling and took those faces for degenerate ones)."""
    import warnings
    sph = scenes.icosphere(2)
    big = np.array([[far, 0, 0], [far, far, 0], [far, 0, far]])
    V = np.vstack([sph.vertices.astype(np.float64) * radius, big])
    F = np.vstack([sph.faces, [[len(sph.vertices), len(sph.vertices) + 1, len(sph.vertices) + 2]]])
    mesh = bvhcl.Mesh(V, F)
    for method in ("lbvh", "binned_sah"):          # gathered in the builder / in finalize
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            bvh = bvhcl.build(mesh, method=method)
        msgs = _lost_warnings(caught)
        assert len(msgs) == 1 and f"{sph.n_faces} of {mesh.n_faces} faces" in msgs[0], msgs
        o = np.zeros((200, 3), np.float32)
        d = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
        prim = bvh.intersect(o, d).prim
        assert not ((prim >= 0) & (prim < sph.n_faces)).any()     # indeed lost


def _sphere_beside(far):
    sph = scenes.icosphere(2)
    V = np.vstack([sph.vertices, [[far, far, -far], [far, 0.9 * far, -far], [0.9 * far, far, -far]]])
    F = np.vstack([sph.faces, [[len(sph.vertices), len(sph.vertices) + 1, len(sph.vertices) + 2]]])
    return sph, V, F


def _lost_warnings(caught):
    return [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)
            and "too small to be hit" in str(w.message)]


@pytest.mark.parametrize("wide", [False, True])
def test_detail_lost_after_a_refit_or_a_load_is_warned(wide, tmp_path):
    """As build warns for faces too small to be hit in the scene's units, so do the
    first query after a refit into such units, a refit that shrinks faces in scaled
    units, and load: they lost the hits silently (found by a fuzz review)."""
    import warnings
    sph, V, F = _sphere_beside(1.0)
    tree = bvhcl.build(bvhcl.Mesh(V, F))
    tree = tree.collapse(8) if wide else tree
    o, d = rays.random_rays(sph, 500, seed=5)
    far = V.copy()
    far[-3:] = _sphere_beside(1e25)[1][-3:]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tree.refit(far.astype(np.float32))
        assert _lost_warnings(caught) == []             # reported by the next query
        tree.intersect(o, d)
        tree.intersect(o, d)                            # once per refit
    msgs = _lost_warnings(caught)
    assert len(msgs) == 1 and f"{sph.n_faces} of {len(F)} faces" in msgs[0], msgs
    assert caught[-1].filename == __file__
    tree.save(tmp_path / "t.npz")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bvhcl.load(tmp_path / "t.npz")
    assert len(_lost_warnings(caught)) == 1 and caught[-1].filename == __file__
    # same units, faces shrunk by a second refit: counted on the device
    small = bvhcl.build(bvhcl.Mesh(V, F)).collapse(8) if wide else bvhcl.build(bvhcl.Mesh(V, F))
    mid = V.copy()
    mid[-3:] = _sphere_beside(1e20)[1][-3:]            # scaled units, every face still hit
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        small.refit(mid.astype(np.float32))
        small.intersect(o, d)
        assert _lost_warnings(caught) == [] and small.tri_scale < 1.0
        shrunk = mid.copy()
        shrunk[: len(sph.vertices)] *= 1e-12             # the sphere, far below the units
        small.refit(shrunk.astype(np.float32))
        scale = small.tri_scale
        small.intersect(o * 1e-12, d)
        assert small.tri_scale == scale
    msgs = _lost_warnings(caught)
    assert len(msgs) == 1 and f"{sph.n_faces} of {len(F)} faces" in msgs[0], msgs


@pytest.mark.parametrize("wide", [False, True])
def test_load_takes_the_units_from_the_mesh_not_a_loose_root_box(wide, tmp_path):
    """A saved root box grown to 1e30 (it contains the tree) picked units in which every
    ray missed: validate refuses a box looser than its contents' bounds (beyond a few
    ulps of rounding, which the contract allows), so load does, and load takes the
    units from the mesh anyway."""
    mesh = scenes.icosphere(3)
    tree = bvhcl.build(mesh)
    tree = tree.collapse(8) if wide else tree
    tree.save(tmp_path / "t.npz")
    with np.load(tmp_path / "t.npz") as z:
        data = {k: z[k] for k in z.files}
    original = data["nodes"]
    nodes = original.copy()
    if wide:
        used = nodes[0]["count"] > 0
        used |= nodes[0]["child"] != 0xFFFFFFFF
        for a in ("lo_x", "lo_y", "lo_z"):
            nodes[0][a][used] = -1e30
    else:
        nodes[0]["lo"] = -1e30
    data["nodes"] = nodes
    np.savez(tmp_path / "loose.npz", **data)
    with pytest.raises(ValueError, match="node 0.*looser than its contents"):
        bvhcl.load(tmp_path / "loose.npz")
    # a few ulps of outward rounding load, in the mesh's units
    nodes = original.copy()
    if wide:
        nodes[0]["lo_x"][used] = np.nextafter(nodes[0]["lo_x"][used], np.float32(-np.inf))
    else:
        nodes[0]["lo"] = np.nextafter(nodes[0]["lo"], np.float32(-np.inf))
    data["nodes"] = nodes
    np.savez(tmp_path / "rounded.npz", **data)
    o, d = rays.random_rays(mesh, 500, seed=2)
    loaded = bvhcl.load(tmp_path / "rounded.npz")
    assert loaded.tri_scale == 1.0
    assert compare_hits(loaded.intersect(o, d), brute_force(mesh, o, d))["mismatches"] == 0


@pytest.mark.parametrize("start, end", [(1e25, 1.0), (1.0, 1e25), (1e-25, 1.0)])
def test_triangle_units_follow_refits(start, end, tmp_path):
    # a refit across 2^+-40 units: the triangles are rebuilt in the new root box's units
    # at the next query, so the refitted tree answers as its saved copy and a fresh build
    base = scenes.icosphere(2)
    mesh = bvhcl.Mesh(base.vertices.astype(np.float64) * start, base.faces)
    moved = (base.vertices.astype(np.float64) * end).astype(np.float32)
    rng = np.random.default_rng(3)
    u = rng.normal(size=(500, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (3 * end * u).astype(np.float32)
    d = (end * (rng.uniform(-0.5, 0.5, (500, 3)) - 3 * u)).astype(np.float32)
    want = brute_force(bvhcl.Mesh(moved, base.faces), o, d)
    assert (want.prim >= 0).sum() > 300
    trees = [bvhcl.build(mesh), bvhcl.build(mesh).collapse(8)]
    for tree in trees:
        tree.refit(moved)
    for tree in trees:
        got = tree.intersect(o, d)
        assert compare_hits(got, want)["mismatches"] == 0, type(tree).__name__
        tree.save(tmp_path / "t.npz")
        assert compare_hits(bvhcl.load(tmp_path / "t.npz").intersect(o, d), want)["mismatches"] == 0


@pytest.mark.parametrize("wide", [False, True])
def test_partial_refit_across_units(wide):
    # two unit spheres; a partial refit moves the second 1e15 out (only its faces
    # listed): the root box crosses 2^40 and the next query rebuilds the units
    a, b = scenes.icosphere(2), scenes.icosphere(2)
    V = np.vstack([a.vertices, b.vertices + np.float32(4)]).astype(np.float64)
    F = np.vstack([a.faces, b.faces + len(a.vertices)])
    mesh = bvhcl.Mesh(V, F)
    tree = bvhcl.build(mesh)
    tree = tree.collapse(8) if wide else tree
    assert tree.tri_scale == 1.0
    moved = V.copy()
    moved[len(a.vertices):] = b.vertices.astype(np.float64) * 1e15
    moved = moved.astype(np.float32)
    tree.refit(moved, changed=np.arange(a.n_faces, 2 * a.n_faces))
    o, d = rays.random_rays(a, 2000, seed=9)        # at the sphere that stayed
    want = brute_force(bvhcl.Mesh(moved, F), o, d)
    assert compare_hits(tree.intersect(o, d), want)["mismatches"] == 0
    assert tree.tri_scale < 1.0
