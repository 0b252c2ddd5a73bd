"""Refit (bvhcl.refit), the animated scenes and DynamicBVH: refitted trees validate and
agree with Embree built on the same deformed frame; partial refit equals full refit;
bad input is rejected with the BVH intact; the policies refit or rebuild as they should."""
import numpy as np
import pytest

import bvhcl
from bvhcl import animation, rays, scenes
from bvhcl.refit import changed_faces
from bvhcl.geometry import tri8_bytes, tri_blocks
from bvhcl.reference import EmbreeReference, compare_hits

from helpers import check_build

METHODS = bvhcl.methods()


def small_animations():
    return [animation.cloth(16, frames=12),
            animation.twist(scenes.icosphere(3), frames=12),
            animation.explosion(frames=12, subdivisions=3, fragments=12)]


def snapshot(bvh):
    dev, (nb, tb, pb) = bvh._device_buffers()
    tris = dev.read(tb, np.float32, tri8_bytes(len(bvh.prim_ids)) // 4)
    return bvh.nodes.tobytes(), tris.tobytes(), bvh.mesh


@pytest.mark.parametrize("method", METHODS)
def test_refit_matches_embree(method):
    anim = animation.twist(scenes.icosphere(3), frames=10)
    bvh = bvhcl.build(anim.mesh, method=method)
    depth = bvh.depth
    v = anim.frame(9)
    assert bvh.refit(v) is bvh
    new_mesh = bvhcl.Mesh(v, anim.mesh.faces)
    assert np.array_equal(bvh.mesh.vertices, new_mesh.vertices)
    assert bvh.depth == depth
    check_build(bvh, new_mesh, n_random=2000, camera=32, brute=False)
    v[:] = 0                      # the tree keeps its own copy of the positions
    bvh.validate()


@pytest.mark.parametrize("method", METHODS)
def test_refit_animations(method):
    for anim in small_animations():
        bvh = bvhcl.build(anim.mesh, method=method)
        for k in range(1, anim.n_frames, 3):
            bvh.refit(anim.frame(k)).validate()
        mesh = anim.mesh_at(anim.n_frames - 1)
        bvh.refit(mesh.vertices)
        ref = EmbreeReference(mesh)
        o, d = rays.camera_rays(mesh, 24, 24)
        assert compare_hits(bvh.intersect(o, d), ref.intersect(o, d))["mismatches"] == 0, anim.name
        o, d = rays.inward_rays(mesh, 1000, seed=2)
        assert compare_hits(bvh.intersect(o, d), ref.intersect(o, d))["mismatches"] == 0, anim.name


@pytest.mark.parametrize("method", METHODS)
def test_refit_back_to_rest_equals_build(method):
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh, method=method)
    built = bvh.nodes.copy()
    sah0 = bvh.stats()["sah"]
    bvh.refit(mesh.vertices * np.array([3.0, 1.0, 0.2], np.float32) + 0.1 * np.sin(7 * mesh.vertices))
    st = bvh.stats()
    assert st["sah_at_build"] == pytest.approx(sah0)
    assert st["sah"] != pytest.approx(sah0)
    assert bvh.degradation == pytest.approx(st["sah"] / sah0)
    bvh.refit(mesh.vertices)         # exact min/max boxes: back to the build's bytes
    assert bvh.nodes.tobytes() == built.tobytes()
    assert bvh.degradation == pytest.approx(1.0)


@pytest.mark.parametrize("wide", [False, True])
def test_refitted_nodes_reach_the_host(wide):
    """A full refit leaves its boxes on the device (bvhcl.synced): reading nodes, dropping
    the device buffers and moving to another device all see the refitted boxes."""
    mesh = scenes.icosphere(3)
    poses = [mesh.vertices * np.float32(s) + np.float32(0.5) for s in (2.0, 1.5, 3.0)]
    ref, tree = bvhcl.build(mesh, method="lbvh"), bvhcl.build(mesh, method="lbvh")
    if wide:
        ref, tree = ref.collapse(8), tree.collapse(8)
    for k, v in enumerate(poses):
        want = ref.refit(v).nodes.copy()
        tree.refit(v)
        assert tree._nodes_stale and tree.n_nodes == len(want)
        if k == 1 and not wide:
            tree._release_device_buffers()
            assert not tree._nodes_stale
        if k == 2:                    # the next query's device takes the refitted boxes
            others = [d for d in bvhcl.devices() if d is not tree._device and not d.is_oclgrind]
            if others:
                o = np.full((1, 3), 0.5, np.float32)
                hit = tree.intersect(o, np.ones((1, 3), np.float32), device=others[0])
                assert hit.prim[0] >= 0 and not tree._nodes_stale
        assert tree.nodes.tobytes() == want.tobytes()
        tree.validate()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("path", ["levels", "walk"])
