"""Packet traversal of wide trees (kernels/traverse_packet.cl, the default of
WideBVH.intersect / occluded for rays that wide.coherent() finds coherent): 8
consecutive rays per work-item. Checked against the single-ray traversal
(packets=False) ray for ray, and against Embree or brute force, on coherent rays (where
packets run as packets) and on packets whose rays disagree (where they go alone), with
tail packets, per-ray limits, bad rays in a packet, rays through edges and vertices,
extreme rays and scaled scenes."""
import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes
from bvhcl.reference import EmbreeReference, brute_force, compare_hits

from helpers import check_rays, nested_triangles

WIDTHS = [4, 8]


@pytest.fixture
def always_packets(monkeypatch):
    """The packet kernel for every query, incoherent rays too (whose packets then go
    ray by ray inside it)."""
    monkeypatch.setattr(bvhcl.wide, "coherent", lambda d: True)


def same_as_single(tree, o, d, tmin=0.0, tmax=np.inf, exact=False):
    """Packets against single rays: the same hits up to ties at equal t (compare_hits;
    a tie's reported t is its triangle's refined t, so tied triangles may differ in the
    last digits), bit-identical t, u, v where the triangle is the same; any hit
    identical. exact: the same triangle for every ray (ties within a leaf and between
    leaves met in the same order)."""
    a = tree.intersect(o, d, tmin, tmax)
    b = tree.intersect(o, d, tmin, tmax, packets=False)
    cmp = compare_hits(a, b, rtol=1e-6)
    assert cmp["mismatches"] == 0, cmp
    same = a.prim == b.prim
    assert same.all() or not exact, np.flatnonzero(~same)[:10]
    assert np.array_equal(a.t[same], b.t[same])
    assert np.array_equal(a.u[same], b.u[same]) and np.array_equal(a.v[same], b.v[same])
    assert (a.prim[~same] >= 0).all()
    occ = tree.occluded(o, d, tmin, tmax)
    assert (occ == tree.occluded(o, d, tmin, tmax, packets=False)).all()
    return a


def slivers():
    rng = np.random.default_rng(3)
    a = rng.uniform(-1, 1, (400, 3))
    tri = np.stack([a, a + [2.0, 0, 0], a + [2.0, 1e-4, 1e-4]], 1)
    return bvhcl.Mesh.from_triangles(tri)


SCENES = {
    "sphere": lambda: scenes.icosphere(3),
    "default": scenes.default_scene,
    "flat_grid": lambda: scenes.grid(24, 24),
    "identical": lambda: scenes.identical(300),
    "offset_1e6": lambda: scenes.offset(scenes.icosphere(2), 1e6),
    "one_triangle": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]),
    "slivers": slivers,
    "nested": lambda: nested_triangles(300, 1.01),
    "huge_1e25": lambda: bvhcl.Mesh(scenes.icosphere(2).vertices.astype(np.float64) * 1e25,
                                    scenes.icosphere(2).faces),
}


@pytest.mark.parametrize("width", WIDTHS)
@pytest.mark.parametrize("scene", ["sphere", "flat_grid", "identical", "offset_1e6", "huge_1e25"])
def test_incoherent_rays_in_the_packet_kernel(scene, width, always_packets):
    mesh = SCENES[scene]()
    tree = bvhcl.build(mesh).collapse(width)
    make = rays.inward_rays if scene.startswith("offset") else rays.random_rays
    o, d = make(mesh, 1500, seed=4)
    hits = same_as_single(tree, o, d)
    assert compare_hits(hits, brute_force(mesh, o, d))["mismatches"] == 0


@pytest.mark.parametrize("width", WIDTHS)
@pytest.mark.parametrize("scene", list(SCENES))
def test_camera_rays_as_packets(scene, width):
    """A camera's rays (37 x 29: rows that do not end on a packet boundary, and a last
    partial packet) and their shadow rays: packets give the single-ray traversal's hits
    and Embree's (brute force for small scenes)."""
    mesh = SCENES[scene]()
    bvh = bvhcl.build(mesh)
    tree = bvh.collapse(width)
    o, d = rays.camera_rays(mesh, 37, 29)
    hits = same_as_single(tree, o, d, exact=scene == "identical")
    brute = mesh.n_faces <= 2000
    ref = None if brute else EmbreeReference(mesh)
    check_rays(tree, mesh, o, d, ref=ref, brute=brute)
    if (hits.prim >= 0).any():
        so, sd, tmin, tmax = rays.shadow_rays(mesh, hits.t, o, d)
        same_as_single(tree, so, sd, tmin, tmax)
        check_rays(tree, mesh, so, sd, ref=ref, tmin=tmin, tmax=tmax, brute=brute)


