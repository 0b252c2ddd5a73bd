"""OpenCL device choice, context and profiling queue, program and kernel cache, timings.

Every call that runs kernels takes ``device=``: ``None`` (the default device: the
``BVHCL_DEVICE`` or ``PYOPENCL_CTX`` environment variable, else PoCL's pthread CPU
device), a :class:`Device`, a ``pyopencl.Device``, an index into :func:`devices`, or a
string matched against ``"platform: device"`` names (``"pthread"``, ``"basic"``) or given
as pyopencl's ``"P:D"`` index form.
"""
from __future__ import annotations

import os
import pathlib
import re
import threading
import time
import warnings
from collections import defaultdict

import numpy as np
import pyopencl as cl

from .pool import BufferPool, default_limit

_KERNEL_DIRS = [pathlib.Path(__file__).parent / "kernels",          # installed package
                pathlib.Path(__file__).parent.parent / "kernels"]   # source checkout
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.M)


def kernel_dir() -> pathlib.Path:
    for d in _KERNEL_DIRS:
        if (d / "bvh.h").is_file():
            return d
    raise FileNotFoundError("bvhcl kernels not found in " + ", ".join(map(str, _KERNEL_DIRS)))


def load_source(name: str) -> str:
    """Kernel source with ``#include "x.h"`` inlined: the source alone then identifies the
    program, so PoCL's binary cache can never serve a build made with an older header."""
    d = kernel_dir()
    seen = set()

    def expand(text):
        def sub(m):
            inc = m.group(1)
            if inc in seen:
                return ""
            seen.add(inc)
            return expand((d / inc).read_text())
        return _INCLUDE.sub(sub, text)
    return expand((d / name).read_text())


_BUILD_WARNINGS = threading.Lock()


def _only_abi_notes(log: str) -> bool:
    """Whether every warning in a build log is clang's note that a vector wider than the
    CPU's registers changes the call ABI (float16 / ulong8 without AVX-512): the kernels
    inline those calls, so pyopencl's CompilerWarning about it says nothing to users."""
    lines = [ln for ln in (log or "").splitlines() if "warning:" in ln]
    return bool(lines) and all("changes the ABI" in ln for ln in lines)


def _opencl_c_std(dev: cl.Device) -> str:
    """The -cl-std kernels build with: CL3.0 where the device's OpenCL C 3.0 has acq_rel
    atomics at device scope, CL2.0 where it has OpenCL C 2.x (those are core there),
    else CL1.2. kernels/handoff.h picks its memory-model path from it."""
    try:
        versions = {v.version >> 22 for v in                   # cl_version's major
                    dev.get_info(cl.device_info.OPENCL_C_ALL_VERSIONS)}
        features = {f.name for f in dev.get_info(cl.device_info.OPENCL_C_FEATURES)}
    except (cl.Error, AttributeError):               # OpenCL 1.x/2.x device or runtime
        versions, features = set(), set()
    if 3 in versions and {"__opencl_c_atomic_order_acq_rel",
                            "__opencl_c_atomic_scope_device"} <= features:
        return "CL3.0"
    if 2 in versions or dev.opencl_c_version.startswith("OpenCL C 2."):
        return "CL2.0"
    return "CL1.2"


def _is_oclgrind(dev: cl.Device) -> bool:
    return "oclgrind" in dev.platform.name.lower()


def _rank(dev: cl.Device):
    """CPU first (PoCL pthread first of all), then GPUs and others, Oclgrind last."""
    if _is_oclgrind(dev):
        return (3, dev.name)
    cpu = bool(dev.type & cl.device_type.CPU)
    pthread = "pthread" in dev.name.lower()
    return (0 if pthread else 1) if cpu else 2, dev.name


def _all_cl_devices():
    out = []
    for p in cl.get_platforms():
        try:
            out.extend(p.get_devices())
        except cl.Error:
            pass
    return out


def devices() -> list["Device"]:
    """All OpenCL devices, CPU first (PoCL pthread before basic), Oclgrind last."""
    return [Device.of(d) for d in sorted(_all_cl_devices(), key=_rank)]


def _describe(dev: cl.Device) -> str:
    return f"{dev.platform.name.strip()}: {dev.name.strip()}"


