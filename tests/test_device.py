"""Device layer: listing, selection, program cache, timings."""
import os
import subprocess
import sys

import numpy as np
import pytest

import bvhcl
from bvhcl import rays, scenes
from bvhcl.reference import brute_force, compare_hits

from helpers import handoff_paths


def test_devices_cpu_first():
    devs = bvhcl.devices()
    assert devs, "no OpenCL device"
    assert devs[0].is_cpu and "pthread" in devs[0].name.lower()
    oclgrind = [i for i, d in enumerate(devs) if "oclgrind" in d.name.lower()]
    assert all(i == len(devs) - 1 for i in oclgrind)


def test_default_is_pthread_and_selection():
    assert "pthread" in bvhcl.get_device().name.lower()
    d = bvhcl.get_device("pthread")
    assert bvhcl.get_device(d) is d
    assert bvhcl.get_device(d.cl_device) is d
    assert bvhcl.get_device(0) is bvhcl.devices()[0]
    with pytest.raises(ValueError, match="matches no OpenCL device"):
        bvhcl.get_device("no-such-device")
    for empty in ("", " ", ":", "-"):               # substrings of every device's name
        with pytest.raises(ValueError, match="device: expected an index, a name"):
            bvhcl.get_device(empty)
    with pytest.raises(ValueError, match="pyopencl's platform.*platforms: 0: "):
        bvhcl.get_device("99:0")


def test_env_selects_device():
    code = "import bvhcl; print(bvhcl.get_device().name)"
    env = dict(os.environ, POCL_DEVICES="pthread basic", BVHCL_DEVICE="basic")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout
    assert "basic" in out.lower()


def test_basic_device_builds_and_traces():
    if not any("basic" in d.name.lower() for d in bvhcl.devices()):
        pytest.skip("PoCL basic device not enabled (POCL_DEVICES)")
    from helpers import check_build
    mesh = scenes.icosphere(2)
    check_build(bvhcl.build(mesh, method="midpoint", device="basic"), mesh, n_random=500, camera=16)
    wide = bvhcl.build(mesh, device="basic").collapse(8)
    o, d = rays.camera_rays(mesh, 24, 24)
    a, b = wide.intersect(o, d), wide.intersect(o, d, packets=False)   # packets, single rays
    assert (a.prim == b.prim).all() and np.array_equal(a.t, b.t)
    assert compare_hits(a, brute_force(mesh, o, d))["mismatches"] == 0


@pytest.mark.parametrize("method", ["ploc", "lbvh", "lbvh+treelets", "binned_sah"])
def test_basic_device_builds_the_same_trees(method, monkeypatch):
    """One thread (basic) and two (pthread) give the same tree bit for bit: PLOC's tail
    runs its two tops as two work-groups at once on pthread and one after the other on
    basic (a small TAIL, so the parallel iterations run too), and the treelet pass (PLOC's
    default, LBVH's option) reaches nodes in another order."""
    method, _, treelets = method.partition("+")
    opts = {"treelet_rounds": 1} if treelets else {}
    if not any("basic" in d.name.lower() for d in bvhcl.devices()):
        pytest.skip("PoCL basic device not enabled (POCL_DEVICES)")
    from bvhcl.builders import ploc
    monkeypatch.setattr(ploc, "TAIL", 700)
    mesh = scenes.random_soup(5000, seed=3)
    a = bvhcl.build(mesh, method=method, **opts)
    b = bvhcl.build(mesh, method=method, device="basic", **opts)
    assert a.nodes.tobytes() == b.nodes.tobytes()
    assert np.array_equal(a.prim_ids, b.prim_ids)


THREADS_SCRIPT = r"""
import sys, threading, numpy as np, bvhcl
from bvhcl import rays, scenes
sys.setswitchinterval(1e-5)          # thread switches between a launch's steps
mesh = scenes.icosphere(2)
o, d = rays.camera_rays(mesh, 16, 16)
want = bvhcl.build(mesh).intersect(o, d).prim
errors = []
def work(method):
    try:
        for _ in range(60):
            bvh = bvhcl.build(mesh, method=method)
            bvh.validate()
            assert (bvh.intersect(o, d).prim >= 0).sum() == (want >= 0).sum()
    except Exception as e:
        errors.append(repr(e))
threads = [threading.Thread(target=work, args=(m,)) for m in ("lbvh", "binned_sah", "ploc", "lbvh")]
[t.start() for t in threads]
[t.join() for t in threads]
print("errors", errors)
sys.exit(1 if errors else 0)
"""


