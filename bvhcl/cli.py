"""Command line: `bvhcl devices | build | trace | demo | bench | stress`."""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def _load(path):
    from . import scenes
    from .mesh import Mesh
    if path in (None, "default"):
        return "default scene", scenes.default_scene()
    return path, Mesh.load(path)


def _time_build(mesh, method, runs, **kw):
    """Warm-up build (compiles), then the median of `runs` builds' device times."""
    from .bvh import build
    bvh = build(mesh, method=method, **kw)
    compile_s = bvh.compile_seconds
    walls, totals = [], []
    for _ in range(runs):
        bvh = build(mesh, method=method, **kw)
        walls.append(bvh.timings["wall"])
        totals.append(bvh.timings["total"])
    return bvh, statistics.median(walls), compile_s


def _make_rays(mesh, kind, n):
    from . import rays
    if kind == "camera":
        side = max(1, int(round(np.sqrt(n))))
        return rays.camera_rays(mesh, side, side)
    return rays.random_rays(mesh, n, seed=0)


def _time_trace(fn, o, d, runs=5):
    fn(o, d)           # full size: the first few full-size traces of a process run slow
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn(o, d)
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def cmd_devices(args):
    from .device import devices
    for i, d in enumerate(devices()):
        print(f"[{i}] {d.name}  ({d.cl_device.max_compute_units} compute units, "
              f"{d.cl_device.version.strip()})")


def cmd_build(args):
    from .bvh import build, save_target
    if args.out is not None:
        save_target(args.out)                 # a bad --out before the build, not after
    name, mesh = _load(args.mesh)
    bvh = build(mesh, method=args.method, leaf_size=args.leaf_size, device=args.device)
    if args.runs > 1:
        bvh, wall, _ = _time_build(mesh, args.method, args.runs - 1, leaf_size=args.leaf_size,
                                   device=args.device)
    bvh.validate()
    print(f"{name}: {mesh.n_faces} triangles, method {args.method}, device {bvh._device.name}")
    for k, v in bvh.stats().items():
        if k != "leaf_size_hist":
            print(f"  {k:18s} {v:.4g}" if isinstance(v, float) else f"  {k:18s} {v}")
    print("  stage timings (device, ms):")
    for k, v in bvh.timings.items():
        print(f"    {k:14s} {v * 1e3:9.2f}")
    print(f"  compile (first build, s) {bvh.compile_seconds:.2f}")
    if args.out is not None:
        bvh.save(args.out)
        print(f"saved {args.out}")


def cmd_trace(args):
    from .bvh import build
    from .reference import EmbreeReference, compare_hits
    name, mesh = _load(args.mesh)
    bvh = build(mesh, method=args.method, device=args.device)
    o, d = _make_rays(mesh, args.rays, args.n)
    hits, t_bvh = _time_trace(bvh.intersect, o, d)
    ref = EmbreeReference(mesh)
    want, t_emb = _time_trace(ref.intersect, o, d)
    cmp = compare_hits(hits, want)
    n = len(o)
    print(f"{name}: {mesh.n_faces} triangles, {n} {args.rays} rays, method {args.method}")
    print(f"  bvhcl   {n / t_bvh / 1e6:8.2f} Mrays/s   ({bvh._device.name})")
    print(f"  embreex {n / t_emb / 1e6:8.2f} Mrays/s   ratio bvhcl/embree {t_emb / t_bvh:.2f}x")
    print(f"  hits {int((hits.prim >= 0).sum())}, mismatches vs Embree {cmp['mismatches']} "
          f"({cmp['mismatch_fraction']:.2e}), max rel t error {cmp['max_rel_t_error']:.2e}")
    return 0 if cmp["mismatches"] == 0 else 1