def test_no_packets_on_a_gpu(monkeypatch):
    """On a GPU device the single-ray kernel runs whatever the rays (its per-ray step
    counts are the single-ray walk's)."""
    mesh = scenes.icosphere(3)
    tree = bvhcl.build(mesh).collapse(8)
    o, d = rays.camera_rays(mesh, 32, 32)
    single = tree.intersect(o, d, return_steps=True, packets=False)
    assert not np.array_equal(tree.intersect(o, d, return_steps=True).steps, single.steps)
    monkeypatch.setattr(bvhcl.get_device(), "is_gpu", True)
    assert np.array_equal(tree.intersect(o, d, return_steps=True).steps, single.steps)


def test_coherent_rays_are_told_apart():
    mesh = scenes.icosphere(3)
    assert bvhcl.wide.coherent(rays.camera_rays(mesh, 64, 64)[1])
    assert not bvhcl.wide.coherent(rays.random_rays(mesh, 4096, seed=1)[1])
    assert bvhcl.wide.coherent(rays.random_rays(mesh, 7, seed=1)[1])     # one packet
    d = np.tile([[1.0, 2.0, -3.0]], (800, 1))
    assert bvhcl.wide.coherent(d)
    d[::8, 0] = -1.0                               # every packet has one ray apart
    assert not bvhcl.wide.coherent(d)


@pytest.mark.parametrize("width", WIDTHS)
def test_packets_run_as_packets_on_camera_rays(width, always_packets):
    """Camera rays run as packets (the node visits counted per ray are the packet's,
    so they differ from the single-ray walk's); random ones, forced into the packet
    kernel, go ray by ray (the same counts as the single-ray walk)."""
    mesh = scenes.icosphere(4)
    tree = bvhcl.build(mesh).collapse(width)
    o, d = rays.camera_rays(mesh, 64, 64)
    a = tree.intersect(o, d, return_steps=True)
    b = tree.intersect(o, d, return_steps=True, packets=False)
    assert (a.steps[:, 0] != b.steps[:, 0]).any()
    assert (a.steps[a.prim >= 0, 0] > 0).all()
    ro, rd = rays.random_rays(mesh, 4000, seed=5)
    a = same_as_single(tree, ro, rd)
    a = tree.intersect(ro, rd, return_steps=True)
    b = tree.intersect(ro, rd, return_steps=True, packets=False)
    uniform = np.zeros(len(ro), bool)      # packets whose rays agree in signs and axis
    sig = np.concatenate([rd < 0, np.abs(rd).argmax(1)[:, None]], 1)
    for p in range(0, len(ro) - 7, 8):
        uniform[p:p + 8] = (sig[p:p + 8] == sig[p]).all()
    assert np.array_equal(a.steps[~uniform], b.steps[~uniform])


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 9, 15, 16, 17, 63])
def test_partial_packets(n, always_packets):
    mesh = scenes.icosphere(3)
    tree = bvhcl.build(mesh).collapse(8)
    o, d = rays.camera_rays(mesh, 16, 8)
    same_as_single(tree, o[:n], d[:n])
    h = tree.intersect(o[:n], d[:n])
    want = brute_force(mesh, o[:n], d[:n])
    assert compare_hits(h, want)["mismatches"] == 0


def test_mixed_lanes_in_one_packet(always_packets):
    """Packets that hold rays with zero direction (miss), per-ray tmin / tmax (some
    cut before their hit), a ray of another octant (the packet goes ray by ray) and rays
    along the axes (infinite inverse components)."""
    mesh = scenes.icosphere(3)
    tree = bvhcl.build(mesh).collapse(8)
    o, d = rays.camera_rays(mesh, 16, 16)
    o, d = o.copy(), d.copy()
    d[3] = 0.0                                   # zero direction
    d[13] = -d[13]                               # another octant in packet 1
    d[40:48] = [0.0, 0.0, 1.0]                   # along +z ...
    o[40:48] = [[0.01 * k, 0.02, -3.0] for k in range(8)]
    d[48:56] = [-1.0, 0.0, 0.0]                  # ... and -x, from outside
    o[48:56] = [[3.0, 0.01 * k, -0.05] for k in range(8)]
    ref = brute_force(mesh, o, d)
    tmax = np.full(len(o), np.inf, np.float32)
    tmax[64:72] = np.where(np.arange(8) % 2 == 0, 0.5 * ref.t[64:72], np.inf)
    tmin = np.zeros(len(o), np.float32)
    tmin[80:88] = np.where(np.arange(8) % 3 == 0, ref.t[80:88] + 1e-3, 0.0)
    h = same_as_single(tree, o, d, tmin, tmax)
    assert h.prim[3] == -1 and np.isinf(h.t[3])
    assert (h.prim[40:56] >= 0).all()
    want = brute_force(mesh, o, d, tmin, tmax)
    assert compare_hits(h, want)["mismatches"] == 0
    assert (h.prim[64:72:2] == -1).all()