def _pick(spec, candidates):
    names = "; ".join(f"{i}: {_describe(d)}" for i, d in enumerate(candidates))
    if isinstance(spec, (bool, np.bool_)) or not isinstance(spec, (int, np.integer, str)):
        raise ValueError(f"device: expected an index, a name or 'platform:device', got "
                         f"{spec!r} (have: {names})")
    if not isinstance(spec, str):
        if not 0 <= spec < len(candidates):
            raise ValueError(f"device: index {spec} out of range (have: {names})")
        return candidates[spec]
    if not re.search(r"[^\W_]", spec):
        # "" or ":" would match every device name ("Platform: device") as a substring
        raise ValueError(f"device: expected an index, a name or 'platform:device', got "
                         f"{spec!r} (have: {names})")
    m = re.fullmatch(r"(\d+)(?::(\d+))?", spec.strip())
    if m:   # pyopencl's PYOPENCL_CTX form "platform[:device]"
        plats = cl.get_platforms()
        p, k = int(m.group(1)), int(m.group(2) or 0)
        if p >= len(plats) or k >= len(plats[p].get_devices()):
            have = "; ".join(f"{i}: {pl.name} ({len(pl.get_devices())} device(s))"
                             for i, pl in enumerate(plats))
            raise ValueError(f"device {spec!r}: no such platform:device, a string of digits "
                             f"is pyopencl's platform[:device] (platforms: {have}; an int "
                             f"picks from: {names})")
        return plats[p].get_devices()[k]
    matches = [d for d in candidates if spec.lower() in _describe(d).lower()]
    if not matches:
        names = "; ".join(_describe(d) for d in candidates)
        raise ValueError(f"device {spec!r} matches no OpenCL device (have: {names})")
    return matches[0]