def test_partial_refit_equals_full(method, path, monkeypatch):
    """A partial refit, by the level path or by the walk it falls back to when many
    faces change (refit.WALK_ABOVE), writes a full refit's bytes."""
    from bvhcl import refit as refit_module
    monkeypatch.setattr(refit_module, "WALK_ABOVE", 2.0 if path == "levels" else 0.0)
    mesh = scenes.icosphere(4)
    rng = np.random.default_rng(0)
    v = mesh.vertices.copy()
    moved = rng.choice(len(v), 200, replace=False)
    v[moved] += rng.normal(scale=0.05, size=(200, 3)).astype(np.float32)
    faces = changed_faces(mesh, v)
    assert 0 < len(faces) < mesh.n_faces
    full = bvhcl.build(mesh, method=method).refit(v)
    by_index = bvhcl.build(mesh, method=method).refit(v, changed=faces)
    mask = np.zeros(mesh.n_faces, bool)
    mask[faces] = True
    by_mask = bvhcl.build(mesh, method=method).refit(v, changed=mask)
    want = snapshot(full)
    assert ("leaves" if path == "levels" else "walk") in by_index._refit_state.last_seconds
    for part in (by_index, by_mask):
        got = snapshot(part)
        assert got[0] == want[0], "nodes differ from a full refit"
        assert got[1] == want[1], "leaf-ordered triangles differ from a full refit"
        assert np.array_equal(got[2].vertices, v)
    check_build(by_index, bvhcl.Mesh(v, mesh.faces), n_random=1500, camera=24, brute=False)
    # the next frame, partially again, still matches a full refit
    v2 = v.copy()
    v2[moved[:20]] -= 0.1
    f2 = changed_faces(by_index.mesh, v2)
    assert snapshot(by_index.refit(v2, changed=f2))[0] == snapshot(full.refit(v2))[0]


@pytest.mark.parametrize("width", [0, 4, 8])
@pytest.mark.parametrize("walk", [False, True])
def test_partial_refit_refuses_a_moved_face_it_was_not_told_of(width, walk, monkeypatch):
    """changed= that misses a face whose vertex moved is refused before anything is
    touched: the partial refit recomputes only the listed faces' leaves, and the tree
    (whose mesh takes every new vertex) had boxes missing its triangles (reviewer's
    repro: validate failed, 16 of 3000 rays missed). Listing more than moved, or a face
    twice, is fine."""
    from bvhcl import refit as refit_module
    if walk:        # a binary refit of this many faces takes the full walk: same rule
        monkeypatch.setattr(refit_module, "WALK_ABOVE", 0.0)
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh, method="binned_sah")
    tree = bvh.collapse(width) if width else bvh
    v = mesh.vertices.copy()
    v[np.unique(mesh.faces[:10])] += 0.3
    moved = changed_faces(mesh, v)
    assert len(moved) > 10
    before = snapshot(tree)
    with pytest.raises(ValueError, match=rf"changed: {len(moved) - 10} faces moved but are "
                                         r"not listed .*first is face \d+"):
        tree.refit(v, changed=np.arange(10))
    after = snapshot(tree)
    assert after[0] == before[0] and after[1] == before[1] and after[2] is before[2]
    extra = np.concatenate([moved, moved[:5], np.arange(200, 260)])
    tree.refit(v, changed=extra).validate()
    if not width:                     # the level path writes a full refit's nodes
        assert snapshot(tree)[0] == snapshot(bvhcl.build(mesh, method="binned_sah").refit(v))[0]
    if width == 0 and not walk:       # DynamicBVH: whatever its policy does with the frame
        for policy in ("rebuild", "refit", "auto"):
            dyn = bvhcl.DynamicBVH(mesh, policy=policy, rays_per_frame=0)
            with pytest.raises(ValueError, match="changed: .* faces moved but are not listed"):
                dyn.update(v, changed=np.arange(10))
            assert dyn.frames == 0
            dyn.update(v, changed=moved).validate()


