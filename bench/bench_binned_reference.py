"""Textbook binned SAH in numpy, against bvhcl's binned_sah and the sweep: is a mesh's
8-bin loss the binning's or the kernels'?

    .venv/bin/python bench/bench_binned_reference.py [MESH ...] [--bins K ...]
        [--sweep-above N ...] [--widen F ...]

Top-down on the host: in every node, K equal-width bins per axis over the centroid
bounds, the K-1 boundaries costed (C_trav = C_isect = 1, unnormalised as in
kernels/binned_sah.cl) and the cheapest taken; a leaf at <= 4 triangles, or when no split
is cheaper and it has <= 8 (the default LeafPolicy). No exact small-node splits, no
fewer bins in small nodes, no finalize collapse: the algorithm as the issue states it.
K = 0 is the sweep (every boundary between sorted centroids). --sweep-above N also
sweeps every node of more than N triangles, to see which levels hold the loss; --widen F
bins 8 over centroid bounds grown by F of a bin at each end (every boundary moved).
Prints each tree's SAH relative to the host sweep, beside bvhcl's binned_sah. Slow
(pure numpy): meshes up to ~100k triangles. Default mesh: japanese_bridge_garden.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import bvhcl  # noqa: E402
from bench_wide import load_scene  # noqa: E402

LEAF_SIZE, MAX_LEAF = 4, 8


def areas(lo, hi):
    d = np.maximum(hi - lo, 0.0)
    return 2.0 * (d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0])


def prefix_suffix(lo, hi):
    """Areas of the unions of the first k+1 and of the last n-k-1 of (lo, hi)."""
    left = areas(np.minimum.accumulate(lo), np.maximum.accumulate(hi))
    right = areas(np.minimum.accumulate(lo[::-1])[::-1], np.maximum.accumulate(hi[::-1])[::-1])
    return left[:-1], right[1:]


def best_split(blo, bhi, c, bins, widen=0.0):
    """(cost, left mask) of the cheapest split of one node, or (inf, None); widen: the
    bins span the centroid bounds grown by this fraction of a bin at each end (0: the
    textbook's), which moves every boundary."""
    n = len(c)
    best = (np.inf, None)
    clo, chi = c.min(0), c.max(0)
    for a in range(3):
        ext = chi[a] - clo[a]
        if ext <= 0:
            continue
        if bins == 0:
            order = np.argsort(c[:, a], kind="stable")
            al, ar = prefix_suffix(blo[order], bhi[order])
            nl = np.arange(1, n)
            cost = al * nl + ar * (n - nl)
            j = int(np.argmin(cost))
            if cost[j] < best[0]:
                left = np.zeros(n, bool)
                left[order[: j + 1]] = True
                best = (cost[j], left)
            continue
        pad = widen * ext / bins
        k = np.clip(((c[:, a] - (clo[a] - pad)) * (bins * (1 - 1e-6) / (ext + 2 * pad)))
                    .astype(int), 0, bins - 1)
        count = np.bincount(k, minlength=bins)
        lo = np.full((bins, 3), np.inf)
        hi = np.full((bins, 3), -np.inf)
        np.minimum.at(lo, k, blo)
        np.maximum.at(hi, k, bhi)
        al, ar = prefix_suffix(lo, hi)
        nl = np.cumsum(count)[:-1]
        nr = n - nl
        with np.errstate(invalid="ignore"):
            cost = np.where((nl > 0) & (nr > 0), al * nl + ar * nr, np.inf)
        j = int(np.argmin(cost))
        if cost[j] < best[0]:
            best = (cost[j], k <= j)
    return best


def tree_sah(blo, bhi, bins, sweep_above=None, widen=0.0):
    """Normalised SAH (bvhcl.cost) of the top-down tree over triangle boxes blo, bhi."""
    cen = 0.5 * (blo + bhi)
    total = 0.0
    stack = [np.arange(len(cen))]
    while stack:
        idx = stack.pop()
        n = len(idx)
        area = areas(blo[idx].min(0), bhi[idx].max(0))
        if n <= LEAF_SIZE:
            total += n * area
            continue
        k = 0 if sweep_above is not None and n > sweep_above else bins
        cost, left = best_split(blo[idx], bhi[idx], cen[idx], k, widen)
        if left is None:                       # all centroids coincide: object median
            if n <= MAX_LEAF:
                total += n * area
                continue
            left = np.arange(n) < n // 2
        elif area + cost >= n * area and n <= MAX_LEAF:
            total += n * area
            continue
        total += area
        stack += [idx[left], idx[~left]]
    return total / areas(blo.min(0), bhi.max(0))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("meshes", nargs="*", default=["japanese_bridge_garden"])
    ap.add_argument("--bins", type=int, nargs="*", default=[8, 16, 32])
    ap.add_argument("--sweep-above", type=int, nargs="*", default=[],
                    help="also: 8 bins with the sweep in nodes of more than N triangles")
    ap.add_argument("--widen", type=float, nargs="*", default=[],
                    help="also: 8 bins over centroid bounds grown by F of a bin at each end")
    args = ap.parse_args(argv)
    for name in args.meshes:
        mesh = load_scene(name)
        tri = mesh.vertices.astype(np.float32).astype(np.float64)[mesh.faces]
        blo, bhi = tri.min(1), tri.max(1)
        sweep = tree_sah(blo, bhi, 0)
        print(f"{name} ({mesh.n_faces:,} triangles): host sweep {sweep:.3f}, bvhcl sweep_sah "
              f"{bvhcl.build(mesh, method='sweep_sah').stats()['sah']:.3f}")
        for bins in args.bins:
            ref = tree_sah(blo, bhi, bins)
            ours = bvhcl.build(mesh, method="binned_sah", bins=bins).stats()["sah"]
            print(f"  {bins:3d} bins: textbook {100 * (ref / sweep - 1):+.2f}%, "
                  f"bvhcl binned_sah {100 * (ours / sweep - 1):+.2f}% (of the host sweep)")
        for above in args.sweep_above:
            ref = tree_sah(blo, bhi, 8, sweep_above=above)
            print(f"    8 bins, sweep above {above:,}: {100 * (ref / sweep - 1):+.2f}%")
        for widen in args.widen:
            ref = tree_sah(blo, bhi, 8, widen=widen)
            print(f"    8 bins, range widened {widen:g} bin each end: {100 * (ref / sweep - 1):+.2f}%")


if __name__ == "__main__":
    main()
