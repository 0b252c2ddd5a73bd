"""LBVH and PLOC: Morton codes against a numpy reference, the stress scenes for both
builders (identical, flat, far offset, one and two triangles), both Morton widths,
PLOC determinism and option errors. The shared matrix in test_builders.py covers the
rest (real meshes, leaf sizes, degenerate faces)."""
import itertools
import warnings

import numpy as np
import pytest

import bvhcl
from bvhcl import geometry, scenes
from bvhcl.device import Timer
from bvhcl.finalize import raw_bottom_up

from helpers import check_build, check_contract, handoff_paths, nested_triangles

METHODS = ["lbvh", "ploc"]
PLAIN = {"treelet_rounds": 0}   # PLOC's clustering and top alone, no treelet pass


def _spread(q, step, bits):
    out = np.zeros_like(q)
    for b in range(bits):
        out |= ((q >> np.uint64(b)) & np.uint64(1)) << np.uint64(step * b)
    return out


def morton_reference(centroids, bits):
    """numpy Morton codes with the same live-axis rule as bvhcl.geometry."""
    lo, hi = centroids.min(0), centroids.max(0)
    rows, k, max_q = geometry.morton_axes(lo, hi, bits)
    d = (centroids - lo).astype(np.float32)
    q = [np.minimum(np.floor((d * rows[j, :3]).sum(1, dtype=np.float32)).clip(0).astype(np.uint64),
                    np.uint64(max_q[j])) for j in range(k)]
    if k == 3:
        per = bits // 3
        return (_spread(q[0], 3, per) << np.uint64(2)) | (_spread(q[1], 3, per) << np.uint64(1)) \
            | _spread(q[2], 3, per)
    if k == 2:
        return (_spread(q[0], 2, 32) << np.uint64(1)) | _spread(q[1], 2, 32)
    return q[0] if k == 1 else np.zeros(len(centroids), np.uint64)


@pytest.mark.parametrize("bits", [30, 63])
@pytest.mark.parametrize("flat_axes", [0, 1, 2, 3])
def test_morton_codes_match_reference(device, bits, flat_axes):
    rng = np.random.default_rng(bits + flat_axes)
    tri = rng.uniform(-3, 5, (3000, 3, 3))
    tri[:, :, :flat_axes] = 0.25                     # zero extent on the first axes
    mesh = bvhcl.Mesh.from_triangles(tri)
    geom = geometry.upload(device, mesh, Timer())
    codes, ids = geometry.morton_codes(device, geom, bits, Timer())
    got = device.read(codes, np.uint64 if bits > 32 else np.uint32, mesh.n_faces)
    cent = device.read(geom.centroids, np.float32, 4 * mesh.n_faces).reshape(-1, 4)[:, :3]
    want = morton_reference(cent, bits)
    # float rounding may move a centroid on a cell boundary by one cell: allow a few
    assert (got.astype(np.uint64) == want).mean() > 0.995
    assert (device.read(ids, np.uint32, mesh.n_faces) == np.arange(mesh.n_faces)).all()
    if flat_axes < 3:
        assert got.max() >= np.uint64(1) << np.uint64(bits - 3), "bits were not spent"
    else:
        assert (got == 0).all()


def test_morton_axes_give_flat_bits_to_the_others():
    rows, k, max_q = geometry.morton_axes([0, 0, 0], [2, 1, 0], 30)
    assert k == 2 and max_q[:2] == [2**15 - 1, 2**15 - 1]
    rows, k, max_q = geometry.morton_axes([0, 0, 0], [2, 1, 0], 63)
    assert k == 2 and sorted(max_q[:2]) == [2**31 - 1, 2**32 - 1]
    rows, k, max_q = geometry.morton_axes([0, 5, 0], [0, 6, 0], 30)
    assert k == 1 and max_q[0] == 2**30 - 1 and rows[0, 1] > 0
    rows, k, _ = geometry.morton_axes([1, 1, 1], [1, 1, 1], 63)
    assert k == 0 and not rows.any()