def test_empty_changed_touches_nothing():
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    before = snapshot(bvh)
    for empty in ([], np.zeros(0, np.int64), np.zeros(mesh.n_faces, bool)):
        assert bvh.refit(mesh.vertices + 1, changed=empty) is bvh
        after = snapshot(bvh)
        assert after[0] == before[0] and after[1] == before[1] and after[2] is before[2]
    assert getattr(bvh, "_refit_state", None) is None       # not even the bookkeeping


def test_bad_input_leaves_bvh_intact():
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh, method=METHODS[0])
    bvh.refit(mesh.vertices * 1.5)           # a refit first, so cached state exists too
    before = snapshot(bvh)
    o, d = rays.random_rays(bvh.mesh, 500)
    hits0 = bvh.intersect(o, d)
    V = len(mesh.vertices)
    nan = mesh.vertices.copy()
    nan[int(mesh.faces[3, 1])] = np.nan
    inf = mesh.vertices.copy()
    inf[int(mesh.faces[0, 0]), 2] = np.inf
    bad = {
        "too few vertices": (mesh.vertices[:-1], None, "vertices"),
        "too many vertices": (np.concatenate([mesh.vertices, [[0, 0, 0]]]), None, "vertices"),
        "shape (V, 2)": (mesh.vertices[:, :2], None, "vertices"),
        "flat": (mesh.vertices.ravel(), None, "vertices"),
        "strings": (np.full((V, 3), "x"), None, "vertices"),
        "NaN": (nan, None, "NaN"),
        "Inf": (inf, None, "NaN or Inf"),
        "NaN partial": (nan, [0, 1, 2], "NaN"),
        "overflow": (mesh.vertices.astype(np.float64) * 1e300, None, "float32"),
        "changed out of range": (mesh.vertices, [0, mesh.n_faces], "changed"),
        "changed negative": (mesh.vertices, [-1], "changed"),
        "changed mask shape": (mesh.vertices, np.ones(3, bool), "changed"),
        "changed floats": (mesh.vertices, [0.5], "changed"),
    }
    for name, (v, changed, word) in bad.items():
        with pytest.raises(ValueError, match=word):
            bvh.refit(v, changed=changed)
        after = snapshot(bvh)
        assert after[0] == before[0] and after[1] == before[1] and after[2] is before[2], name
    hits1 = bvh.intersect(o, d)
    assert np.array_equal(hits0.prim, hits1.prim) and np.array_equal(hits0.t, hits1.t)
    bvh.validate()


def test_unused_vertex_may_be_nan():
    mesh = scenes.icosphere(2)
    v = np.concatenate([mesh.vertices, [[0, 0, 0]]])
    m = bvhcl.Mesh(v, mesh.faces)
    bvh = bvhcl.build(m, method=METHODS[0])
    v2 = v * 2
    v2[-1] = np.nan
    bvh.refit(v2).validate()


def test_empty_mesh_refit():
    mesh = bvhcl.Mesh(np.zeros((4, 3)), np.zeros((0, 3), int))
    bvh = bvhcl.build(mesh, method=METHODS[0])
    bvh.refit(np.ones((4, 3))).validate()
    with pytest.raises(ValueError, match="vertices"):
        bvh.refit(np.ones((3, 3)))


def test_animations_are_lazy_and_sized():
    for anim in animation.all_animations():
        assert anim.n_frames == 60
        f = anim.frame(59)
        assert f.shape == anim.mesh.vertices.shape and f.dtype == np.float32
        assert np.isfinite(f).all()
        assert not np.array_equal(f, anim.frame(0))
        with pytest.raises(ValueError):
            anim.frame(60)



def test_device_sah_matches_host():
    """DynamicBVH's per-frame SAH is summed on the device (cost.sah_cost_device): it
    agrees with the host's float64 sum, after refits too, and on a zero-area root."""
    from bvhcl.cost import sah_cost, sah_cost_device
    point = np.zeros((3, 3), np.float32)
    cases = [scenes.icosphere(4), scenes.random_soup(3000, seed=2), scenes.identical(50),
             bvhcl.Mesh(point, [[0, 1, 2]] * 9)]
    for mesh in cases:
        for method in ("lbvh", "binned_sah"):
            bvh = bvhcl.build(mesh, method=method, leaf_size=1)
            for v in (None, mesh.vertices * np.float32(1.7) + np.float32(0.2)):
                if v is not None:
                    bvh.refit(v)
                dev, bufs = bvh._device_buffers()
                got = sah_cost_device(dev, bufs[0], bvh.n_nodes, bvh.cost)
                n = bvh.nodes
                want = sah_cost(n["lo"], n["hi"], n["count"], bvh.cost)
                assert got == pytest.approx(want, rel=1e-6), (mesh.n_faces, method)


