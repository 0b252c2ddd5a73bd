"""SAH builders: quality (binned vs the exact sweep) and binned SAH build speed vs Embree.

    .venv/bin/python bench/bench_sah.py [--quick] [--runs N] [--out bench/results/sah.md]

(1) Quality: for every mesh in the shared meshes (BVHCL_MESHES or ../shared/meshes),
    the SAH cost of binned SAH with 32 and 8 bins relative to sweep SAH, same leaf
    policy and cost model (defaults). Targets: within 2% (32 bins) and 5% (8 bins).
(2) Speed: binned SAH build on icosphere(8) and crytek_sponza, median of --runs runs
    after a warm-up build (compile excluded), as a ratio to Embree's build (embreex
    scene commit) measured in the same process, interleaved with ours; per-stage device
    times from bvh.timings; plus the sweep SAH build time on icosphere(8).
--quick: meshes up to 100k triangles for quality, crytek_sponza only for speed.
Prints markdown tables and writes them to --out.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import time

import bvhcl
from bvhcl import scenes
from bvhcl.reference import EmbreeReference

ROOT = pathlib.Path(__file__).resolve().parents[1]
MESH_DIR = pathlib.Path(os.environ.get("BVHCL_MESHES", ROOT.parent / "shared" / "meshes"))
STAGES = ("bounds", "setup", "bin", "partition", "small", "finalize")


def mesh_paths():
    return sorted(p for p in MESH_DIR.glob("*") if p.suffix in (".ply", ".obj", ".stl"))


def quality(quick: bool):
    rows = ["| mesh | triangles | sweep SAH | binned 32 | vs sweep | binned 8 | vs sweep |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    worst32 = worst8 = 0.0
    for path in mesh_paths():
        mesh = bvhcl.Mesh.load(path)
        if quick and mesh.n_faces > 100_000:
            continue
        sweep = bvhcl.build(mesh, method="sweep_sah").stats()["sah"]
        b32 = bvhcl.build(mesh, method="binned_sah", bins=32).stats()["sah"]
        b8 = bvhcl.build(mesh, method="binned_sah", bins=8).stats()["sah"]
        r32, r8 = b32 / sweep - 1, b8 / sweep - 1
        worst32, worst8 = max(worst32, r32), max(worst8, r8)
        rows.append(f"| {path.stem} | {mesh.n_faces:,} | {sweep:.3f} | {b32:.3f} | {r32:+.2%} "
                    f"| {b8:.3f} | {r8:+.2%} |")
        print(rows[-1], flush=True)
    rows.append(f"\nWorst: 32 bins {worst32:+.2%} (target <= +2%), 8 bins {worst8:+.2%} "
                f"(target <= +5%). Positive = binned costs more than the sweep.")
    return rows


def speed(quick: bool, runs: int):
    cases = {} if quick else {"icosphere(8)": scenes.icosphere(8)}
    sponza = MESH_DIR / "crytek_sponza.ply"
    if sponza.exists():
        cases["crytek_sponza"] = bvhcl.Mesh.load(sponza)
    bvhcl.build(scenes.icosphere(2))                      # compile
    head = "| scene | triangles | embree build s | binned wall s | ratio (wall) | device total s | ratio (device) | " + \
        " | ".join(STAGES) + " |"
    rows = [head, "|" + "---|" * (7 + len(STAGES))]
    for name, mesh in cases.items():
        bvhcl.build(mesh)                                 # warm-up
        ours, emb = [], []
        for _ in range(runs):                             # interleaved: same machine load
            emb.append(EmbreeReference(mesh).build_seconds)
            ours.append(bvhcl.build(mesh).timings)
        e = statistics.median(emb)
        wall = statistics.median(t["wall"] for t in ours)
        total = statistics.median(t["total"] for t in ours)
        stages = " | ".join(f"{statistics.median(t.get(s, 0.0) for t in ours):.3f}" for s in STAGES)
        rows.append(f"| {name} | {mesh.n_faces:,} | {e:.3f} | {wall:.3f} | {wall / e:.2f} | "
                    f"{total:.3f} | {total / e:.2f} | {stages} |")
        print(rows[-1], flush=True)
    rows.append("\nMedians of %d runs after a warm-up; compile excluded; ratio = ours / Embree "
                "(< 1: faster). Stage columns: device seconds per stage (bvh.timings)." % runs)
    if "icosphere(8)" in cases:
        mesh = cases["icosphere(8)"]
        bvhcl.build(scenes.icosphere(2), method="sweep_sah")
        t0 = time.perf_counter()
        bvh = bvhcl.build(mesh, method="sweep_sah")
        w = time.perf_counter() - t0
        rows.append(f"\nsweep_sah on icosphere(8) ({mesh.n_faces:,} triangles): {bvh.timings['wall']:.2f} s "
                    f"wall ({w:.2f} s with host conversions), device stages: " +
                    ", ".join(f"{k} {v:.3f}" for k, v in bvh.timings.items() if k not in ("wall",)))
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "sah.md"))
    args = ap.parse_args(argv)
    dev = bvhcl.devices()[0]
    out = [f"# SAH builders\n\nDevice: {dev.name}; {os.cpu_count()} CPUs; "
           f"{time.strftime('%Y-%m-%d %H:%M')}{' (--quick)' if args.quick else ''}\n",
           "## Quality: SAH cost relative to sweep SAH (leaf_size 4, max_leaf_size 8, C_t = C_i = 1)\n"]
    print("\n".join(out), flush=True)
    out += quality(args.quick)
    out += ["\n## Speed: binned SAH (32 bins) vs Embree, same process\n"]
    print(out[-1], flush=True)
    out += speed(args.quick, max(3, args.runs))
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text("\n".join(out) + "\n")
    print(f"\nwritten to {args.out}")


if __name__ == "__main__":
    sys.exit(main())