def test_centroid_only_upload_and_gathered_boxes_match_prim_bounds(device):
    """LBVH uploads centroids alone (prim_centroids) and takes its boxes from the
    triangle gather: the same values as prim_bounds' boxes and centroids, degenerate
    faces' boxes from their corners as given (gather_triangles flattens only the
    triangles), and boxes still computed on first use."""
    rng = np.random.default_rng(7)
    tri = rng.uniform(-3, 5, (1001, 3, 3)).astype(np.float32)
    tri[5, 2] = tri[5, 0] + 2.0 * (tri[5, 1] - tri[5, 0])      # collinear: zero area
    tri[9, 1] = tri[9, 0]                                      # repeated corner
    mesh = bvhcl.Mesh.from_triangles(tri)
    n = mesh.n_faces
    full = geometry.upload(device, mesh, Timer())
    lazy = geometry.upload(device, mesh, Timer(), boxes=False)
    assert lazy._boxes is None
    read4 = lambda buf, k: device.read(buf, np.float32, 4 * k * n).reshape(n, -1)
    assert (read4(lazy.centroids, 1) == read4(full.centroids, 1)).all()
    order = rng.permutation(n).astype(np.uint32)
    gathered = device.empty(32 * n)
    tri8 = geometry.gather_triangles(device, lazy, device.to_device(order), Timer(),
                                     boxes=gathered)
    want = read4(full.boxes, 2)[order]
    assert (read4(gathered, 2)[:, [0, 1, 2, 4, 5, 6]] == want[:, [0, 1, 2, 4, 5, 6]]).all()
    plain = geometry.gather_triangles(device, full, device.to_device(order), Timer())
    size = geometry.tri8_bytes(n) // 4
    assert (device.read(tri8, np.float32, size) == device.read(plain, np.float32, size)).all()
    assert (read4(lazy.boxes, 2) == read4(full.boxes, 2)).all()      # computed on use


@pytest.mark.parametrize("n", [1, 63, 64, 65, 5000])
@pytest.mark.parametrize("with_boxes", [True, False])
def test_scene_bounds_from_the_chunk_partials(device, n, with_boxes):
    """Geometry.bounds and centroid_bounds, reduced from the bounds pass's per-chunk
    partials (BOUNDS_CHUNK faces a work-item), are numpy's min/max of the boxes and of
    the box centres, whichever pass made them, chunk sizes around the faces' count."""
    rng = np.random.default_rng(n)
    tri = rng.uniform(-3, 5, (n, 3, 3)).astype(np.float32)
    mesh = bvhcl.Mesh.from_triangles(tri)
    geom = geometry.upload(device, mesh, Timer(), boxes=with_boxes)
    box = lambda buf: device.read(buf, geometry.BOX_DTYPE, 1)[0]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    cen = 0.5 * (lo + hi)
    c = box(geom.centroid_bounds)
    assert (c["lo"][:3] == cen.min(axis=0)).all() and (c["hi"][:3] == cen.max(axis=0)).all()
    b = box(geom.bounds)
    assert (b["lo"][:3] == lo.min(axis=0)).all() and (b["hi"][:3] == hi.max(axis=0)).all()


@pytest.mark.parametrize("bits, scale", [(30, 1e-30), (63, 1e-22), (63, 1e-35)])
def test_morton_codes_of_tiny_extents_are_ordered(device, bits, scale):
    """2^bits / extent overflows float32 for tiny scenes: the rows are clamped to FLT_MAX
    and the kernel saturates, so the codes still follow the centroids (one live axis:
    the code is the quantised coordinate) instead of depending on an undefined
    conversion of inf (which PoCL and Oclgrind answered differently)."""
    n = 41                                        # not a multiple of the kernel's lanes
    x = np.linspace(0.0, 1.0, n) * scale
    tri = np.zeros((n, 3, 3))
    tri[:, :, 0] = x[:, None]                     # points on the x axis: one live axis
    mesh = bvhcl.Mesh.from_triangles(tri)
    geom = geometry.upload(device, mesh, Timer())
    codes, _ = geometry.morton_codes(device, geom, bits, Timer())
    got = device.read(codes, np.uint64 if bits > 32 else np.uint32, n).astype(np.uint64)
    cent = device.read(geom.centroids, np.float32, 4 * n).reshape(-1, 4)[:, 0]
    ordered = got[np.argsort(cent, kind="stable")]
    assert (ordered[1:] >= ordered[:-1]).all(), "codes out of order"
    assert len(np.unique(got)) > n // 2, "codes carry no information"


