"""Device radix sort (bvhcl.prims.radix_sort) against numpy.argsort(kind="stable") on
1M and 4M (key, index) pairs: 30-bit keys (LBVH's Morton codes), full 32-bit keys and
63-bit keys in uint64. Medians of --runs after a warm-up; device time is the profiled
kernel time, wall adds enqueue and the final finish (upload excluded).

    python bench/bench_sort.py [--quick] [--runs 5] [--out bench/results/sort.md]"""
from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

import bvhcl
from bvhcl.device import Timer
from bvhcl.prims import radix_sort


def bench_device(dev, keys, bits, runs):
    n = len(keys)
    kb, vb = dev.to_device(keys), dev.to_device(np.arange(n, dtype=np.uint32))
    walls, devs = [], []
    for r in range(runs + 1):                     # the first run compiles and warms up
        t = Timer()
        dev.finish()
        t0 = time.perf_counter()
        ko, vo = radix_sort(dev, kb, vb, n, key_bits=bits, timer=t, key_dtype=keys.dtype)
        dev.finish()
        wall = time.perf_counter() - t0
        if r:
            walls.append(wall)
            devs.append(sum(t.seconds().values()))
    got = dev.read(vo, np.uint32, n)
    return float(np.median(walls)), float(np.median(devs)), got


def bench_numpy(keys, runs):
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        order = np.argsort(keys, kind="stable")
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), order


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1M pairs only, 3 runs")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "sort.md"))
    a = ap.parse_args(argv)
    runs = 3 if a.quick else a.runs
    sizes = [1_000_000] if a.quick else [1_000_000, 4_000_000]
    dev = bvhcl.get_device()
    rng = np.random.default_rng(0)
    rows = ["| pairs | keys | numpy argsort stable (ms) | device sort wall (ms) | device time (ms) "
            "| speed-up (wall) |", "|---:|---|---:|---:|---:|---:|"]
    for n in sizes:
        for label, bits, dtype in (("uint32, 30-bit", 30, np.uint32), ("uint32, 32-bit", 32, np.uint32),
                                   ("uint64, 63-bit", 63, np.uint64)):
            keys = rng.integers(0, 2**bits, n, dtype=np.uint64).astype(dtype)
            wall, dt, got = bench_device(dev, keys, bits, runs)
            np_s, want = bench_numpy(keys, runs)
            assert (got == want).all(), "device sort disagrees with numpy"
            rows.append(f"| {n:,} | {label} | {np_s * 1e3:.1f} | {wall * 1e3:.1f} | {dt * 1e3:.1f} "
                        f"| {np_s / wall:.1f}x |")
            print(rows[-1], flush=True)
    text = (f"# Device radix sort vs numpy.argsort(kind='stable')\n\nDevice: {dev.name}; "
            f"median of {runs} runs after a warm-up.\n\n" + "\n".join(rows) + "\n")
    pathlib.Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
