"""Ray queries on the device (kernels/traverse.cl): input checks, launch, results."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .cost import real_number
from .device import Device
from .mesh import as_array, is_real_dtype

STACK_SIZES = (32, 64, 128, 256)   # few sizes: each one is a separate compiled program
MAX_DEPTH = STACK_SIZES[-1] - 1    # the deepest tree traversal takes (stack_size)
LOCAL_SIZE = 64


class Hits(NamedTuple):
    """Closest hits: t (float32, inf on a miss), prim (int32 face index, -1 on a miss),
    u, v (float32; p = (1-u-v) v0 + u v1 + v v2). steps: (n, 2) uint32 nodes visited and
    triangles tested per ray, when asked for."""
    t: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray
    steps: np.ndarray | None = None


def stack_size(depth: int) -> int:
    for s in STACK_SIZES:
        if depth + 1 <= s:
            return s
    raise ValueError(f"tree depth {depth} exceeds the largest traversal stack {STACK_SIZES[-1]}")


def check_rays(origins, directions, tmin, tmax, finite=True):
    """float32 (n, 3) arrays and per-ray or scalar limits; ValueError naming what's wrong.
    A zero-length direction (all components zero or subnormal: kernels/ray.h
    ray_dir_zero, on every device) is not an error: that ray misses. tmin may be negative
    (hits behind the origin); tmin >= tmax makes the ray miss. finite=False leaves the
    NaN / Inf check of origins and directions to the caller: the trace kernels flag such
    rays themselves (raise_bad_rays), which saves a host pass over the rays (~0.4 ms per
    262k)."""
    o = as_array("origins", origins)
    d = as_array("directions", directions)
    for name, a in (("origins", o), ("directions", d)):
        if not is_real_dtype(a.dtype):
            raise ValueError(f"{name}: expected a float array, got dtype {a.dtype}")
        if a.ndim not in (1, 2) or a.shape[-1] != 3:
            raise ValueError(f"{name}: expected shape (n, 3) or (3,), got {a.shape}")
    if o.ndim == 1 and d.ndim == 1:
        o, d = o[None], d[None]
    elif o.ndim == 1:
        o = np.broadcast_to(o, d.shape)
    elif d.ndim == 1:
        d = np.broadcast_to(d, o.shape)
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} must have the same shape")
    n = len(o)
    with np.errstate(over="ignore"):          # float64 beyond float32: caught just below
        o = np.ascontiguousarray(o, dtype=np.float32)
        d = np.ascontiguousarray(d, dtype=np.float32)
    if finite:
        raise_bad_rays(o, d)
    lims = []
    for name, lim in (("tmin", tmin), ("tmax", tmax)):
        if isinstance(lim, int) and not isinstance(lim, bool):
            lim = real_number(name, lim)      # beyond int64 numpy would make an object
        a = as_array(name, lim)
        if not is_real_dtype(a.dtype):
            raise ValueError(f"{name}: expected a real number or array, got "
                             f"{f'dtype {a.dtype}' if a.ndim else repr(lim)}")
        if a.ndim == 0:
            x = float(a)
            if x != x:
                raise ValueError(f"{name}: is NaN")
            lims.append((None, _ceil_float32_scalar(x)))
            continue
        a = a.astype(np.float64)
        if a.shape != (n,):
            raise ValueError(f"{name}: expected a scalar or shape ({n},), got {a.shape}")
        if np.isnan(a).any():
            raise ValueError(f"{name}: {int(np.isnan(a).sum())} values are NaN; first is ray "
                             f"{int(np.flatnonzero(np.isnan(a))[0])}")
        lims.append((np.ascontiguousarray(_ceil_float32(a)), 0.0))
    return o, d, lims[0], lims[1]


def _ceil_float32(a: np.ndarray) -> np.ndarray:
    """The least float32 >= each value: for a float32 t, t >= x and t < x hold exactly
    when they hold against it, so float64 limits keep tmin <= t < tmax (rounded to
    nearest, tmin = 4 + 1e-9 still let a hit at t = 4 through, and tmax = 4 + 1e-9 lost it)."""
    with np.errstate(over="ignore"):
        f = a.astype(np.float32)
    low = f.astype(np.float64) < a
    return np.where(low, np.nextafter(f, np.float32(np.inf)), f).astype(np.float32)


def _ceil_float32_scalar(x: float) -> float:
    """_ceil_float32 of one value, without numpy's per-call cost on 0-d arrays (~10 us
    for a query's two limits)."""
    with np.errstate(over="ignore"):
        f = np.float32(x)
    if float(f) < x:
        f = np.nextafter(f, np.float32(np.inf))
    return float(f)