STRESS = {
    "identical_100k": lambda: scenes.identical(100_000),
    "flat": lambda: scenes.grid(70, 70),
    "offset_1e6": lambda: scenes.offset(scenes.icosphere(3), 1e6),
    "one": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]),
    "two": lambda: bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]]),
}


@pytest.mark.parametrize("scene", list(STRESS))
@pytest.mark.parametrize("method", METHODS)
def test_stress(method, scene):
    mesh = STRESS[scene]()
    bvh = bvhcl.build(mesh, method=method)
    n = mesh.n_faces
    # duplicates split in half (index tie-break / balanced tie rule): depth ~ log2(n)
    assert bvh.depth <= 2 * int(np.ceil(np.log2(max(n, 2)))) + 32
    if scene == "identical_100k":
        bvh.validate()
        check_contract(bvh, mesh)
        assert bvh.depth <= int(np.ceil(np.log2(n))) + 1
        o = np.array([[0.2, 0.2, -1.0], [5.0, 5.0, -1.0]], np.float32)
        hits = bvh.intersect(o, np.array([0, 0, 1.0]))
        assert hits.prim[0] >= 0 and hits.prim[1] == -1
        return
    check_build(bvh, mesh, n_random=1500, camera=24, inward=scene.startswith("offset"))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("bits", [30, 63])
def test_morton_bits(method, bits):
    mesh = scenes.random_soup(4000, seed=11)
    bvh = bvhcl.build(mesh, method=method, morton_bits=bits)
    check_build(bvh, mesh, n_random=1500, camera=24)
    assert bvh.options["morton_bits"] == bits


def test_63_bits_separate_what_30_bits_merge():
    """A dense cluster far from a lone triangle: 10 bits per axis put the cluster in one
    cell (identical codes), 21 bits tell it apart; both trees are valid."""
    rng = np.random.default_rng(2)
    tri = rng.uniform(0, 1e-4, (2000, 3, 3))
    tri = np.concatenate([tri, np.full((1, 3, 3), 1.0) + np.eye(3) * 1e-3])
    mesh = bvhcl.Mesh.from_triangles(tri)
    s30 = bvhcl.build(mesh, method="lbvh", morton_bits=30)
    s63 = bvhcl.build(mesh, method="lbvh", morton_bits=63)
    for bvh in (s30, s63):
        check_build(bvh, mesh, n_random=1000, camera=16)
    assert s63.stats()["sah"] < s30.stats()["sah"]


def test_ploc_is_deterministic_and_radius_matters():
    mesh = scenes.random_soup(6000, seed=4)
    a = bvhcl.build(mesh, method="ploc", radius=8)
    b = bvhcl.build(mesh, method="ploc", radius=8)
    assert a.nodes.tobytes() == b.nodes.tobytes() and (a.prim_ids == b.prim_ids).all()
    c = bvhcl.build(mesh, method="ploc", radius=1)
    check_build(c, mesh, n_random=1000, camera=16)
    assert c.nodes.tobytes() != a.nodes.tobytes()


def test_ploc_quality_not_below_lbvh():
    """Clustering by merged area should not be worse than the Morton radix tree."""
    for mesh in (scenes.icosphere(4), scenes.random_soup(5000, seed=9)):
        ploc = bvhcl.build(mesh, method="ploc").stats()["sah"]
        lbvh = bvhcl.build(mesh, method="lbvh").stats()["sah"]
        assert ploc <= lbvh * 1.02


@pytest.mark.parametrize("method,opts", [
    ("lbvh", {"morton_bits": 32}), ("lbvh", {"morton_bits": "30"}), ("lbvh", {"morton_bits": True}),
    ("ploc", {"radius": 0}), ("ploc", {"radius": 65}), ("ploc", {"radius": 2.5}),
    ("ploc", {"radius": True}), ("ploc", {"morton_bits": 16}), ("lbvh", {"radius": 8}),
])
def test_bad_options(method, opts):
    with pytest.raises(ValueError, match="|".join(opts)):
        bvhcl.build(scenes.icosphere(1), method=method, **opts)


