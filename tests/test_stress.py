"""Numerical stress (bvhcl.stress): every builder and layout on adversarial scenes and
ray sets, watertightness at vertices and edges, t precision, and bad rays."""
import numpy as np
import pytest

import bvhcl
from bvhcl import scenes, stress
from bvhcl.reference import EmbreeReference

from helpers import check_contract

METHODS = bvhcl.methods()
CASES = {c.name: c for c in stress.cases(small=True)}


def trees(mesh, method):
    """The binary BVH and every wide layout bvhcl has (bvh.collapse(4), (8))."""
    bvh = bvhcl.build(mesh, method=method)
    out = []
    for name, tree in stress.layouts(bvh):
        assert not isinstance(tree, Exception), f"{name}: {tree}"
        out.append((name, tree))
    return bvh, out


@pytest.mark.parametrize("case", list(CASES))
def test_stress_case(case):
    """Every builder x layout: builds, validates, no ray wrong beyond float32
    conditioning where Embree disagrees, and 0 watertight misses on closed scenes."""
    c = CASES[case]
    rows = stress.run_case(c, METHODS, n_rays=2000, wt_rays=20_000)
    assert rows, "scene not made"
    for r in rows:
        assert r.built == "yes" and r.valid == "yes", (r.method, r.layout, r.error)
        assert r.bvhcl_wrong == 0, (r.method, r.layout, r.bvhcl_wrong)
        if c.closed:
            assert r.wt_rays > 10_000 and r.wt_miss == 0, (r.method, r.layout, r.wt_miss)
        assert np.isfinite(r.ulp_median) and r.ulp_median <= 1.0, (r.method, r.layout)


@pytest.mark.parametrize("method", METHODS)
def test_watertight_200k(method):
    """200k rays from inside closed meshes, aimed exactly at vertices and edge points."""
    meshes = [scenes.icosphere(4), stress.offset_sphere(1e5, 3), stress.boxes(3)]
    for mesh in meshes:
        o, d = stress.watertight_rays(mesh, 200_000 // len(meshes), seed=7)
        assert len(o) > 60_000
        _, ts = trees(mesh, method)
        for name, tree in ts:
            miss = int((tree.intersect(o, d).prim < 0).sum())
            assert miss == 0, f"{name}: {miss} misses"


@pytest.mark.parametrize("method", METHODS)
def test_identical_100k_bounded_depth(method):
    mesh = stress.identical_tris(100_000)
    bvh = bvhcl.build(mesh, method=method)
    bvh.validate()
    assert bvh.depth <= 64, bvh.depth
    hits = bvh.intersect([[0.2, 0.2, -1.0]], [[0.0, 0.0, 1.0]])
    assert hits.prim[0] >= 0 and abs(hits.t[0] - 1.1) < 1e-5   # plane z = y / 2


@pytest.mark.parametrize("method", METHODS)
def test_flat_and_tiny_scenes(method):
    for mesh in (stress.flat(8), stress.identical_tris(3),
                 bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])):
        bvh = bvhcl.build(mesh, method=method)
        bvh.validate()
        check_contract(bvh, mesh)


def test_precision_distribution():
    """t against the float64 re-intersection of the same primitive, camera + random rays
    on an icosphere 1e5 from the origin and at scale 1: median <= 1 ulp, p99 small."""
    from bvhcl import rays
    for mesh in (scenes.icosphere(4), stress.offset_sphere(1e5, 3)):
        bvh = bvhcl.build(mesh, method=METHODS[0])
        o, d = rays.inward_rays(mesh, 20_000, seed=2)
        hits = bvh.intersect(o, d)
        ulp = stress.ulp_errors(hits.t, stress.reintersect64(mesh, o, d, hits.prim))
        assert len(ulp) > 5000
        assert np.median(ulp) <= 1.0 and np.percentile(ulp, 99) <= 16, np.percentile(ulp, [50, 99])