def test_threads_share_a_device():
    """Builds and traces from four threads on one device: a kernel's arguments are set
    and it is launched under the device's lock (without it PoCL crashed within a second,
    or a build ran with the other thread's buffers: invalid trees). A subprocess, so a
    crash is a failure here, not the end of the test run."""
    r = subprocess.run([sys.executable, "-c", THREADS_SCRIPT], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])


def test_only_abi_notes_are_quiet():
    """Clang's "changes the ABI" notes (16-float vectors without AVX-512) are dropped from
    kernel builds; any other compiler warning still reaches the user."""
    from bvhcl.device import _only_abi_notes
    abi = ("warning: /tmp/x.cl:444:14: AVX vector return of type 'float16' (vector of 16 "
           "'float' values) without 'avx512f' enabled changes the ABI")
    other = "warning: /tmp/x.cl:12:3: unused variable 'k'"
    assert _only_abi_notes(abi + "\n" + abi + "\n2 warnings generated.")
    assert not _only_abi_notes(abi + "\n" + other)
    assert not _only_abi_notes("") and not _only_abi_notes(None)


def test_kernel_objects_cached():
    dev = bvhcl.get_device()
    a = dev.kernels("geometry.cl")
    b = dev.kernels("geometry.cl")
    assert a is b and a["prim_bounds"] is b["prim_bounds"]
    before = dev.compile_seconds
    dev.kernels("geometry.cl")
    assert dev.compile_seconds == before


def test_timings_and_compile_apart():
    """timings are read from the build's profiling events on first access (the same
    dict every time after), stages first, then total and wall; a collapse's too."""
    bvh = bvhcl.build(scenes.icosphere(3), method="midpoint")
    t = bvh.timings
    assert {"bounds", "finalize", "total", "wall"} <= set(t) and list(t)[-2:] == ["total", "wall"]
    assert all(v >= 0 for v in t.values())
    assert t["total"] == pytest.approx(sum(v for k, v in t.items() if k not in ("total", "wall")))
    assert bvh.timings is t
    assert bvh.compile_seconds >= 0
    wide = bvh.collapse(8)
    assert set(wide.timings) == {"collapse"} and wide.timings["collapse"] > 0


def test_pocl_binary_cache_reused_across_processes(tmp_path):
    """A second process with the same POCL_CACHE_DIR compiles nothing new: PoCL serves
    every program from the binaries the first process left (bvhcl inlines its headers,
    so the cache key is the full source and a stale binary cannot be served)."""
    import os
    import subprocess
    import sys
    dev = bvhcl.get_device()
    if "portable computing language" not in dev.name.lower():
        pytest.skip("the binary cache is PoCL's")
    code = ("import bvhcl; from bvhcl import scenes; m = scenes.icosphere(2); "
            "b = bvhcl.build(m, method='lbvh'); b.intersect([0, 0, 0], [1, 0, 0])")
    env = dict(os.environ, POCL_CACHE_DIR=str(tmp_path))

    def cached():
        subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
        return {p.relative_to(tmp_path) for p in tmp_path.rglob("*")    # (PoCL also
                if p.is_file() and not p.name.startswith("tempfile")}      # leaves scratch)
    first = cached()
    assert first, "PoCL wrote no binaries"
    assert cached() == first


def test_opencl_c_std_follows_device_atomics():
    """kernels/handoff.h relies on -cl-std: acq_rel atomics where the device has them."""
    from bvhcl.device import _opencl_c_std
    for d in bvhcl.devices():
        if d.is_oclgrind:
            assert d.cl_std == "CL1.2"
        elif "portable computing language" in d.name.lower():
            assert d.cl_std == "CL3.0"                     # PoCL 3.0: acq_rel, device scope

    class Fake:                                            # runtimes without the 3.0 queries
        opencl_c_version = "OpenCL C 1.2 X"

        def get_info(self, what):
            raise AttributeError(what)
    assert _opencl_c_std(Fake()) == "CL1.2"
    Fake.opencl_c_version = "OpenCL C 2.0 X"
    assert _opencl_c_std(Fake()) == "CL2.0"


