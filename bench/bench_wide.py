"""Wide BVH benchmark: Mrays/s of the binary, BVH4 and BVH8 (SAH-optimal and greedy
collapse) traversals against embreex on the same rays in the same run, and the SAH of
the wide trees. Writes bench/results/wide.md.

    python bench/bench_wide.py            # icosphere(8) and every mesh in ../shared/meshes
    python bench/bench_wide.py --quick    # three scenes, fewer rays
    python bench/bench_wide.py --scenes crytek_sponza,icosphere7 --method binned_sah

Rays/s are end to end through the public API (bvh.intersect / .occluded: input checks,
copies, kernel, read-back; embreex through bvhcl.reference.EmbreeReference), medians
of --reps runs after a warm-up, interleaved between Embree and the layouts; "kernel"
columns are the device-profiled trace kernel alone (median of the same runs). Compile
time is excluded (warm-up). Wide trees trace packets (the default); the BVH8 sah tree is
also traced ray by ray (packets=False) in the same runs."""
from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bvhcl  # noqa: E402
from bvhcl import rays, scenes  # noqa: E402
from bvhcl.reference import EmbreeReference, compare_hits  # noqa: E402

MESH_DIR = pathlib.Path(os.environ.get("BVHCL_MESHES", ROOT.parent / "shared" / "meshes"))
VARIANTS = [("BVH4 greedy", 4, "greedy"), ("BVH4 sah", 4, "sah"),
            ("BVH8 greedy", 8, "greedy"), ("BVH8 sah", 8, "sah")]
SINGLE = "BVH8 sah single"      # the BVH8 sah tree traced ray by ray (packets=False)


def load_scene(name):
    if name.startswith("icosphere"):
        return scenes.icosphere(int(name[len("icosphere"):] or 8))
    if name == "default_scene":
        return scenes.default_scene()
    for p in sorted(MESH_DIR.glob(name + ".*")):
        if p.suffix in (".ply", ".obj", ".stl"):
            return bvhcl.Mesh.load(p)
    raise SystemExit(f"scene {name!r} not found in {MESH_DIR}")


def all_meshes():
    return sorted({p.stem for p in MESH_DIR.glob("*") if p.suffix in (".ply", ".obj", ".stl")})


class Timed:
    def __init__(self, result, kernel_seconds):
        self.result, self.kernel_seconds = result, kernel_seconds


def timed_together(fns, reps):
    """Each fn's result (from its warm-up, which also compiles) and median seconds, the
    runs interleaved round-robin so that the machine's drift (other tenants: a layout's
    five back-to-back runs could all land in one burst) hits every fn alike. A fn that
    returns a Timed(result, kernel seconds) also gets its median kernel seconds."""
    outs = [fn() for fn in fns]
    ts = [[] for _ in fns]
    ks = [[] for _ in fns]
    for _ in range(reps):
        for fn, t, k in zip(fns, ts, ks):
            t0 = time.perf_counter()
            r = fn()
            t.append(time.perf_counter() - t0)
            if isinstance(r, Timed):
                k.append(r.kernel_seconds)
    outs = [o.result if isinstance(o, Timed) else o for o in outs]
    return outs, [statistics.median(t) for t in ts], \
        [statistics.median(k) if k else None for k in ks]


def bench_scene(name, args):
    mesh = load_scene(name)
    ref = EmbreeReference(mesh)
    t0 = time.perf_counter()
    bvh = bvhcl.build(mesh, method=args.method)
    build_s = time.perf_counter() - t0
    wides = {}
    for label, W, cm in VARIANTS:
        bvh.collapse(W, cm)                      # warm-up compile
        t0 = time.perf_counter()
        wb = bvh.collapse(W, cm)
        wides[label] = (wb, time.perf_counter() - t0)
    side = args.camera
    co, cd = rays.camera_rays(mesh, side, side)
    ro, rd = rays.random_rays(mesh, args.random, seed=7)
    primary = bvh.intersect(co, cd)
    so, sd, smin, smax = rays.shadow_rays(mesh, primary.t, co, cd)
    kinds = {"camera": (co, cd, 0.0, np.inf, False), "random": (ro, rd, 0.0, np.inf, False),
             "shadow": (so, sd, smin, smax, True)}
    rows = []
    for kind, (o, d, tmin, tmax, any_hit) in kinds.items():
        n = len(o)
        if n == 0:
            continue
        row = {"scene": name, "tris": mesh.n_faces, "kind": kind, "rays": n}
        query = "occluded" if any_hit else "intersect"

        def tree_fn(t, kernel, **kw):
            def fn():
                r = getattr(t, query)(o, d, tmin, tmax, **kw)
                return Timed(r, t.last_kernel_seconds) if kernel else r
            return fn
        # the single-ray run between the binary tree and the wide ones: each traversal
        # then follows one of another tree over the same triangles (a run right after
        # the same tree finds its nodes in cache: up to 20% faster on random rays)
        fns = [lambda: getattr(ref, query)(o, d, tmin, tmax), tree_fn(bvh, False),
               tree_fn(wides["BVH8 sah"][0], True, packets=False)]
        fns += [tree_fn(wb, True) for wb, _ in wides.values()]
        outs, secs, kern = timed_together(fns, args.reps)
        want = outs[0]

        def mismatches(got):
            return int((got != want).sum()) if any_hit else compare_hits(got, want)["mismatches"]
        row["binary mismatches"] = mismatches(outs[1])
        row["embree"] = n / secs[0] / 1e6
        row["binary"] = n / secs[1] / 1e6
        mism = 0
        for j, label in enumerate(wides):
            mism += mismatches(outs[3 + j])
            row[label] = n / secs[3 + j] / 1e6
            row[label + " kernel"] = n / kern[3 + j] / 1e6
        mism += mismatches(outs[2])
        row[SINGLE] = n / secs[2] / 1e6
        row[SINGLE + " kernel"] = n / kern[2] / 1e6
        row["mismatches"] = mism
        rows.append(row)
        print(f"{name:24s} {kind:7s} embree {row['embree']:6.2f}  binary {row['binary']:6.2f}  " +
              "  ".join(f"{lab} {row[lab]:6.2f}" for lab, _, _ in VARIANTS) +
              f"  {SINGLE} {row[SINGLE]:6.2f}  (kernels: BVH8 sah {row['BVH8 sah kernel']:.2f}, "
              f"single {row[SINGLE + ' kernel']:.2f}) mismatches {mism} "
              f"(binary {row['binary mismatches']})", flush=True)
    tree = {"scene": name, "tris": mesh.n_faces, "build_s": build_s,
            "binary_sah": bvh.stats()["sah"]}
    for label, (wb, secs) in wides.items():
        st = wb.stats()
        tree[label] = (st["sah"], st["fill_rate"], st["nodes"], st["depth"], secs)
    return rows, tree


