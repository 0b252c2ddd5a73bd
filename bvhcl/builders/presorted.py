"""Level-by-level top-down building over centroid-sorted lists (kernels/presorted.cl).

Shared by the builders that split at positions of per-axis sorted orders (midpoint's
object median, sweep SAH): all nodes of a level are split by the same few launches, and
the only host round trip per level is reading how many nodes split."""
from __future__ import annotations

import pyopencl as cl

from ..device import Timer
from ..geometry import Geometry
from ..prims import exclusive_scan, radix_sort
from . import RawTree

MAX_DEPTH = 256


def presort(geom: Geometry, timer: Timer):
    """uint[3n]: primitive ids sorted by centroid along x, then y, then z (stable)."""
    dev, n = geom.dev, geom.n
    ks = dev.kernels("presorted.cl")
    prims = dev.kernels("prims.cl")
    order = dev.empty(4 * 3 * n)
    keys = dev.empty(4 * n)
    vals = dev.empty(4 * n)
    for axis in range(3):
        dev.run(ks["centroid_keys"], n, geom.centroids, n, axis, keys, timer=timer, stage="presort")
        dev.run(prims["iota"], n, vals, n, timer=timer, stage="presort")
        _, sorted_vals = radix_sort(dev, keys, vals, n, timer=timer, stage="presort")
        cl.enqueue_copy(dev.queue, order, sorted_vals, byte_count=4 * n, dst_offset=4 * axis * n)
    return order


def build_levels(geom: Geometry, order, choose, timer: Timer) -> RawTree:
    """Top-down build. choose(level) enqueues the split choice for the current frontier:
    level has f_begin, f_end, nf, order, split_axis, split_pos (device buffers)."""
    dev, n = geom.dev, geom.n
    ks = dev.kernels("presorted.cl")
    raw = dev.empty(8 * max(1, 2 * n - 1))
    seg = dev.zeros(4 * n)                    # every position starts in frontier node 0
    side = dev.empty(n)
    flags = dev.empty(4 * 3 * n)
    order_b = dev.empty(4 * 3 * n)
    cap = n                                   # frontier never exceeds the leaf count
    f = [dev.empty(4 * cap) for _ in range(3)]   # node, begin, end
    g = [dev.empty(4 * cap) for _ in range(3)]
    split_axis = dev.empty(4 * cap)
    split_pos = dev.empty(4 * cap)
    slot = dev.empty(4 * cap)
    dev.seed(f, (0, 0, n))
    level = _Level(f[1], f[2], 1, order, split_axis, split_pos)
    nf, next_node = 1, 1
    depth = 0
    while nf:
        if depth > MAX_DEPTH:
            raise RuntimeError("presorted build exceeded the depth bound (a builder bug)")
        level.nf, level.order, level.f_begin, level.f_end = nf, order, f[1], f[2]
        choose(level)
        dev.run(ks["split_flags"], nf, split_axis, nf, slot, timer=timer, stage="split")
        splits = exclusive_scan(dev, slot, nf, timer=timer, stage="split")
        dev.run(ks["presorted_emit"], nf, f[0], f[1], f[2], nf, split_axis, split_pos, slot,
                next_node, raw, g[0], g[1], g[2], timer=timer, stage="split")
        if splits:
            dev.run(ks["presorted_mark_side"], n, seg, n, order, split_axis, split_pos, side,
                    timer=timer, stage="partition")
            dev.run(ks["presorted_flags"], 3 * n, seg, n, order, split_axis, side, flags,
                    timer=timer, stage="partition")
            exclusive_scan(dev, flags, 3 * n, timer=timer, stage="partition", read_total=False)
            dev.run(ks["presorted_scatter"], 3 * n, seg, n, order, split_axis, split_pos, f[1],
                    side, flags, order_b, timer=timer, stage="partition")
            dev.run(ks["presorted_update_seg"], n, seg, n, split_axis, split_pos, slot,
                    timer=timer, stage="partition")
            order, order_b = order_b, order
        next_node += 2 * splits
        nf = 2 * splits
        f, g = g, f
        depth += 1
    return RawTree(raw, next_node, order, sah_collapse=False)


class _Level:
    def __init__(self, f_begin, f_end, nf, order, split_axis, split_pos):
        self.f_begin, self.f_end, self.nf = f_begin, f_end, nf
        self.order, self.split_axis, self.split_pos = order, split_axis, split_pos