def test_t_correctly_rounded_near_a_large_triangle():
    """Rays from just above a floor 2000 wide hit it at t ~ 1 while its corners are
    ~1000 away: the watertight test's float32 t was off by up to 6e4 ulps there (Embree
    ~12); with fp64 the closest hit's t is re-derived from the plane (ray.h refine_t)
    and is within half an ulp of the float64 t, in every layout."""
    if not bvhcl.get_device().has_fp64:
        pytest.skip("refine_t needs cl_khr_fp64")
    from bvhcl import rays
    mesh = stress.big_floor(1e3, 2)
    o, d = rays.random_rays(mesh, 20_000, seed=5)
    _, ts = trees(mesh, METHODS[0])
    for name, tree in ts:
        hits = tree.intersect(o, d)
        assert (hits.prim <= 1).sum() > 5000             # the floor is faces 0 and 1
        ulp = stress.ulp_errors(hits.t, stress.reintersect64(mesh, o, d, hits.prim))
        assert ulp.max() <= 0.5 + 1e-9, (name, ulp.max())
        assert (hits.t >= 0).all()


def test_refined_t_keeps_the_contract():
    """refine_t's edge cases: t stays in [tmin, tmax) when tmin/tmax sit on the exact
    hit distance, a ray starting on a vertex reports t = 0, and an edge-on triangle
    (plane normal . direction exactly 0 in double) never gives an infinite t, even
    with tmin = -inf."""
    from bvhcl import rays
    from bvhcl.reference import brute_force
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    o, d = rays.random_rays(mesh, 4000, seed=3)
    bf = brute_force(mesh, o, d)
    ok = bf.prim >= 0
    o, d = o[ok], d[ok]
    edge = stress.reintersect64(mesh, o, d, bf.prim[ok]).astype(np.float32)
    for k in (-1, 0, 1):
        e = edge.copy()
        for _ in range(abs(k)):
            e = np.nextafter(e, np.float32(np.inf if k > 0 else -np.inf))
        h = bvh.intersect(o, d, tmax=e)
        assert (h.t[h.prim >= 0] < e[h.prim >= 0]).all(), k
        h = bvh.intersect(o, d, tmin=e)
        assert (h.t[h.prim >= 0] >= e[h.prim >= 0]).all(), k
    rng = np.random.default_rng(1)
    tris = rng.uniform(-1, 1, (200, 3, 3)).astype(np.float32) + \
        (np.arange(200)[:, None, None] * 3.0).astype(np.float32)
    own = bvhcl.build(bvhcl.Mesh.from_triangles(tris), method=METHODS[0])
    for v in range(3):
        start = tris[:, v].copy()
        toward = (tris.mean(axis=1) - start + rng.normal(0, 0.3, (200, 3))).astype(np.float32)
        h = own.intersect(start, toward)
        mine = h.prim == np.arange(200)
        assert mine.sum() > 150 and (h.t[mine] == 0).all(), v
    # (y, z) of every corner on the line y = 3 z, rays along +x in that plane
    z = rng.integers(-64, 64, (500, 3)).astype(np.float64) / 16
    x = rng.uniform(-1, 1, (500, 3)) + (np.arange(500) * 10.0)[:, None]
    flat_on = bvhcl.build(bvhcl.Mesh.from_triangles(np.stack([x, 3 * z, z], axis=-1)),
                          method=METHODS[0])
    oz = rng.uniform(z.min(axis=1), z.max(axis=1)).astype(np.float32)
    start = np.stack([np.arange(500) * 10.0 - 5.0,
                      3 * oz.astype(np.float64) + rng.normal(0, 1e-7, 500), oz], 1).astype(np.float32)
    along = np.tile(np.float32([1, 0, 0]), (500, 1))
    for tmin in (0.0, -np.inf):
        h = flat_on.intersect(start, along, tmin=tmin, tmax=8.0)
        assert np.isfinite(h.t[h.prim >= 0]).all(), tmin