def test_refit_after_collapse_keeps_the_wide_trees_triangles():
    """A binary tree refitted, then collapsed, then refitted again: the wide tree (which
    shared its triangle buffer) still traces the frame it was made from."""
    mesh = scenes.icosphere(3)
    v1 = mesh.vertices * np.float32(1.5)
    bvh = bvhcl.build(mesh, method="lbvh")
    bvh.refit(v1)
    wide = bvh.collapse(8)
    bvh.refit(mesh.vertices * np.float32(0.5))
    dev, (nb, tb, pb) = wide._device_buffers()
    want = tri_blocks(v1[mesh.faces[wide.prim_ids]])
    assert dev.read(tb, np.float32, want.size).tobytes() == want.tobytes()
    frame1 = bvhcl.Mesh(v1, mesh.faces)
    ref = EmbreeReference(frame1)
    o, d = rays.random_rays(frame1, 2000, seed=5)
    assert compare_hits(wide.intersect(o, d), ref.intersect(o, d))["mismatches"] == 0
    wide.validate()


def test_dynamic_max_degradation_one_keeps_an_unmoved_tree():
    """SAH now and SAH at build are summed the same way, so a frame that moves nothing
    has degradation exactly 1 and max_degradation=1.0 does not rebuild."""
    mesh = scenes.random_soup(3000, seed=1)
    dyn = bvhcl.DynamicBVH(mesh, method="binned_sah", max_degradation=1.0, trace_cost=1e-9)
    for _ in range(3):
        dyn.update(mesh.vertices)
    assert [h["action"] for h in dyn.history] == ["refit"] * 3
    assert dyn.stats()["degradation"] == 1.0


def test_dynamic_rejected_frame_leaves_the_policy_as_it_was():
    """A frame with bad vertices raises before the policy's state moves (the choice ran
    first and left a rebuild marked forced by max_degradation; found by a fuzz review)."""
    mesh = scenes.icosphere(3)
    dyn = bvhcl.DynamicBVH(mesh, max_degradation=1.01)
    moved = mesh.vertices.copy()
    moved[:100] *= 3                                 # degrades the tree past the cap
    dyn.update(moved)
    before = {k: v for k, v in vars(dyn).items() if isinstance(v, (int, float, bool, type(None)))}
    bad = moved.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        dyn.update(bad)
    after = {k: v for k, v in vars(dyn).items() if isinstance(v, (int, float, bool, type(None)))}
    assert after == before and len(dyn.history) == 1