def get_device(device=None) -> "Device":
    if isinstance(device, Device):
        return device
    if isinstance(device, cl.Device):
        return Device.of(device)
    candidates = sorted(_all_cl_devices(), key=_rank)
    if not candidates:
        raise RuntimeError("no OpenCL device found: pip install pocl-binary-distribution")
    if device is None:
        device = os.environ.get("BVHCL_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
    if device is None:
        return Device.of(candidates[0])
    return Device.of(_pick(device, candidates))


def _as_is(a):
    return a


def _convert(a):
    """Device.run's argument conversion for types _SCALAR_ARG does not list: ints
    (IntEnum and the like) become uint32, floats (np.float64 too) float32."""
    if isinstance(a, (bool, np.bool_, int)):
        return np.uint32(a)
    if isinstance(a, float):
        return np.float32(a)
    return a


# Device.run's conversion by exact type, the common ones (a dict lookup per argument
# instead of isinstance chains: ~10 us of a small query's ~140); any other type goes
# through _convert
_SCALAR_ARG = {bool: np.uint32, np.bool_: np.uint32, int: np.uint32, float: np.float32,
               cl.Buffer: _as_is, type(None): _as_is, np.float32: _as_is, np.uint32: _as_is,
               np.uint64: _as_is, np.int32: _as_is}


class Timer:
    """Collects profiling events per stage; seconds() sums device execution time."""

    def __init__(self):
        self.events = defaultdict(list)

    def add(self, stage, event):
        self.events[stage].append(event)

    def seconds(self) -> dict:
        out = {}
        for stage, evs in self.events.items():
            total = 0
            for e in evs:
                e.wait()
                total += e.profile.end - e.profile.start
            out[stage] = total * 1e-9
        return out


class PendingTimings:
    """A build's timings, read from its profiling events when first asked for (~5 us an
    event: 40-70 us of a small build's ~500, which a build nobody times need not
    wait for): Timer.seconds(), then "total" (their sum) when asked, then `extra`."""

    def __init__(self, timer: Timer, total: bool = True, **extra):
        self.timer, self.total, self.extra = timer, total, extra

    def resolve(self) -> dict:
        out = self.timer.seconds()
        if self.total:
            out["total"] = sum(out.values())
        out.update(self.extra)
        return out


class Device:
    """One OpenCL device with its context, in-order profiling queue and program cache."""

    _cache: dict = {}

    @classmethod
    def of(cls, cl_device: cl.Device) -> "Device":
        key = cl_device.int_ptr
        if key not in cls._cache:
            cls._cache[key] = cls(cl_device)
        return cls._cache[key]

    def __init__(self, cl_device: cl.Device):
        self.cl_device = cl_device
        self.name = _describe(cl_device)
        self.context = cl.Context([cl_device])
        self.queue = cl.CommandQueue(
            self.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
        self.is_oclgrind = _is_oclgrind(cl_device)
        self.is_cpu = bool(cl_device.type & cl.device_type.CPU) and not self.is_oclgrind
        self.is_gpu = bool(cl_device.type & cl.device_type.GPU)
        self.has_fp64 = "cl_khr_fp64" in cl_device.extensions
        self.max_local = int(cl_device.max_work_group_size)
        self.cl_std = _opencl_c_std(cl_device)
        self.compile_seconds = 0.0
        self._programs: dict = {}
        self.pool = BufferPool(self.context, default_limit(cl_device))
        self._scalar_types: dict = {}        # cl.Kernel -> scalar argument dtypes
        # a cl.Kernel's arguments are set, then it is enqueued: OpenCL allows no two
        # threads to set one kernel object's arguments at once (PoCL crashed, or ran a
        # launch with the other thread's buffers), so both happen under this lock
        self._launch = threading.Lock()

    def __repr__(self):
        return f"<bvhcl.Device {self.name}>"

    def build_options(self, defines) -> list[str]:
        opts = [f"-cl-std={self.cl_std}"]
        if self.is_oclgrind:
            # Oclgrind's bundled compiler, optimising, turns traverse_wide.cl's leaf test
            # into code that accepts a lane it rejects (a ray 0.5 off a triangle hit at
            # t = 1e-45); unoptimised, Oclgrind agrees with PoCL and brute force ray for
            # ray, and its checks see code closer to the source
            opts.append("-cl-opt-disable")
        for k, v in sorted(defines.items()):
            opts.append(f"-D{k}" if v is True else f"-D{k}={v}")
        return opts

    def kernels(self, filename: str, **defines) -> dict:
        """cl.Kernel objects of one kernel file, built once per (file, -cl-std, defines)."""
        key = (filename, self.cl_std, tuple(sorted(defines.items())))
        ks = self._programs.get(key)
        if ks is None:
            t0 = time.perf_counter()
            prog = cl.Program(self.context, load_source(filename))
            # catch_warnings swaps process-wide state: one build at a time inside it
            with _BUILD_WARNINGS, warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", cl.CompilerWarning)
                try:
                    prog.build(options=self.build_options(defines))
                except cl.RuntimeError as e:
                    raise RuntimeError(f"building kernels/{filename} for {self.name} failed:\n{e}") from None
            quiet = _only_abi_notes(prog.get_build_info(self.cl_device, cl.program_build_info.LOG))
            for w in caught:
                if not (quiet and issubclass(w.category, cl.CompilerWarning)):
                    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
            self.compile_seconds += time.perf_counter() - t0
            ks = {k.function_name: k for k in prog.all_kernels()}
            self._programs[key] = ks
        return ks

    # --- buffers -----------------------------------------------------------------
    def to_device(self, array: np.ndarray) -> cl.Buffer:
        a = np.ascontiguousarray(array)
        if a.nbytes == 0:
            return self.empty(16)
        return cl.Buffer(self.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=a)

    def upload(self, array: np.ndarray) -> cl.Buffer:
        """`array` copied into a pooled buffer. The copy blocks (the caller may change
        the array at once), so it also waits for the queue: use it where the queue is
        idle anyway, at the start of a call, and to_device where it is not."""
        a = np.ascontiguousarray(array)
        buf = self.empty(a.nbytes)
        if a.nbytes:
            cl.enqueue_copy(self.queue, buf, a)
        return buf

    def read_only(self, array: np.ndarray) -> cl.Buffer:
        """A read-only device view of a host array for the commands of one call: on a
        CPU device the array itself (USE_HOST_PTR, no copy, nothing allocated), elsewhere
        an upload() into a pooled buffer. The caller keeps the array alive and unchanged
        until its last command has run (every call ends in a blocking read)."""
        a = np.ascontiguousarray(array)
        if self.is_cpu and a.nbytes:
            return cl.Buffer(self.context, cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR,
                             hostbuf=a)
        return self.upload(a)

    def write_view(self, array: np.ndarray) -> cl.Buffer:
        """A buffer that one call's kernels write their results into, read back with
        fetch(): on a CPU device and from MAP_MIN bytes the (contiguous) array itself
        (USE_HOST_PTR, no copy out), else a pooled buffer."""
        if self._maps(array):
            return cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR,
                             hostbuf=array)
        return self.empty(array.nbytes)

    # A map and unmap costs ~35 us whatever the size; a blocking read ~18 us up to 64 KB,
    # ~25 at 256 KB, ~130 at 4 MB (PoCL pthread): small results are read.
    MAP_MIN = 256 * 1024

    def _maps(self, array: np.ndarray) -> bool:
        return self.is_cpu and array.nbytes >= self.MAP_MIN

    def fetch(self, buf: cl.Buffer, array: np.ndarray, wait: bool = True):
        """The contents of write_view(array)'s buffer into `array`: a map and unmap of
        the array's own buffer (the queue's commands finish first; no copy), or a read.
        With wait=False returns an event to wait on instead."""
        if self._maps(array):
            mapped, ev = cl.enqueue_map_buffer(self.queue, buf, cl.map_flags.READ, 0,
                                               array.shape, array.dtype, is_blocking=True)
            mapped.base.release(self.queue)
            return None
        ev = cl.enqueue_copy(self.queue, array, buf, is_blocking=wait)
        return None if wait else ev

    def empty(self, nbytes: int) -> cl.Buffer:
        """A READ_WRITE buffer of at least nbytes, from the device's BufferPool
        (bvhcl.pool): contents undefined."""
        return self.pool.take(max(int(nbytes), 16))

    def zeros(self, nbytes: int) -> cl.Buffer:
        nbytes = max(int(nbytes), 16)
        if nbytes <= 1 << 16:        # small: filled at creation, no queue command
            return self.to_device(np.zeros(nbytes // 4 + 1, np.uint32))
        buf = self.empty(nbytes)
        cl.enqueue_fill_buffer(self.queue, buf, np.uint32(0), 0, nbytes // 4 * 4)
        return buf

    def seed(self, bufs, values):
        """values[k] (uint32) into the first element of bufs[k], as device-to-device copies
        from one buffer filled at creation: a host write would wait for the queue to drain
        (pyopencl's NannyEvent blocks when dropped), ~90 us a sync on PoCL."""
        src = self.to_device(np.asarray(values, np.uint32))
        for k, buf in enumerate(bufs):
            cl.enqueue_copy(self.queue, buf, src, byte_count=4, src_offset=4 * k)

    def handoff_buffer(self, nbytes: int) -> cl.Buffer:
        """A buffer that kernels/handoff.h stores into: zeroed under OpenCL C 1.2, where
        those stores are atomic exchanges (a read-modify-write reads the old contents),
        else from empty()."""
        return self.zeros(nbytes) if self.cl_std == "CL1.2" else self.empty(nbytes)

    def read(self, buf: cl.Buffer, dtype, count: int) -> np.ndarray:
        out = np.empty(count, dtype=dtype)
        if count:
            cl.enqueue_copy(self.queue, out, buf)
        return out

    def read_all(self, *reads) -> list:
        """Several reads, (buffer, dtype, count) each, as arrays with one wait: all but the
        last are non-blocking, the last blocks and, the queue being in order, ends after
        them; their events are waited on too (a dropped non-blocking event would wait
        on its own). Every host sync costs ~90 us on PoCL."""
        outs = [np.empty(count, dtype=dtype) for _, dtype, count in reads]
        pending = [cl.enqueue_copy(self.queue, out, buf, is_blocking=False)
                   for out, (buf, _, count) in zip(outs[:-1], reads[:-1]) if count]
        if reads and reads[-1][2]:
            cl.enqueue_copy(self.queue, outs[-1], reads[-1][0])
        for ev in pending:
            ev.wait()
        return outs

    def read_scalar(self, buf: cl.Buffer, dtype=np.uint32):
        out = np.empty(1, dtype=dtype)
        cl.enqueue_copy(self.queue, out, buf)
        return out[0]

    # --- launches ----------------------------------------------------------------
    def run(self, kernel: cl.Kernel, n: int, *args, local: int = 64,
            timer: Timer | None = None, stage: str | None = None):
        """Launch `kernel` over n work-items, rounded up to the local size (kernels
        bounds-check). The local size is always given: PoCL compiles each new local size
        again, so a few fixed sizes keep compiles rare. Python ints become uint32 and
        floats float32 arguments. The first launch of a kernel fixes its scalar
        argument types (pyopencl then packs scalars directly: ~1 us per launch instead of
        ~10 us per scalar argument)."""
        if n <= 0:
            return None
        conv = [_SCALAR_ARG.get(type(a), _convert)(a) for a in args]
        gsize = ((n + local - 1) // local) * local
        with self._launch:
            if kernel not in self._scalar_types:
                types = [a.dtype if isinstance(a, np.generic) else None for a in conv]
                kernel.set_scalar_arg_dtypes(types)
                self._scalar_types[kernel] = types
            ev = kernel(self.queue, (gsize,), (local,), *conv)
        if timer is not None:
            timer.add(stage or kernel.function_name, ev)
        return ev

    def finish(self):
        self.queue.finish()
