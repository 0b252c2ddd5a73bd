"""Work a scene or a request does not need is skipped: tiny scenes, auto's choice,
specialised query kernels, any-hit early exit, scene analysis."""
import numpy as np
import pytest

import bvhcl
from bvhcl import device, rays, scenes, traverse
from bvhcl.builders import auto

from helpers import check_build


@pytest.fixture
def launches(monkeypatch):
    calls = []
    orig = device.Device.run

    def counting(self, kernel, n, *args, **kw):
        calls.append(kernel.function_name)
        return orig(self, kernel, n, *args, **kw)
    monkeypatch.setattr(device.Device, "run", counting)
    return calls


@pytest.mark.parametrize("n", [1, 2, 4])
def test_tiny_scene_is_one_leaf_without_launches(launches, n):
    mesh = bvhcl.Mesh.from_triangles(scenes.icosphere(1).triangles()[:n])
    bvh = bvhcl.build(mesh, leaf_size=4)
    assert launches == [], launches
    assert len(bvh.nodes) == 1 and bvh.nodes["count"][0] == n and bvh.depth == 0
    check_build(bvh, mesh, n_random=500, camera=16)


def test_five_triangles_do_launch(launches):
    bvhcl.build(bvhcl.Mesh.from_triangles(scenes.icosphere(1).triangles()[:5]), leaf_size=4)
    assert launches


@pytest.mark.parametrize("quality", auto.QUALITIES)
@pytest.mark.parametrize("n_sub", [1, 3, 5])
def test_auto_follows_table(quality, n_sub):
    mesh = scenes.icosphere(n_sub)
    bvh = bvhcl.build(mesh, method="auto", quality=quality)
    picks = auto.candidates(mesh.n_faces, quality)
    assert bvh.method in picks
    assert bvh.options["auto_quality"] == quality
    if len(picks) > 1:
        assert set(bvh.options["auto_sah"]) == set(picks)
    # the kept tree has the lowest SAH of the candidates, each as built on its own
    alone = {m: bvhcl.build(mesh, method=m).stats()["sah"] for m in picks}
    assert bvh.stats()["sah"] == pytest.approx(min(alone.values()), rel=1e-6)
    check_build(bvh, mesh, n_random=500, camera=16)


def test_auto_table_bounds():
    assert auto.candidates(10, "fast") == ("binned_sah",)
    assert auto.candidates(10 ** 6, "fast") == ("lbvh",)
    assert auto.candidates(10 ** 6, "balanced") == ("binned_sah",)
    assert auto.candidates(1000, "high") == ("sweep_sah", "ploc")
    assert auto.candidates(10 ** 7, "high") == ("binned_sah", "ploc")
    for q in auto.QUALITIES:             # PLOC alone: never (see auto's docstring)
        assert all(row[1] != ("ploc",) for row in auto.TABLE[q])
    with pytest.raises(ValueError, match="quality: expected one of fast, balanced, high"):
        bvhcl.build(scenes.icosphere(1), method="auto", quality="best")
    with pytest.raises(ValueError, match="method 'auto': unknown option"):
        bvhcl.build(scenes.icosphere(1), method="auto", bins=8)


def test_uv_and_steps_are_compile_time_options():
    mesh = scenes.icosphere(2)
    bvh = bvhcl.build(mesh)
    o, d = rays.camera_rays(mesh, 16, 16)
    bvh.intersect(o, d, uv=False)
    bvh.intersect(o, d)
    bvh.intersect(o, d, return_steps=True)
    variants = {tuple(sorted(dict(k[-1]))) for k in bvh._device._programs if k[0] == "traverse.cl"}
    assert ("STACK_SIZE",) in variants                       # no u/v, no counters
    assert ("STACK_SIZE", "WANT_UV") in variants
    assert ("COUNT_STEPS", "STACK_SIZE", "WANT_UV") in variants


def test_any_hit_stops_at_first_hit():
    mesh = scenes.icosphere(4)
    bvh = bvhcl.build(mesh)
    o, d = rays.random_rays(mesh, 2000, seed=2)
    dev, (nb, tb, pb) = bvh._device_buffers()
    _, hit, _, _, any_steps = traverse.trace(dev, nb, len(bvh.nodes), tb, bvh.tri_scale, pb,
                                             bvh.depth, o, d, 0.0, np.inf, any_hit=True,
                                             count_steps=True)
    closest = bvh.intersect(o, d, return_steps=True)
    assert (hit.astype(bool) == (closest.prim >= 0)).all()
    # rays from inside the sphere hit it twice or more in closest-hit terms; any-hit
    # tests no more triangles than closest-hit and far fewer in total
    assert (any_steps[:, 1] <= closest.steps[:, 1]).all()
    assert any_steps[:, 1].sum() < closest.steps[:, 1].sum()


def test_analyze():
    a = bvhcl.analyze(scenes.grid(8, 8))
    assert a["prims"] == 128 and a["flat_axes"] == [2] and not a["coincident"]
    assert a["extent"][2] == 0.0 and a["degenerate"] == 0
    b = bvhcl.analyze(scenes.identical(50))
    assert b["coincident"] and b["flat_axes"] == [0, 1, 2]
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], np.float32)
    c = bvhcl.analyze(bvhcl.Mesh(v, [[0, 1, 2], [0, 0, 3], [0, 1, 3]]))
    assert c["degenerate"] == 2
    assert bvhcl.analyze(bvhcl.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int)))["prims"] == 0