def test_ploc_tree_does_not_depend_on_batching(monkeypatch):
    """The host reads the live count every SYNC_EVERY iterations, the last TAIL
    clusters are merged by one sequential launch, and compaction runs in chunks of
    clusters (at least COMPACT_CHUNK_MIN, at most COMPACT_CHUNKS_MAX chunks): queued
    iterations after the last merge must be no-ops, the sequential tail must follow the
    parallel rule exactly and chunk boundaries (pairs split across them, chunks past the
    live count) must not matter, so every setting gives the same tree."""
    from bvhcl.builders import ploc
    monkeypatch.setattr(ploc, "SAH_TOP", False)    # its top depends on TAIL by design
    mesh = scenes.random_soup(20_000, seed=8)
    want = bvhcl.build(mesh, method="ploc")
    check_build(want, mesh, n_random=1000, camera=16)
    for sync, tail, chunk_min, chunks_max in ((1, 4096, 256, 512), (7, 2048, 1, 512),
                                              (3, 1, 7, 3), (2, 1_000_000, 256, 512),
                                              (3, 1, 1, 100_000)):
        monkeypatch.setattr(ploc, "SYNC_EVERY", sync)
        monkeypatch.setattr(ploc, "TAIL", tail)
        monkeypatch.setattr(ploc, "COMPACT_CHUNK_MIN", chunk_min)
        monkeypatch.setattr(ploc, "COMPACT_CHUNKS_MAX", chunks_max)
        got = bvhcl.build(mesh, method="ploc")
        assert got.nodes.tobytes() == want.nodes.tobytes(), (sync, tail, chunk_min, chunks_max)
    # with the sweep SAH top the tree depends on where the tail starts (SYNC_EVERY,
    # TAIL) by design, but still not on the compaction's chunks
    monkeypatch.setattr(ploc, "SAH_TOP", True)
    monkeypatch.setattr(ploc, "SYNC_EVERY", 3)
    monkeypatch.setattr(ploc, "TAIL", 4096)
    want = None
    for chunk_min, chunks_max in ((256, 512), (1, 512), (7, 3), (1, 100_000)):
        monkeypatch.setattr(ploc, "COMPACT_CHUNK_MIN", chunk_min)
        monkeypatch.setattr(ploc, "COMPACT_CHUNKS_MAX", chunks_max)
        got = bvhcl.build(mesh, method="ploc")
        want = want or got
        assert got.nodes.tobytes() == want.nodes.tobytes(), (chunk_min, chunks_max)



def test_breadth_first_emit_does_not_depend_on_run_size(monkeypatch):
    """finalize's breadth-first emit runs levels of at most EMIT_RUN_MAX nodes in one
    work-group and wider ones a launch set each: any split between the two writes the
    same tree (one-level runs, a mix, everything in runs)."""
    from bvhcl import finalize
    mesh = scenes.random_soup(20_000, seed=3)
    want = bvhcl.build(mesh, method="ploc")
    for run_max in (1, 2, 64, 4096):
        monkeypatch.setattr(finalize, "EMIT_RUN_MAX", run_max)
        got = bvhcl.build(mesh, method="ploc")
        assert got.nodes.tobytes() == want.nodes.tobytes(), run_max
        assert got.prim_ids.tobytes() == want.prim_ids.tobytes(), run_max
        assert got.depth == want.depth

def _area(l, h):
    d = h - l
    return 2 * (d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0])