@pytest.mark.parametrize("make, match", [
    (lambda: animation.cloth(n=4, frames=0), "frames"),
    (lambda: animation.cloth(n=0), "n: expected an integer"),
    (lambda: animation.cloth(n=4, amplitude=float("nan")), "amplitude"),
    (lambda: animation.explosion(frames=3, subdivisions=1, fragments=0), "fragments"),
    (lambda: animation.explosion(frames=3, subdivisions=-1), "subdivisions"),
    (lambda: animation.twist(bvhcl.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))), "empty"),
    (lambda: animation.cloth(n=4).frame(1.5), "frame: expected an integer"),
    (lambda: animation.cloth(n=4).frame(True), "frame: expected an integer"),
    (lambda: animation.cloth(n=4, frames=3).frame(3), r"frame: expected an integer in \[0, 2\]"),
])
def test_animation_arguments_are_checked(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_device_sah_of_huge_and_tiny_scenes():
    """The device SAH scales extents by the root's, so 1e20-unit scenes do not overflow."""
    from bvhcl.cost import sah_cost, sah_cost_device
    mesh = scenes.icosphere(3)
    for scale in (1e20, 1e-20):
        bvh = bvhcl.build(bvhcl.Mesh(mesh.vertices * np.float32(scale), mesh.faces), method="lbvh")
        dev, bufs = bvh._device_buffers()
        n = bvh.nodes
        want = sah_cost(n["lo"], n["hi"], n["count"], bvh.cost)
        assert sah_cost_device(dev, bufs[0], bvh.n_nodes, bvh.cost) == pytest.approx(want, rel=1e-6)

def test_dynamic_fixed_policies():
    anim = animation.twist(scenes.icosphere(2), frames=6)
    for policy, refits, rebuilds in (("refit", 5, 0), ("rebuild", 0, 5)):
        dyn = bvhcl.DynamicBVH(anim.mesh, policy=policy)
        for k in range(1, 6):
            dyn.update(anim.frame(k)).validate()
        st = dyn.stats()
        assert (st["refits"], st["rebuilds"], st["frames"]) == (refits, rebuilds, 5)
        assert np.array_equal(dyn.bvh.mesh.vertices, anim.frame(5))
    with pytest.raises(ValueError, match="policy"):
        bvhcl.DynamicBVH(anim.mesh, policy="sometimes")


def test_dynamic_record_trace_is_checked_and_an_overflowing_cost_still_rebuilds():
    """record_trace refuses what is not a measurement; an inf rate (trace_cost * rays * SAH
    overflowing) on an unmoved frame once made the extra-cost sum inf * 0 = NaN, and the
    auto policy refitted for good while the tree degraded ~4x (reviewer's repro)."""
    boom = animation.explosion(frames=8, subdivisions=3, fragments=12)
    dyn = bvhcl.DynamicBVH(boom.mesh, method="lbvh", trace_cost=1e-9)
    for args, msg in (((float("inf"), 10), "seconds: expected a finite"),
                      (("a", 10), "seconds: expected a number"),
                      ((-1.0, 10), "seconds: expected a finite"),
                      ((1.0, None), "n_rays: expected an integer"),
                      ((1.0, True), "n_rays: expected an integer"),
                      ((1.0, 2.5), "n_rays: expected an integer"),
                      ((1.0, -3), "n_rays: expected an integer")):
        with pytest.raises(ValueError, match=msg):
            dyn.record_trace(*args)
    assert dyn.trace_cost == 1e-9
    dyn.record_trace(0.0, 10)                    # no time, or no rays: nothing measured
    dyn.record_trace(1.0, 0)
    assert dyn.trace_cost == 1e-9
    dyn.record_trace(1e-3, 1000)
    assert dyn.trace_cost > 1e-9
    dyn = bvhcl.DynamicBVH(boom.mesh, method="lbvh", trace_cost=1e303)
    dyn.update(boom.mesh.vertices)               # unmoved: degradation 1
    for k in range(1, 8):
        dyn.update(boom.frame(k))
    assert dyn._excess == dyn._excess            # not NaN
    assert dyn.rebuilds >= 3, dyn.history


def test_dynamic_auto_refits_small_and_rebuilds_large():
    # a cloth that barely moves, with few rays per frame: a rebuild never pays
    cloth = animation.cloth(16, frames=10, amplitude=0.005)
    dyn = bvhcl.DynamicBVH(cloth.mesh, rays_per_frame=1000)
    for k in range(1, 10):
        dyn.update(cloth.frame(k))
    assert dyn.rebuilds == 0 and dyn.refits == 9
    # still frames cost nothing extra at any ray count
    dyn = bvhcl.DynamicBVH(cloth.mesh, rays_per_frame=10**9)
    for k in range(5):
        dyn.update(cloth.mesh.vertices)
    assert dyn.rebuilds == 0
    # an explosion traced by many rays: the degraded tree costs far more than rebuilds
    boom = animation.explosion(frames=10, subdivisions=3, fragments=12)
    dyn = bvhcl.DynamicBVH(boom.mesh, rays_per_frame=10**8)
    for k in range(1, 10):
        dyn.update(boom.frame(k)).validate()
        assert dyn.bvh.degradation < 1.5 or dyn.history[-1]["action"] in ("refit", "kept")
    assert dyn.rebuilds >= 5, dyn.stats()
    # a degradation cap rebuilds regardless of ray counts
    dyn = bvhcl.DynamicBVH(boom.mesh, rays_per_frame=0, max_degradation=1.2)
    for k in range(1, 10):
        dyn.update(boom.frame(k))
    assert dyn.rebuilds >= 1


def test_dynamic_keeps_a_refitted_tree_that_a_rebuild_does_not_beat(monkeypatch):
    """When auto rebuilds, the refitted tree stays unless the new one's SAH is lower by
    more than KEEP_MARGIN: the rule itself, and on a cloth whose first (flat) tree refits
    better than trees built on its waves, where kept trees must still be right."""
    from bvhcl import dynamic
    cloth = animation.cloth(16, frames=12)
    dyn = bvhcl.DynamicBVH(cloth.mesh, method="lbvh", rays_per_frame=0)
    first, s = dyn.bvh, dynamic._sah(dyn.bvh)
    assert not dyn._build(cloth.mesh, rival_sah=s) and dyn.bvh is first      # a tie: kept
    assert not dyn._build(cloth.mesh, rival_sah=s * (1 - dynamic.KEEP_MARGIN / 2))
    assert dyn._build(cloth.mesh, rival_sah=s * (1 + 2 * dynamic.KEEP_MARGIN))
    assert dyn.bvh is not first
    # rebuilds every few frames (a huge trace cost, exploration every 2 frames): each
    # compares the two trees
    monkeypatch.setattr(dynamic, "EXPLORE_EVERY", 2)
    dyn = bvhcl.DynamicBVH(cloth.mesh, method="lbvh", rays_per_frame=10**6, trace_cost=1.0)
    for k in range(1, 12):
        v = cloth.frame(k)
        before, first_refit = dyn.bvh, dyn._first_refit_seconds
        was_kept = bool(dyn.history) and dyn.history[-1]["action"] == "kept"
        dyn.update(v).validate()
        act = dyn.history[-1]["action"]
        assert (dyn.bvh is before) == (act in ("refit", "kept")), (k, act)
        if act == "kept":               # not a new tree: its next refit is a steady one
            assert dyn._since_build == 1
        if was_kept and act == "refit":
            assert dyn._first_refit_seconds == first_refit
        mesh = bvhcl.Mesh(v, cloth.mesh.faces)
        o, d = rays.random_rays(mesh, 500, seed=k)
        assert compare_hits(dyn.intersect(o, d), EmbreeReference(mesh).intersect(o, d))["mismatches"] == 0
    st = dyn.stats()
    assert st["kept"] >= 1 and st["rebuilds"] >= st["kept"], st
    # the max_degradation cap takes the new tree, never compares
    dyn = bvhcl.DynamicBVH(cloth.mesh, method="lbvh", rays_per_frame=0, max_degradation=1.0)
    for k in range(1, 6):
        dyn.update(cloth.frame(k))
    assert dyn.stats()["kept"] == 0 and dyn.rebuilds >= 1


@pytest.mark.parametrize("width", [4, 8])
@pytest.mark.parametrize("method", METHODS)
def test_wide_refit(method, width):
    anim = animation.twist(scenes.icosphere(3), frames=10)
    bvh = bvhcl.build(anim.mesh, method=method)
    wide = bvh.collapse(width)
    v = anim.frame(9)
    assert wide.refit(v) is wide
    wide.validate()
    mesh = bvhcl.Mesh(v, anim.mesh.faces)
    ref = EmbreeReference(mesh)
    for o, d in (rays.camera_rays(mesh, 24, 24), rays.random_rays(mesh, 1500, seed=4)):
        assert compare_hits(wide.intersect(o, d), ref.intersect(o, d))["mismatches"] == 0
    # the binary tree it came from shares nothing that moved: still right for the rest pose
    check_build(bvh, anim.mesh, n_random=800, camera=16, brute=False)
    # partial equals full, back to the rest pose equals the collapse
    v2 = v.copy()
    v2[:40] += 0.05
    full = bvhcl.build(anim.mesh, method=method).collapse(width).refit(v2)
    part = bvhcl.build(anim.mesh, method=method).collapse(width)
    part.intersect(*rays.camera_rays(anim.mesh, 4, 4))   # its triangles on the device first
    part.refit(v2, changed=changed_faces(anim.mesh, v2))
    assert part.nodes.tobytes() == full.nodes.tobytes()
    for t in (part, full):       # the refit rewrote the traversal's triangle blocks on the device
        want = tri_blocks(t._leaf_triangles())
        got = t._device.read(t._buffers[1], np.float32, want.size)
        assert got.tobytes() == want.tobytes()
    assert wide.refit(anim.mesh.vertices).nodes.tobytes() == bvh.collapse(width).nodes.tobytes()
    with pytest.raises(ValueError, match="vertices"):
        wide.refit(v[:-1])


OCLGRIND_SCRIPT = r'''
import json, numpy as np, bvhcl
from bvhcl import scenes
from bvhcl.refit import changed_faces
dev = bvhcl.get_device("oclgrind")
bvhcl.refit.WALK_ABOVE = 2.0                   # partial refits by the level path
ran = []
for mesh in (scenes.icosphere(1), bvhcl.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])):
    v = mesh.vertices * 1.5
    v[:2] += 0.1
    faces = changed_faces(mesh, v)
    bvh = bvhcl.build(mesh, method="midpoint", leaf_size=2, device=dev)
    trees = [bvh, bvh.collapse(4), bvh.collapse(8)]
    for t in trees:
        t.refit(v, changed=faces).validate()
        t.refit(v * 0.5).validate()
        ran.append(type(t).__name__)
    bvhcl.refit.SMALL_LEVEL = 0                # per-level launches too
    bvh = bvhcl.build(mesh, method="midpoint", leaf_size=2, device=dev)
    bvh.refit(v, changed=faces).validate()
    bvh.refit(v * 0.5).validate()
    bvhcl.refit.SMALL_LEVEL = 4096
print(json.dumps(ran))
'''


@pytest.mark.oclgrind
def test_refit_kernels_clean_under_oclgrind():
    """Full and partial refit, binary and wide, under Oclgrind: no out-of-bounds access,
    no data race, no API misuse (the report parser is test_oclgrind's)."""
    import json
    from test_oclgrind import reports, run_under_oclgrind
    p = run_under_oclgrind(OCLGRIND_SCRIPT)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads(p.stdout.strip().splitlines()[-1]).count("WideBVH") == 4
    found = [(w, k) for w, k in reports(p.stderr) if k.startswith("refit")]
    assert not found, found


@pytest.mark.parametrize("small_level", [0, 16])
def test_launch_plans_agree(small_level, monkeypatch):
    """The full refit's one-launch walk, and the partial refit's per-level launches,
    single-work-group runs of small levels and mixes of the two, write the same nodes
    (a partial refit over every face runs the level path over the whole tree)."""
    from bvhcl import refit as refit_module
    mesh = scenes.icosphere(4)
    v = mesh.vertices * np.float32(1.2)
    v[:300] += 0.03
    faces = changed_faces(mesh, v)
    method = "lbvh" if "lbvh" in METHODS else METHODS[0]
    want = bvhcl.build(mesh, method=method).refit(v)
    monkeypatch.setattr(refit_module, "SMALL_LEVEL", small_level)
    monkeypatch.setattr(refit_module, "WALK_ABOVE", 2.0)       # the level path, always
    every = bvhcl.build(mesh, method=method).refit(v, changed=np.arange(mesh.n_faces))
    part = bvhcl.build(mesh, method=method).refit(v, changed=faces)
    st = every._refit_state
    inner = np.flatnonzero(st.inner)
    depths = np.sort(st.depth[inner])[::-1]
    kinds = {item[0] for item in refit_module._plan(refit_module._levels(depths))}
    assert "level" in kinds and (small_level == 0) == ("run" not in kinds)
    assert every.nodes.tobytes() == want.nodes.tobytes()
    assert part.nodes.tobytes() == want.nodes.tobytes()


def test_dynamic_and_empty_changed_arguments_are_checked():
    mesh = scenes.icosphere(2)
    for kw, msg in (({"trace_cost": "x"}, "trace_cost: expected a number"),
                    ({"max_degradation": "2"}, "max_degradation: expected a number"),
                    ({"rays_per_frame": True}, "rays_per_frame: expected"),
                    ({"rays_per_frame": 10**400}, "rays_per_frame: expected"),
                    ({"method": ""}, "method: unknown builder ''"),
                    ({"method": 0}, "method: unknown builder 0")):
        with pytest.raises(ValueError, match=msg):
            bvhcl.DynamicBVH(mesh, **kw)
    dyn = bvhcl.DynamicBVH(mesh, policy="rebuild", rays_per_frame=0)
    with pytest.raises(ValueError, match="changed: 1 face indices out of range"):
        dyn.update(mesh.vertices, changed=[10**9])       # rebuilds do not use it: still checked
    bvh = bvhcl.build(mesh)
    with pytest.raises(ValueError, match="vertices: expected shape"):
        bvh.refit(np.zeros((2, 2)), changed=[])          # an empty changed reads no values
    bvh.validate()
