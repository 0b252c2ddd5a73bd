"""What the bottom-up hand-off's memory-model paths cost (kernels/handoff.h): the same
device builds with its own -cl-std (acq_rel counter, plain data; PoCL 3.0: CL3.0) and
with CL1.2 forced (the exchanged words as atomics, what Oclgrind and 1.2-only devices
run). Interleaved rounds, medians; the trees are checked bit-identical.

    python bench/bench_handoff.py [--quick] [--out bench/results/handoff.md]"""
from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import bvhcl
from bvhcl import scenes


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="icosphere(6), 3 rounds")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "handoff.md"))
    a = ap.parse_args(argv)
    sub, rounds = (6, 3) if a.quick else (8, 7)
    mesh = scenes.icosphere(sub)
    dev = bvhcl.get_device()
    native = dev.cl_std
    stds = [native] + (["CL1.2"] if native != "CL1.2" else [])
    times = {(std, what): [] for std in stds for what in ("lbvh", "collapse8")}
    trees = {}

    def use(std):                                  # programs are cached per -cl-std
        dev.cl_std = std

    try:
        for r in range(rounds + 1):                # round 0 compiles and warms up
            for std in stds:
                use(std)
                tb, b = timed(lambda: bvhcl.build(mesh, method="lbvh", device=dev))
                tw, w = timed(lambda: b.collapse(8))
                if r:
                    times[std, "lbvh"].append(tb)
                    times[std, "collapse8"].append(tw)
                trees[std] = (b.nodes.tobytes(), b.prim_ids.tobytes(), w.nodes.tobytes())
    finally:
        use(native)
    same = all(trees[s] == trees[native] for s in stds)
    assert same, "hand-off paths built different trees"
    rows = ["| -cl-std | hand-off | LBVH build (ms) | BVH8 SAH collapse (ms) |",
            "|---|---|---:|---:|"]
    for std in stds:
        how = "acq_rel counter, plain data" if std != "CL1.2" else "atomics on exchanged data"
        med = {w: statistics.median(times[std, w]) * 1e3 for w in ("lbvh", "collapse8")}
        rows.append(f"| {std} | {how} | {med['lbvh']:.1f} | {med['collapse8']:.1f} |")
    text = (f"# Bottom-up hand-off: memory-model paths\n\nDevice: {dev.name}; icosphere({sub}), "
            f"{len(mesh.faces):,} triangles; median of {rounds} interleaved rounds after a "
            f"warm-up. Trees bit-identical across paths: {same}. Command: "
            f"`python bench/bench_handoff.py`.\n\n" + "\n".join(rows) + "\n")
    pathlib.Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