def _reference_ploc(lo, hi, radius, stop=1, batch=1):
    """numpy PLOC over clusters in the given order (one triangle a leaf): nearest
    neighbour by merged area within radius, mutual pairs merge, in-order compaction,
    in batches of `batch` iterations until at most `stop` clusters are left (as the
    host checks). Returns (summed area of every node made, the clusters' lo, hi and
    triangle counts)."""
    total = _area(lo, hi).sum()
    L, H, C = lo.copy(), hi.copy(), np.ones(len(lo))
    for it in itertools.count():
        n = len(L)
        if n == 1 or (it % batch == 0 and n <= stop):
            break
        idx = np.arange(n)
        best, bj = np.full(n, np.inf), np.full(n, -1)
        for t in range(1, radius + 1):
            for s in (-1, 1):
                j = idx + s * t
                ok = (j >= 0) & (j < n)
                jj = np.clip(j, 0, n - 1)
                d = np.where(ok, _area(np.minimum(L, L[jj]), np.maximum(H, H[jj])), np.inf)
                better = d < best
                best[better], bj[better] = d[better], jj[better]
        mutual = bj[bj] == idx
        merge, absorbed = mutual & (idx < bj), mutual & (idx > bj)
        L = np.where(merge[:, None], np.minimum(L, L[bj]), L)
        H = np.where(merge[:, None], np.maximum(H, H[bj]), H)
        C = np.where(merge, C + C[bj], C)
        total += _area(L[merge], H[merge]).sum()
        L, H, C = L[~absorbed], H[~absorbed], C[~absorbed]
    return total, L, H, C


def _reference_ploc_sah(lo, hi, radius):
    """The normalised SAH (leaf cost 1) of _reference_ploc's tree."""
    total, L, H, _ = _reference_ploc(lo, hi, radius)
    return total / _area(L, H)[0]


def _reference_sweep_areas(L, H, C):
    """Summed area of the inner nodes of a top-down sweep SAH tree over clusters
    (cost: area times triangles on each side; ties to the more balanced split)."""
    total, todo = 0.0, [np.arange(len(L))]
    while todo:
        ids = todo.pop()
        if len(ids) == 1:
            continue
        total += _area(L[ids].min(0), H[ids].max(0))
        best = None
        for axis in range(3):
            o = ids[np.argsort((L[ids] + H[ids])[:, axis], kind="stable")]
            pl, ph = np.minimum.accumulate(L[o]), np.maximum.accumulate(H[o])
            sl = np.minimum.accumulate(L[o][::-1])[::-1]
            sh = np.maximum.accumulate(H[o][::-1])[::-1]
            nl = np.cumsum(C[o])
            cost = _area(pl[:-1], ph[:-1]) * nl[:-1] + _area(sl[1:], sh[1:]) * (nl[-1] - nl[:-1])
            k = np.arange(1, len(o))
            key = min(zip(cost, np.abs(2 * k - len(o)), k))
            if best is None or key[:2] < best[0][:2]:
                best = (key, o)
        k, o = best[0][2], best[1]
        todo += [o[:k], o[k:]]
    return total


@pytest.mark.parametrize("radius", [3, 8, 12])
def test_ploc_matches_numpy_reference(device, radius, monkeypatch):
    """The device clustering (parallel iterations, then the sequential tail) makes the
    tree a plain numpy PLOC makes from the same Morton order (compared by SAH)."""
    from bvhcl.builders import ploc
    from bvhcl.builders.lbvh import sorted_morton
    monkeypatch.setattr(ploc, "SAH_TOP", False)
    mesh = scenes.random_soup(5000, seed=radius)
    geom = geometry.upload(device, mesh, Timer())
    _, order = sorted_morton(geom, 30, Timer())
    order = device.read(order, np.uint32, geom.n)
    boxes = device.read(geom.boxes, geometry.BOX_DTYPE, geom.n)
    want = _reference_ploc_sah(boxes["lo"][order, :3].astype(np.float64),
                               boxes["hi"][order, :3].astype(np.float64), radius)
    got = bvhcl.build(mesh, method="ploc", **PLAIN, radius=radius, leaf_size=1, max_leaf_size=1)
    assert got.stats()["sah"] == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("scene", ["soup", "icosphere"])
