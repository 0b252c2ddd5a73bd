"""The curves method="auto" follows: build time and SAH of every builder on icospheres of
80 to 1.3M triangles, Embree's build in the same run.

    python bench/bench_auto.py [--max-subdiv 8] [--out bench/results/auto.md]
"""
from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import bvhcl
from bvhcl import scenes
from bvhcl.builders import auto
from bvhcl.reference import EmbreeReference

SWEEP_MAX_SUBDIV = 7     # sweep SAH beyond 327k triangles takes seconds per build


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--max-subdiv", type=int, default=8)
    ap.add_argument("--out", default="bench/results/auto.md")
    args = ap.parse_args(argv)
    methods = [m for m in ("lbvh", "binned_sah", "ploc", "sweep_sah") if m in bvhcl.methods()]
    lines = ["# Build time and SAH by scene size (the evidence for method=\"auto\")\n",
             f"Device: {bvhcl.get_device().name}. Icospheres; build ms (median of 5 after a "
             "warm-up, compile excluded) and SAH. Command: `python bench/bench_auto.py`.\n",
             "| triangles | embreex ms | " + " | ".join(f"{m} ms, SAH" for m in methods) +
             " | auto fast / balanced / high |",
             "|---:|---:|" + "---:|" * len(methods) + "---|"]
    for k in range(1, args.max_subdiv + 1):
        mesh = scenes.icosphere(k)
        emb = statistics.median(EmbreeReference(mesh).build_seconds for _ in range(3))
        cells = []
        for m in methods:
            if m == "sweep_sah" and k > SWEEP_MAX_SUBDIV:
                cells.append("—")
                continue
            bvh = bvhcl.build(mesh, method=m)
            ts = []
            for _ in range(5 if k < 8 else 3):
                t0 = time.perf_counter()
                bvh = bvhcl.build(mesh, method=m)
                ts.append(time.perf_counter() - t0)
            cells.append(f"{statistics.median(ts) * 1e3:.2f}, {bvh.stats()['sah']:.2f}")
        picks = " / ".join(auto.choose(mesh.n_faces, q) for q in auto.QUALITIES)
        lines.append(f"| {mesh.n_faces:,} | {emb * 1e3:.2f} | " + " | ".join(cells) + f" | {picks} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)


if __name__ == "__main__":
    main()