def test_handoff_path_is_the_one_the_std_promises(monkeypatch):
    """The acq_rel path (HANDOFF_ACQ_REL) compiles in under CL3.0 on PoCL, the atomics
    path under CL1.2: otherwise the two-path tests would compare a path with itself."""
    import pyopencl as cl
    from bvhcl.device import load_source
    dev = bvhcl.get_device()
    if "portable computing language" not in dev.name.lower():
        pytest.skip("checks PoCL's OpenCL C 3.0 features")
    src = load_source("lbvh.cl") + """
kernel void which_path(global uint *out)
{
#ifdef HANDOFF_ACQ_REL
    out[0] = 1u;
#else
    out[0] = 0u;
#endif
}"""
    for std, want in (("CL3.0", 1), ("CL1.2", 0)):
        monkeypatch.setattr(dev, "cl_std", std)
        prog = cl.Program(dev.context, src).build(options=dev.build_options({}))
        buf = dev.zeros(16)
        dev.run(cl.Kernel(prog, "which_path"), 1, buf, local=1)
        assert dev.read(buf, np.uint32, 1)[0] == want, std


@pytest.mark.parametrize("method", ["lbvh", "lbvh+treelets", "ploc", "binned_sah"])
def test_handoff_paths_build_the_same_tree(method, monkeypatch):
    """The OpenCL 1.2 hand-off (atomics on the exchanged data, as Oclgrind runs it) and
    the acq_rel one give the same binary and wide trees on the same device, and the
    same boxes after a full refit (refit_walk)."""
    method, _, treelets = method.partition("+")
    opts = {"treelet_rounds": 1} if treelets else {}
    mesh = scenes.icosphere(4)
    moved = mesh.vertices * np.float32(1.5) + np.sin(mesh.vertices[:, ::-1] * 7).astype(np.float32)
    dev = bvhcl.get_device()
    trees = []
    for _ in handoff_paths(dev, monkeypatch):
        b = bvhcl.build(mesh, method=method, device=dev, **opts)
        trees.append((b.nodes.tobytes(), b.prim_ids.tobytes(),
                      b.collapse(8).nodes.tobytes(), b.collapse(4, method="greedy").nodes.tobytes(),
                      b.refit(moved).nodes.tobytes()))
    assert trees[0] == trees[1]


@pytest.mark.parametrize("spec, msg", [(99, "index 99 out of range"), (-1, "index -1 out of range"),
                                       (True, "expected an index"), (1.5, "expected an index"),
                                       ("7:0", "no such platform:device"),
                                       ("no such device", "matches no OpenCL device")])
def test_bad_device_choice_is_a_value_error(spec, msg):
    with pytest.raises(ValueError, match=msg):
        bvhcl.get_device(spec)


@pytest.mark.parametrize("n", [1, 100, 20_000])
def test_results_are_the_same_mapped_or_read(n, monkeypatch):
    """Query results come back by a map of the result arrays' own buffers (large) or a
    read from a pooled buffer (small, Device.MAP_MIN): both give the same hits."""
    mesh = scenes.icosphere(3)
    bvh = bvhcl.build(mesh)
    wide = bvh.collapse(8)
    o, d = rays.random_rays(mesh, n, seed=2)
    got = {}
    for map_min in (1, 1 << 40):
        monkeypatch.setattr(bvhcl.device.Device, "MAP_MIN", map_min)
        h, hw = bvh.intersect(o, d, return_steps=True), wide.intersect(o, d)
        got[map_min] = (h.t, h.prim, h.u, h.v, h.steps, hw.t, hw.prim, wide.occluded(o, d))
    for a, b in zip(*got.values()):
        assert np.array_equal(a, b)
    assert (got[1][1] >= 0).any()


def test_run_converts_python_and_numpy_scalars():
    """Device.run turns bools and ints (subclasses too) into uint32 and floats
    (np.float64 too) into float32 on a kernel's first launch, as its types are fixed
    then; numpy scalars of other types and buffers pass unchanged."""
    import enum
    import pyopencl as cl

    class Small(enum.IntEnum):
        SEVEN = 7

    dev = bvhcl.get_device()
    src = "kernel void f(global float *o, float x, uint n) { o[0] = x; o[1] = (float)n; }"
    for x, n in ((2.5, 3), (np.float64(2.5), Small.SEVEN), (np.float32(2.5), np.uint32(3)),
                 (2.5, True), (2.5, np.bool_(True)), (2.5, 2**32 - 1)):
        k = cl.Program(dev.context, src).build().f        # fresh: the first launch
        buf = dev.to_device(np.zeros(2, np.float32))
        dev.run(k, 1, buf, x, n, local=1)
        assert dev.read(buf, np.float32, 2).tolist() == [float(x), float(np.float32(int(n)))]