def test_ploc_sah_top_matches_numpy_reference(device, scene, monkeypatch):
    """Once TAIL clusters are left, the tail builds the top both ways, PLOC's merges and
    a top-down sweep SAH over the clusters, and keeps the cheaper: the tree's SAH is
    the lower of the two numpy references' from the same clusters."""
    from bvhcl.builders import ploc
    from bvhcl.builders.lbvh import sorted_morton
    monkeypatch.setattr(ploc, "TAIL", 700)
    mesh = scenes.random_soup(3000, seed=5) if scene == "soup" else scenes.icosphere(3)
    geom = geometry.upload(device, mesh, Timer())
    _, order = sorted_morton(geom, 30, Timer())
    order = device.read(order, np.uint32, geom.n)
    boxes = device.read(geom.boxes, geometry.BOX_DTYPE, geom.n)
    lo = boxes["lo"][order, :3].astype(np.float64)
    hi = boxes["hi"][order, :3].astype(np.float64)
    below, L, H, C = _reference_ploc(lo, hi, 8, stop=ploc.TAIL, batch=ploc.SYNC_EVERY)
    root = _area(lo.min(0), hi.max(0))
    plain = (below + _reference_ploc(L, H, 8)[0] - _area(L, H).sum()) / root
    swept = (below + _reference_sweep_areas(L, H, C)) / root
    got = bvhcl.build(mesh, method="ploc", **PLAIN, radius=8, leaf_size=1, max_leaf_size=1)
    check_contract(got, mesh)
    assert got.stats()["sah"] == pytest.approx(min(plain, swept), rel=1e-4)
    assert swept < plain        # both scenes: the sweep's top is the cheaper one
    monkeypatch.setattr(ploc, "SAH_TOP", False)
    assert bvhcl.build(mesh, method="ploc", **PLAIN, radius=8, leaf_size=1,
                       max_leaf_size=1).stats()["sah"] == pytest.approx(plain, rel=1e-6)


def test_ploc_sah_top_not_kept_where_too_deep(monkeypatch):
    """A sweep top that makes the tree deeper than traversal goes (here: than a lowered
    limit) is not kept where PLOC's own is shallower; a deeper one within the limit,
    or one no deeper than PLOC's, is. This scene's sweep top over 64 clusters is
    cheaper and one level deeper than PLOC's (radius 8)."""
    from bvhcl.builders import ploc
    mesh = scenes.random_soup(1000, seed=1, size=0.01)
    monkeypatch.setattr(ploc, "TAIL", 64)
    monkeypatch.setattr(ploc, "SAH_TOP", False)
    plain = bvhcl.build(mesh, method="ploc", **PLAIN, radius=8)
    monkeypatch.setattr(ploc, "SAH_TOP", True)
    topped = bvhcl.build(mesh, method="ploc", **PLAIN, radius=8)
    assert topped.stats()["sah"] < plain.stats()["sah"] and topped.depth == plain.depth + 1
    for limit, want in ((topped.depth, topped), (plain.depth, plain), (1, plain)):
        monkeypatch.setattr(ploc, "MAX_DEPTH", limit)
        got = bvhcl.build(mesh, method="ploc", **PLAIN, radius=8)
        assert got.nodes.tobytes() == want.nodes.tobytes(), limit
    # icosphere(4): the sweep's top is cheaper and no deeper than PLOC's, so it stays
    # even where both are beyond the limit
    mesh = scenes.icosphere(4)
    monkeypatch.setattr(ploc, "TAIL", 4096)
    monkeypatch.setattr(ploc, "MAX_DEPTH", 255)
    topped = bvhcl.build(mesh, method="ploc", **PLAIN)
    monkeypatch.setattr(ploc, "SAH_TOP", False)
    plain = bvhcl.build(mesh, method="ploc", **PLAIN)
    monkeypatch.setattr(ploc, "SAH_TOP", True)
    assert topped.stats()["sah"] < plain.stats()["sah"] and topped.depth <= plain.depth
    monkeypatch.setattr(ploc, "MAX_DEPTH", 1)
    assert bvhcl.build(mesh, method="ploc", **PLAIN).nodes.tobytes() == topped.nodes.tobytes()