def test_refit_skips_empty_change_and_identical_frame(launches):
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh)
    moved = mesh.vertices * 1.01
    bvh.refit(moved)
    before = bvh.nodes.tobytes()
    launches.clear()
    bvh.refit(moved.copy())                   # identical frame
    bvh.refit(mesh.vertices * 2, changed=[])  # caller says nothing moved
    assert launches == [] and bvh.nodes.tobytes() == before
    bvh.refit(mesh.vertices)
    assert launches                           # a real change does launch


@pytest.mark.parametrize("method", bvhcl.methods())
def test_rebuild_reuses_device_buffers(method):
    """A rebuild of the same mesh after the old tree is dropped creates no new pooled
    buffer: scratch and outputs all come back from bvhcl.pool."""
    mesh = scenes.icosphere(4)
    pool = bvhcl.get_device().pool
    bvh = bvhcl.build(mesh, method=method)
    bvh.intersect(*rays.camera_rays(mesh, 32, 32))
    del bvh
    created = pool.created
    for _ in range(2):
        bvh = bvhcl.build(mesh, method=method)
        check_build(bvh, mesh, n_random=300, camera=16)   # reused memory, right answers
        del bvh
    assert pool.created == created


def test_dynamic_frames_reuse_device_buffers():
    """DynamicBVH: rebuild frames and refit frames allocate nothing once warm."""
    mesh = scenes.icosphere(4)
    pool = bvhcl.get_device().pool
    o, d = rays.camera_rays(mesh, 32, 32)
    for policy in ("rebuild", "refit"):
        dyn = bvhcl.DynamicBVH(mesh, method="lbvh", policy=policy)
        frames = [mesh.vertices * (1.0 + 0.01 * k) for k in range(6)]
        for k, v in enumerate(frames):
            if k == 2:
                created = pool.created
            dyn.update(v)
            dyn.bvh.intersect(o, d)
        assert pool.created == created, policy
        dyn.bvh.validate()


def test_buffer_pool_limit_and_off():
    from bvhcl.pool import BufferPool, size_class
    ctx = bvhcl.get_device().context
    pool = BufferPool(ctx, limit_bytes=3 << 20)
    bufs = [pool.take(1 << 20) for _ in range(5)]
    assert pool.created == 5 and all(b.size == size_class(1 << 20) for b in bufs)
    del bufs
    pool.sweep()                                 # 5 MiB free, limit 3: the oldest go
    assert pool.free_bytes <= 3 << 20 and pool.free_bytes > 0
    again = pool.take(1 << 20)
    assert pool.created == 5 and pool.reused == 1 and again.size >= 1 << 20
    off = BufferPool(ctx, limit_bytes=0)
    off.take(100)
    off.take(100)
    assert off.created == 2 and off.free_bytes == 0
    assert size_class(4097) == 4608 and size_class(1 << 20) == 1 << 20


def test_pool_size_env(monkeypatch):
    from bvhcl.pool import default_limit
    dev = bvhcl.get_device().cl_device
    monkeypatch.setenv("BVHCL_POOL_MB", "0")
    assert default_limit(dev) == 0
    monkeypatch.setenv("BVHCL_POOL_MB", "lots")
    with pytest.raises(ValueError, match="BVHCL_POOL_MB"):
        default_limit(dev)


@pytest.mark.parametrize("layout", ["binary", "wide8"])
def test_refit_frames_allocate_nothing(layout, monkeypatch):
    """Once a tree has refitted a full and a partial frame, further frames neither take
    a new pooled buffer nor upload a new device copy (per-tree lists are cached, per-
    frame lists reuse pooled buffers)."""
    mesh = scenes.icosphere(4)
    tree = bvhcl.build(mesh)
    if layout != "binary":
        tree = tree.collapse(8)
    pool = bvhcl.get_device().pool
    uploads = []
    orig = device.Device.to_device
    monkeypatch.setattr(device.Device, "to_device",
                        lambda self, a: uploads.append(np.asarray(a).nbytes) or orig(self, a))
    moved = np.unique(mesh.faces[np.arange(0, mesh.n_faces, 7)])
    touched = np.zeros(len(mesh.vertices), bool)
    touched[moved] = True
    part = np.flatnonzero(touched[mesh.faces].any(axis=1))   # every face a moved vertex is in

    def frames(k):               # a full frame, then one where only `moved` moves on
        full = mesh.vertices * (1.0 + 0.01 * k)
        partial = full.copy()
        partial[moved] *= 1.01
        return full, partial
    for k in range(1, 6):
        if k == 2:
            created = pool.created
            uploads.clear()
        full, partial = frames(k)
        tree.refit(full)
        tree.refit(partial, changed=part)
        tree.validate()
    assert pool.created == created and uploads == []


def test_buffer_pool_gives_memory_back_when_allocation_fails(monkeypatch):
    """An allocation the device refuses releases the pool's free buffers and tries once
    more; a second refusal is the caller's MemoryError, not a crash."""
    import pyopencl as cl
    from bvhcl import pool as pool_mod
    ctx = bvhcl.get_device().context
    pool = pool_mod.BufferPool(ctx, limit_bytes=64 << 20)
    spare = pool.take(1 << 20)
    del spare
    pool.sweep()
    assert pool.free_bytes > 0
    real = cl.Buffer
    refusals = {"left": 1}

    def flaky(*args, **kw):
        if refusals["left"]:
            refusals["left"] -= 1
            raise cl.MemoryError("clCreateBuffer", cl.status_code.MEM_OBJECT_ALLOCATION_FAILURE, "full")
        return real(*args, **kw)
    monkeypatch.setattr(pool_mod.cl, "Buffer", flaky)
    buf = pool.take(4 << 20)                     # refused once: pool emptied, then granted
    assert buf.size >= 4 << 20 and pool.free_bytes == 0
    refusals["left"] = 2
    with pytest.raises(cl.MemoryError):
        pool.take(8 << 20)