def cmd_demo(args):
    from . import methods
    from .reference import EmbreeReference, compare_hits
    name, mesh = _load(args.mesh)
    cam = _make_rays(mesh, "camera", 512 * 512)
    rnd = _make_rays(mesh, "random", 200_000)
    t0 = time.perf_counter()
    ref = EmbreeReference(mesh)
    emb_build = ref.build_seconds
    want_c, t_ec = _time_trace(ref.intersect, *cam)
    want_r, t_er = _time_trace(ref.intersect, *rnd)
    print(f"{name}: {mesh.n_faces} triangles; camera {len(cam[0])} rays, random {len(rnd[0])} rays")
    hdr = (f"{'method':12s} {'build ms':>9s} {'SAH':>7s} {'depth':>5s} {'cam Mr/s':>9s} "
           f"{'rnd Mr/s':>9s} {'BVH8 cam':>9s} {'BVH8 rnd':>9s} {'mismatch':>9s}")
    print(hdr)
    print("-" * len(hdr))
    print(f"{'embreex':12s} {emb_build * 1e3:9.1f} {'':>7s} {'':>5s} {len(cam[0]) / t_ec / 1e6:9.2f} "
          f"{len(rnd[0]) / t_er / 1e6:9.2f} {'':>9s} {'':>9s} {'(truth)':>9s}")
    bad = 0
    for method in methods():
        bvh, wall, _ = _time_build(mesh, method, 3)
        bvh.validate()
        hc, t_c = _time_trace(bvh.intersect, *cam)
        hr, t_r = _time_trace(bvh.intersect, *rnd)
        wide = bvh.collapse(8)
        wc, t_wc = _time_trace(wide.intersect, *cam)
        wr, t_wr = _time_trace(wide.intersect, *rnd)
        mism = sum(compare_hits(h, w)["mismatches"] for h, w in
                   ((hc, want_c), (hr, want_r), (wc, want_c), (wr, want_r)))
        bad += mism
        st = bvh.stats()
        print(f"{method:12s} {wall * 1e3:9.1f} {st['sah']:7.2f} {st['depth_max']:5d} "
              f"{len(cam[0]) / t_c / 1e6:9.2f} {len(rnd[0]) / t_r / 1e6:9.2f} "
              f"{len(cam[0]) / t_wc / 1e6:9.2f} {len(rnd[0]) / t_wr / 1e6:9.2f} {mism:9d}")
    print(f"(build: median of 3 after a warm-up, compile excluded; traces: median of 5; device "
          f"{bvh._device.name}; {time.perf_counter() - t0:.1f} s total)")
    return 0 if bad == 0 else 1


# Subcommands with their own parsers: everything after the name is passed through.
PASS_THROUGH = {"bench": "bench", "stress": "stress"}


def device_spec(text: str):
    """argparse type for --device: a bare number is the index `bvhcl devices` prints (as
    bvhcl.get_device(int)); anything else a name substring or pyopencl's 'P:D'."""
    return int(text) if text.strip().isdigit() else text


DEVICE_HELP = "index from `bvhcl devices`, a name substring, or 'platform:device'"


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def run_reporting_errors(prog: str, fn, *args) -> int:
    """fn(*args)'s exit status; a ValueError or OSError (bad input: a missing file, an
    option the library refuses) becomes one 'prog: error: ...' line and status 2, as
    argparse reports its own errors, instead of a traceback."""
    try:
        return fn(*args) or 0
    except (ValueError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2


def main(argv=None):
    from . import methods
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in PASS_THROUGH:
        import importlib
        module = importlib.import_module(f".{PASS_THROUGH[argv[0]]}", __package__)
        return run_reporting_errors(f"bvhcl {argv[0]}", module.main, argv[1:])
    p = argparse.ArgumentParser(prog="bvhcl", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    dv = sub.add_parser("devices", help="list OpenCL devices, CPU first")
    b = sub.add_parser("build", help="build a BVH and print its stats and stage timings")
    b.add_argument("mesh", nargs="?", default="default")
    b.add_argument("--method", default="binned_sah" if "binned_sah" in methods() else "midpoint",
                   choices=methods() + ["auto"])
    b.add_argument("--leaf-size", type=int, default=4)
    b.add_argument("--runs", type=positive_int, default=1, help="builds to take the median of")
    b.add_argument("--device", type=device_spec, default=None, help=DEVICE_HELP)
    b.add_argument("--out", default=None, help="save the BVH (.npz)")
    t = sub.add_parser("trace", help="trace rays; Mrays/s and agreement with Embree")
    t.add_argument("mesh", nargs="?", default="default")
    t.add_argument("--method", default="binned_sah" if "binned_sah" in methods() else "midpoint",
                   choices=methods() + ["auto"])
    t.add_argument("--rays", choices=["camera", "random"], default="camera")
    t.add_argument("--n", type=positive_int, default=262_144)
    t.add_argument("--device", type=device_spec, default=None, help=DEVICE_HELP)
    sub.add_parser("bench", help="benchmark suite (python -m bvhcl bench --help)")
    sub.add_parser("stress", help="stress suite table (python -m bvhcl stress --help)")
    dm = sub.add_parser("demo", help="build + trace the bundled scene with every method")
    dm.add_argument("mesh", nargs="?", default="default")
    args, rest = p.parse_known_args(argv)
    if rest:        # with the subcommand's usage, which lists the options it has
        {"devices": dv, "build": b, "trace": t, "demo": dm}.get(args.cmd, p).error(
            "unrecognized arguments: " + " ".join(rest))
    handler = {"devices": cmd_devices, "build": cmd_build, "trace": cmd_trace, "demo": cmd_demo}
    return run_reporting_errors(f"bvhcl {args.cmd}", handler[args.cmd], args)


if __name__ == "__main__":
    sys.exit(main())