def raise_bad_rays(o, d):
    """ValueError naming the first ray of o or d (float32 (n, 3)) with NaN or Inf, if any."""
    for name, a in (("origins", o), ("directions", d)):
        if np.isfinite(a).all():              # fast path: one flat pass (20x faster)
            continue
        idx = np.flatnonzero(~np.isfinite(a).all(axis=1))
        raise ValueError(f"{name}: {len(idx)} rays have NaN or Inf (or overflow float32); "
                         f"first is ray {idx[0]} {a[idx[0]].tolist()}")


def query_defines(any_hit: bool, want_uv: bool, count_steps: bool, tri_scale: float = 1.0,
                  **base) -> dict:
    """Compile-time options of a trace kernel: only the outputs the query asks for are
    compiled in (u, v never for any hit), and the triangle units' scaling only for a
    tree that has one (kernels/ray.h TRI_SCALED)."""
    defines = dict(base)
    if tri_scale != 1.0:
        defines["TRI_SCALED"] = True
    if any_hit:
        defines["ANY_HIT"] = True
    if want_uv and not any_hit:
        defines["WANT_UV"] = True
    if count_steps:
        defines["COUNT_STEPS"] = True
    return defines


def miss_results(n: int, any_hit: bool, count_steps: bool):
    """(t, prim, u, v, steps) for n rays that hit nothing."""
    return (np.full(n, np.inf, np.float32), np.full(n, 0 if any_hit else -1, np.int32),
            np.zeros(n, np.float32), np.zeros(n, np.float32),
            np.zeros((n, 2), np.uint32) if count_steps else None)


def trace(dev: Device, nodes_buf, n_nodes: int, tris_buf, tri_scale: float, prims_buf,
          depth: int, origins, directions, tmin, tmax, any_hit=False, want_uv=True,
          count_steps=False):
    o, d, (tmin_a, tmin_s), (tmax_a, tmax_s) = check_rays(origins, directions, tmin, tmax,
                                                          finite=False)
    n = len(o)
    defines = query_defines(any_hit, want_uv, count_steps, tri_scale,
                            STACK_SIZE=stack_size(depth))
    if n == 0 or n_nodes == 0:
        raise_bad_rays(o, d)
        return miss_results(n, any_hit, count_steps)
    k = dev.kernels("traverse.cl", **defines)["trace"]
    ob, db, tmin_b, tmax_b = ray_buffers(dev, o, d, tmin_a, tmax_a)
    out = result_buffers(dev, n, count_steps)
    dev.run(k, n, nodes_buf, n_nodes, tris_buf, float(tri_scale), prims_buf, ob, db, n, tmin_b,
            tmax_b, float(tmin_s), float(tmax_s), *out[1], local=LOCAL_SIZE)
    return read_results(dev, out, n, "traversal", o, d)


def ray_buffers(dev: Device, o, d, tmin_a, tmax_a):
    """The rays of a query as read-only device buffers (in place on a CPU device)."""
    return (dev.read_only(o), dev.read_only(d),
            dev.read_only(tmin_a) if tmin_a is not None else None,
            dev.read_only(tmax_a) if tmax_a is not None else None)


def result_buffers(dev: Device, n: int, count_steps: bool):
    """Outputs of a trace kernel, host arrays and their device buffers (Device.write_view:
    on a CPU the kernel writes into the arrays themselves): four planes of n floats
    (ray.h's store_result: t, prim, u, v), and two step counters per ray when asked for."""
    planes = np.empty((4, n), np.float32)
    steps = np.zeros((n, 2), np.uint32) if count_steps else None
    return (planes, steps), (dev.write_view(planes), dev.write_view(steps) if count_steps else None)


def read_results(dev: Device, out, n: int, what: str, o, d):
    """(t, prim, u, v, steps) of n rays from result_buffers' (arrays, buffers), with one
    wait (every host sync costs ~60-90 us on PoCL). ValueError if the kernel flagged a
    ray with NaN or Inf (prim -3; o, d: the rays, to name it), RuntimeError if a ray
    overflowed its stack (prim -2)."""
    (planes, steps), (out_b, s_b) = out
    pending = dev.fetch(out_b, planes, wait=steps is None)
    if steps is not None:
        dev.fetch(s_b, steps)
        if pending is not None:
            pending.wait()
    out_t, out_prim, out_u, out_v = planes[0], planes[1].view(np.int32), planes[2], planes[3]
    if (out_prim < -1).any():
        if (out_prim == -3).any():
            raise_bad_rays(o, d)
        raise RuntimeError(f"{what} stack overflow: the tree is deeper than its recorded depth")
    return out_t, out_prim, out_u, out_v, steps