def markdown(rows, trees, args):
    dev = bvhcl.get_device()
    out = ["# Wide BVH traversal (bench/bench_wide.py)", "",
           f"Device: {dev.name}. Binary trees: `{args.method}`. Rays/s end to end "
           f"(public API), medians of {args.reps} after a warm-up, interleaved between Embree and every layout; camera {args.camera}², "
           f"random {args.random}, shadow = any-hit rays from the camera hits. Embreex is "
           "measured in the same run (one thread). Wide trees trace packets of 8 rays (the "
           "default); `BVH8 sah single` is the BVH8 sah tree with `packets=False` (one ray "
           "per work-item), `packets/single` their ratio. Mismatches: rays where a wide "
           "traversal (all five summed) or the binary tree disagrees with Embree beyond a "
           "tie (compare_hits).", "",
           "| scene | tris | rays | embree | binary | BVH4 greedy | BVH4 sah | BVH8 greedy | "
           "BVH8 sah | BVH8 sah kernel | BVH8 sah single | packets/single | BVH8/binary | "
           "BVH8/embree | wide mismatches (binary) |",
           "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['scene']} | {r['tris']:,} | {r['kind']} | {r['embree']:.2f} | "
                   f"{r['binary']:.2f} | {r['BVH4 greedy']:.2f} | {r['BVH4 sah']:.2f} | "
                   f"{r['BVH8 greedy']:.2f} | {r['BVH8 sah']:.2f} | {r['BVH8 sah kernel']:.2f} | "
                   f"{r[SINGLE]:.2f} | {r['BVH8 sah'] / r[SINGLE]:.2f}x | "
                   f"{r['BVH8 sah'] / r['binary']:.2f}x | {r['BVH8 sah'] / r['embree']:.2f}x | "
                   f"{r['mismatches']} ({r['binary mismatches']}) |")
    out += ["", "Geometric means over the scenes, per ray kind:", "",
            "| rays | BVH8/binary | BVH8/embree | packets/single | rows BVH8/binary >= 1.5 | "
            "rows BVH8/embree >= 2 |", "|---|---:|---:|---:|---:|---:|"]
    for kind in ("camera", "random", "shadow"):
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        gm = lambda xs: float(np.exp(np.mean(np.log(xs))))  # noqa: E731
        bb = [r["BVH8 sah"] / r["binary"] for r in rs]
        be = [r["BVH8 sah"] / r["embree"] for r in rs]
        ps = [r["BVH8 sah"] / r[SINGLE] for r in rs]
        out.append(f"| {kind} | {gm(bb):.2f}x | {gm(be):.2f}x | {gm(ps):.2f}x | "
                   f"{sum(x >= 1.5 for x in bb)} of {len(rs)} | "
                   f"{sum(x >= 2.0 for x in be)} of {len(rs)} |")
    out += ["", "## Trees: SAH (normalised, C_trav = C_isect = 1), fill rate (children per node), "
            "nodes, depth, collapse seconds (wall)", "",
            "| scene | binary SAH | " + " | ".join(lab for lab, _, _ in VARIANTS) + " |",
            "|---|---:|" + "---|" * len(VARIANTS)]
    for t in trees:
        cells = [f"{t[lab][0]:.2f} / {t[lab][1]:.2f} / {t[lab][2]:,} / {t[lab][3]} / "
                 f"{t[lab][4] * 1e3:.0f} ms" for lab, _, _ in VARIANTS]
        out.append(f"| {t['scene']} | {t['binary_sah']:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="three scenes, fewer rays")
    ap.add_argument("--scenes", help="comma-separated scene names (icosphereN, default_scene, "
                                     "or mesh names in the shared meshes)")
    ap.add_argument("--method", default=None, help="binary builder (default binned_sah, "
                                                   "else the first registered)")
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "wide.md"))
    args = ap.parse_args(argv)
    if args.method is None:
        args.method = "binned_sah" if "binned_sah" in bvhcl.methods() else bvhcl.methods()[0]
    args.camera = 256 if args.quick else 512
    args.random = 65536 if args.quick else 262144
    args.reps = args.reps or (3 if args.quick else 9)    # single rows move ~20% at 5 here
    if args.scenes:
        names = args.scenes.split(",")
    elif args.quick:
        names = ["default_scene", "stanford_bunny", "crytek_sponza"]
    else:
        names = ["icosphere8"] + all_meshes()
    rows, trees = [], []
    for name in names:
        r, t = bench_scene(name, args)
        rows += r
        trees.append(t)
    md = markdown(rows, trees, args)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(md)
    print(md)


if __name__ == "__main__":
    main()