@pytest.mark.parametrize("method", METHODS)
def test_ray_sets_against_embree(method):
    """Axis-parallel, long, on-surface (tmin) and tmin > tmax rays on a closed sphere."""
    mesh = scenes.icosphere(3)
    ref = EmbreeReference(mesh)
    _, ts = trees(mesh, method)
    sets = {
        "axis": (*stress.axis_parallel_rays(mesh, 3000, seed=3), 0.0, np.inf),
        "long": (*stress.long_rays(mesh, 1000, seed=3), 0.0, np.inf),
        "surface": stress.surface_rays(mesh, 2000, seed=3),
    }
    for name, tree in ts:
        for k, (o, d, tmin, tmax) in sets.items():
            hits = tree.intersect(o, d, tmin, tmax)
            want = ref.intersect(o, d, tmin, tmax)
            bad = np.flatnonzero(~stress.agree_mask(hits, want))
            s = stress.settle(mesh, o, d, tmin, tmax, hits, want, bad)
            assert s["bvhcl_wrong"] == 0, (name, k, s["bvhcl_wrong"])
            if k == "surface":    # leaving a closed convex surface from outside: never hits
                assert (hits.prim < 0).mean() > 0.3
        o, d, tmin, tmax = stress.tmin_greater_than_tmax(mesh, 300)
        assert (tree.intersect(o, d, tmin, tmax).prim < 0).all()
        assert not tree.occluded(o, d, tmin, tmax).any()


def test_direction_scale_invariance():
    """t is in units of |direction|: scaling directions by 1e-10..1e10 scales t by the
    inverse and keeps the primitive (no overflow, underflow or NaN in the setup)."""
    from bvhcl import rays
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    o, d = rays.inward_rays(mesh, 2000, seed=4)
    base = bvh.intersect(o, d)
    for s in (1e-10, 1e-3, 1e3, 1e10):
        h = bvh.intersect(o, (d * s).astype(np.float32))
        same = (h.prim == base.prim)
        assert same.mean() > 0.999
        hit = same & (base.prim >= 0)
        np.testing.assert_allclose(h.t[hit] * s, base.t[hit], rtol=1e-5)


def test_bad_rays():
    mesh = scenes.icosphere(1)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    o, d = np.zeros((4, 3)), np.ones((4, 3))
    for bad, what in [(dict(origins=np.array([[np.nan, 0, 0]] * 4)), "origins"),
                      (dict(directions=np.array([[np.inf, 0, 0]] * 4)), "directions"),
                      (dict(directions=np.full((4, 3), 1e39)), "directions"),
                      (dict(origins=np.zeros((5, 3))), "same shape"),
                      (dict(origins=np.zeros((4, 2))), "origins"),
                      (dict(origins=[[0, 0], [0, 0, 0]]), "origins"),
                      (dict(tmin=np.nan), "tmin"), (dict(tmax=[1.0, 2.0]), "tmax"),
                      (dict(tmin="abc"), "tmin"), (dict(tmax=1j), "tmax"),
                      (dict(tmin=np.array([0, np.nan, 0, 0])), "tmin")]:
        kw = dict(origins=o, directions=d, tmin=0.0, tmax=np.inf)
        kw.update(bad)
        for fn in (bvh.intersect, bvh.occluded):
            with pytest.raises(ValueError, match=what):
                fn(kw["origins"], kw["directions"], kw["tmin"], kw["tmax"])
    # zero-length (and subnormal) directions: a documented miss, never NaN
    for z in (0.0, 1e-45):
        h = bvh.intersect(o, np.full((4, 3), z))
        assert (h.prim == -1).all() and np.isinf(h.t).all()
        assert not bvh.occluded(o, np.full((4, 3), z)).any()


def test_stress_cli_main(capsys):
    code = stress.main(["--small", "--cases", "boxes,flat", "--methods", METHODS[0],
                        "--rays", "800", "--watertight-rays", "5000"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "| boxes |" in out and "| flat |" in out and "watertight" in out
    with pytest.raises(SystemExit):
        stress.main(["--cases", "nope"])