@pytest.mark.parametrize("width", WIDTHS)
def test_per_ray_limits_in_packets(width, always_packets):
    """Per-ray tmin / tmax that differ lane by lane inside packets that run as packets
    (their rays agree in direction and all hit)."""
    mesh = scenes.icosphere(3)
    tree = bvhcl.build(mesh).collapse(width)
    o, d = rays.camera_rays(mesh, 32, 32)
    ref = brute_force(mesh, o, d)
    sig = np.concatenate([d < 0, np.abs(d).argmax(1)[:, None]], 1).reshape(-1, 8, 4)
    whole = (sig == sig[:, :1]).all((1, 2)) & (ref.prim.reshape(-1, 8) >= 0).all(1)
    assert whole.sum() >= 10
    in_whole = np.repeat(whole, 8)
    lane = np.tile(np.arange(8), len(o) // 8)
    tmin = np.where(in_whole & (lane % 2 == 0), 1.5 * ref.t, 0.0).astype(np.float32)
    tmax = np.where(in_whole & (lane % 3 == 1), 0.5 * ref.t, np.inf).astype(np.float32)
    for lo, hi in ((tmin, np.inf), (0.0, tmax), (tmin, tmax)):
        h = same_as_single(tree, o, d, lo, hi)
        want = brute_force(mesh, o, d, lo, hi)
        assert compare_hits(h, want)["mismatches"] == 0
        assert (tree.occluded(o, d, lo, hi) == (want.prim >= 0)).all()


@pytest.mark.parametrize("case", ["t_overflows", "tiny_direction"])
def test_extreme_rays_agree_in_every_traversal(case, always_packets):
    """A hit whose t rounds to inf (a triangle ~1e8 units away along a direction of
    2^-100) is a hit in every traversal (the packet kernel once dropped it), and a
    direction so small that the watertight test's T is inf - inf = NaN is a miss in
    every traversal (NaN once passed the t range test: leaf_hit then named a triangle
    past the leaf, prim_ids read out of bounds)."""
    if case == "t_overflows":
        z = float(np.finfo(np.float32).max / np.float32(2.0 ** 100))
        mesh = bvhcl.Mesh.from_triangles(np.array([[[0, 0, z], [1, 0, z], [0, 1, z]]]))
        xy = np.random.default_rng(0).uniform(0.05, 0.45, (200, 2))
        o = np.c_[xy, np.zeros(len(xy))].astype(np.float32)
        d = np.tile(np.array([[0, 0, 2.0 ** -100]], np.float32), (len(o), 1))
    else:
        tri = [[[0, 0, -1e4], [1, 0, 1e4], [0, 1, 1e4]]]
        tri += [[[5 + k, 5, 0], [6 + k, 5, 0], [5 + k, 6, 0]] for k in range(5)]
        mesh = bvhcl.Mesh.from_triangles(np.array(tri, np.float64))
        o = np.tile(np.array([[0.3, 0.3, 0.0]], np.float32), (24, 1))
        o[:, 0] += np.arange(24, dtype=np.float32) * 0.01
        d = np.tile(np.array([[0, 0, 1e-35]], np.float32), (len(o), 1))
    bvh = bvhcl.build(mesh)
    answers = [bvh.intersect(o, d)]
    for width in WIDTHS:
        answers += [bvh.collapse(width).intersect(o, d, packets=p) for p in (True, False)]
    for h in answers:
        assert ((h.prim == -1) | ((h.prim >= 0) & (h.prim < mesh.n_faces))).all()
        assert (h.prim == answers[0].prim).all()
    hit = (answers[0].prim >= 0).mean()       # some T overflow to inf: misses, alike
    assert hit > 0.8 if case == "t_overflows" else hit == 0
    for width in WIDTHS:
        wide = bvh.collapse(width)
        assert (wide.occluded(o, d) == (answers[0].prim >= 0)).all()


def test_bad_ray_in_a_packet_is_refused(always_packets):
    mesh = scenes.icosphere(2)
    tree = bvhcl.build(mesh).collapse(8)
    o, d = rays.camera_rays(mesh, 8, 8)
    d = d.copy()
    d[21] = np.nan
    for query in (tree.intersect, tree.occluded):
        with pytest.raises(ValueError, match=r"directions: 1 rays have NaN or Inf .*first is ray 21"):
            query(o, d)


@pytest.mark.parametrize("width", WIDTHS)
def test_rays_through_vertices_and_edges(width):
    """A closed box of two triangles a face, and a flat grid: orthographic packets
    aimed exactly at vertices, edge points and face centres, along the axes and
    diagonally; watertight: every ray hits (no crack between triangles), as single rays
    and brute force do."""
    import trimesh
    box = bvhcl.Mesh.from_trimesh(trimesh.creation.box(extents=(2, 2, 2)))
    g = np.linspace(-1.0, 1.0, 9, dtype=np.float32)          # vertices, edges, centres
    X, Y = np.meshgrid(g, g)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    for mesh, o, d in (
            (box, np.c_[pts, np.full(len(pts), -4.0)], np.array([0.0, 0.0, 1.0])),
            (box, np.c_[pts[:, 0], np.full(len(pts), 4.0), pts[:, 1]], np.array([0.0, -1.0, 0.0])),
            (box, np.c_[pts, np.full(len(pts), -4.0)] - [2.0, 2.0, 0.0], np.array([0.5, 0.5, 1.0]))):
        o = o.astype(np.float32)
        d = np.broadcast_to(d, o.shape).astype(np.float32)
        tree = bvhcl.build(mesh, leaf_size=1, max_leaf_size=1).collapse(width)
        h = same_as_single(tree, o, d)
        assert (h.prim >= 0).all()
        assert compare_hits(h, brute_force(mesh, o, d))["mismatches"] == 0
    grid = scenes.grid(8, 8)
    lo, hi = grid.vertices.min(0), grid.vertices.max(0)
    gx = np.linspace(lo[0], hi[0], 17, dtype=np.float32)[1:-1]
    gy = np.linspace(lo[1], hi[1], 17, dtype=np.float32)[1:-1]
    X, Y = np.meshgrid(gx, gy)
    o = np.stack([X.ravel(), Y.ravel(), np.ones(X.size)], 1).astype(np.float32)
    d = np.broadcast_to(np.array([0, 0, -1], np.float32), o.shape)
    tree = bvhcl.build(grid, leaf_size=1, max_leaf_size=1).collapse(width)
    h = same_as_single(tree, o, d)
    assert (h.prim >= 0).all() and np.allclose(h.t, 1.0 - grid.vertices[0, 2])


def test_real_mesh_packets():
    from helpers import real_mesh_path
    path = real_mesh_path("stanford_bunny")
    if path is None:
        pytest.skip("stanford_bunny not in the shared meshes")
    mesh = bvhcl.Mesh.load(path)
    tree = bvhcl.build(mesh).collapse(8)
    o, d = rays.camera_rays(mesh, 96, 96)
    hits = same_as_single(tree, o, d)
    check_rays(tree, mesh, o, d)
    so, sd, tmin, tmax = rays.shadow_rays(mesh, hits.t, o, d)
    same_as_single(tree, so, sd, tmin, tmax)



@pytest.mark.parametrize("bad", [0, -1, 64.0, None, "64", True, 10 ** 6])
def test_local_size_checked(bad):
    """local_size: an integer in [1, the device's largest work-group], named when not."""
    wide = bvhcl.build(scenes.icosphere(1)).collapse(8)
    o, d = np.zeros((4, 3), np.float32), np.ones((4, 3), np.float32)
    for query in (wide.intersect, wide.occluded):
        with pytest.raises(ValueError, match="local_size"):
            query(o, d, local_size=bad)


@pytest.mark.parametrize("bad", [513, 3072, 4096])
def test_local_size_at_most_512_on_a_cpu(bad):
    """PoCL keeps a work-group's traversal state on one thread's stack: the packet kernel
    at 3072 work-items (4096 is the device's reported limit) overflowed it and crashed."""
    if not bvhcl.get_device(None).is_cpu:
        pytest.skip("the cap is for CPU devices")
    wide = bvhcl.build(scenes.icosphere(1)).collapse(8)
    o, d = rays.camera_rays(scenes.icosphere(1), 32, 32)       # coherent: the packet kernel
    for query in (wide.intersect, wide.occluded):
        with pytest.raises(ValueError, match="local_size.*512"):
            query(o, d, local_size=bad)


@pytest.mark.parametrize("bad", ["no", None, 1])
def test_packets_flag_checked(bad):
    wide = bvhcl.build(scenes.icosphere(1)).collapse(8)
    with pytest.raises(ValueError, match="packets"):
        wide.intersect(np.zeros((4, 3)), np.ones((4, 3)), packets=bad)


@pytest.mark.parametrize("local", [1, 3, 500, 512])
def test_odd_local_sizes_trace_the_same(local):
    mesh = scenes.icosphere(2)
    wide = bvhcl.build(mesh).collapse(8)
    o, d = rays.random_rays(mesh, 3001, seed=4)
    want = wide.intersect(o, d)
    for packets in (True, False):
        got = wide.intersect(o, d, packets=packets, local_size=np.int64(local))
        assert (got.prim == want.prim).all()