def test_ploc_sah_top_never_costs_more(monkeypatch):
    """With the leaf collapse too (default leaf policy): the kept top is never dearer
    than PLOC's; where PLOC's is cheaper (the bundled scene's rooms) or as cheap (ties:
    identical triangles, a flat grid, where the two tops differ) the tree is PLOC's
    own, bit for bit."""
    from bvhcl.builders import ploc
    for mesh, keeps_ploc in ((scenes.icosphere(4), False), (scenes.random_soup(6000, seed=2), False),
                             (scenes.default_scene(), True), (scenes.identical(5000), True),
                             (scenes.grid(8, 8), True)):
        with_top = bvhcl.build(mesh, method="ploc", **PLAIN)
        monkeypatch.setattr(ploc, "SAH_TOP", False)
        plain = bvhcl.build(mesh, method="ploc", **PLAIN)
        monkeypatch.setattr(ploc, "SAH_TOP", True)
        assert with_top.stats()["sah"] <= plain.stats()["sah"]
        assert (with_top.nodes.tobytes() == plain.nodes.tobytes()) == keeps_ploc, mesh.n_faces


def test_ploc_sah_top_replaces_a_top_too_deep_to_trace():
    """PLOC's own top over 300 nested triangles is cheaper but 299 levels deep, beyond
    traversal's 255; the sweep's (17 levels) is kept instead, so the build needs no
    fallback to binned SAH."""
    n = 300
    mesh = nested_triangles(n, 1.05)
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # no depth fallback warning
        bvh = bvhcl.build(mesh, method="ploc", leaf_size=1, max_leaf_size=1)
    assert bvh.method == "ploc" and bvh.depth <= 255
    check_build(bvh, mesh, n_random=500, camera=8)


@pytest.mark.parametrize("bits", [30, 63])
@pytest.mark.parametrize("case", ["random", "all_equal", "runs", "n1", "n2", "n3", "n1000"])
def test_apetrei_walk_equals_karras_and_finalize(bits, case, monkeypatch):
    """lbvh_apetrei (the builder's: hierarchy, bounds and SAH collapse in one bottom-up
    walk) writes, bit for bit, the raw tree of lbvh_karras (top-down) and the node
    boxes / meta finalize's raw_bottom_up computes over it; also with duplicate codes,
    on both hand-off paths."""
    rng = np.random.default_rng(5)
    dtype = np.uint64 if bits > 32 else np.uint32
    n = {"n1": 1, "n2": 2, "n3": 3, "n1000": 1000}.get(case, 20_000)
    if case == "all_equal":
        codes = np.full(n, 12345, dtype)
    elif case == "runs":                       # long runs of equal codes among others
        codes = np.sort(rng.integers(0, 40, n).astype(dtype) << dtype(bits - 6))
    else:
        codes = np.sort(rng.integers(0, 2**bits, n, dtype=np.uint64).astype(dtype))
    boxes = np.zeros((n, 2, 4), np.float32)
    boxes[:, 0, :3] = rng.random((n, 3), np.float32)
    boxes[:, 1, :3] = boxes[:, 0, :3] + rng.random((n, 3), np.float32) * 0.1
    rule = (1.0, 1.0, 1, 8, True, 1.0)         # costs, leaf sizes, collapse, area scale
    dev = bvhcl.get_device()
    n_raw = 2 * n - 1
    for std in handoff_paths(dev, monkeypatch):
        ks = dev.kernels("lbvh.cl", MORTON_BITS=bits)
        cb, bb = dev.to_device(codes), dev.to_device(boxes)
        out = {}
        for how in ("karras", "apetrei"):
            raw = dev.empty(8 * n_raw)
            if how == "karras":
                dev.run(ks["lbvh_karras"], n, cb, n, raw)
                bu = raw_bottom_up(dev, raw, n_raw, None, bb, True, rule)
                box, meta = bu.box, bu.meta
            else:
                box, meta = dev.handoff_buffer(32 * n_raw), dev.handoff_buffer(8 * n_raw)
                dev.run(ks["lbvh_apetrei"], n, cb, n, bb, dev.handoff_buffer(8 * n),
                        dev.zeros(4 * n), raw, box, meta, *rule)
            out[how] = [dev.read(raw, np.uint32, 2 * n_raw), dev.read(box, np.uint32, 8 * n_raw),
                        dev.read(meta, np.uint32, 2 * n_raw)]
        for name, want, got in zip(("raw", "node_box", "meta"), out["karras"], out["apetrei"]):
            assert (got == want).all(), (std, name, int(np.flatnonzero(got != want)[0]))


@pytest.mark.parametrize("method", ["lbvh", "ploc", "lbvh+treelets"])
@pytest.mark.parametrize("scene", ["soup", "identical", "icosphere"])
def test_builder_bottom_up_equals_finalize(method, scene, monkeypatch):
    """LBVH and PLOC make finalize's bottom-up results themselves (the LBVH walk, PLOC's
    merges, then the treelet pass: PLOC's default, LBVH's option); they must equal, bit
    for bit, what raw_bottom_up computes over the same raw tree, on both hand-off paths
    and with the cost model and leaf sizes changed."""
    method, _, treelets = method.partition("+")
    opts = {"treelet_rounds": 1} if treelets else {}
    from bvhcl.builders import BUILDERS, LeafPolicy, collapse_rule
    from bvhcl.cost import CostModel
    mesh = {"soup": lambda: scenes.random_soup(3000, seed=2),
            "identical": lambda: scenes.identical(500),
            "icosphere": lambda: scenes.icosphere(4)}[scene]()
    policy, cost = LeafPolicy(2, 6), CostModel(1.5, 0.8)
    dev = bvhcl.get_device()
    for std in handoff_paths(dev, monkeypatch):
        geom = geometry.upload(dev, mesh, Timer())
        tree = BUILDERS[method].build(geom, policy, cost, Timer(), **opts)
        n_raw = tree.n_raw
        ref = raw_bottom_up(dev, tree.raw, n_raw, tree.prim_order, geom.boxes, False,
                            collapse_rule(policy, cost, True, geom.area_scale))
        for name, want, got in (("node_box", ref.box, tree.bottom_up.box),
                                ("meta", ref.meta, tree.bottom_up.meta)):
            w = dev.read(want, np.uint32, (8 if name == "node_box" else 2) * n_raw)
            g = dev.read(got, np.uint32, len(w))
            assert (g == w).all(), (std, name, int(np.flatnonzero(g != w)[0]))


@pytest.mark.parametrize("chain", [False, True])
def test_ploc_largest_leaves(chain, monkeypatch):
    """Leaves of up to MAX_LEAF (64) primitives: the breadth-first emit copies a leaf's
    primitives keeping its pending right children on a 64-entry stack, deepest where a
    leaf is a chain of merges (nested triangles, PLOC's own top)."""
    from bvhcl.builders import ploc
    if chain:
        monkeypatch.setattr(ploc, "SAH_TOP", False)
        mesh = nested_triangles(200, 1.02)
    else:
        mesh = scenes.random_soup(3000, seed=6)
    bvh = bvhcl.build(mesh, method="ploc", leaf_size=64, max_leaf_size=64)
    check_build(bvh, mesh, n_random=500, camera=8)
    assert bvh.stats()["leaf_size_max"] <= 64


def test_ploc_too_deep_to_trace_falls_back(monkeypatch):
    # nested triangles sharing a corner: PLOC merges one per level (depth ~590), deeper
    # than traversal goes; build() warns and builds with binned SAH instead. (With its
    # sweep SAH top, which covers all 600 here, PLOC itself makes a depth-13 tree; the
    # treelet pass, which trades depth for SAH here, one of 27.)
    from bvhcl.builders import ploc
    n = 600
    mesh = nested_triangles(n, 1.02)
    with_top = bvhcl.build(mesh, method="ploc", **PLAIN)
    treelets = bvhcl.build(mesh, method="ploc")
    assert treelets.method == "ploc" and with_top.depth < treelets.depth <= 40
    assert treelets.stats()["sah"] < with_top.stats()["sah"]
    monkeypatch.setattr(ploc, "SAH_TOP", False)
    with pytest.warns(RuntimeWarning, match="depth .* exceeds the traversal's limit 255"):
        fallback = bvhcl.build(mesh, method="ploc", **PLAIN)
    assert fallback.method == "binned_sah" and fallback.depth <= 255
    assert with_top.method == "ploc" and with_top.depth <= 20
    for bvh in (with_top, treelets, fallback):
        bvh.validate()
        h = bvh.intersect([[0.2, 0.2, 10.0]], [[0, 0, -1.0]])
        assert h.prim[0] == n - 1 and h.t[0] == pytest.approx(10.0 - 0.599, rel=1e-6)
