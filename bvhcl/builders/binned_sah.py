"""method="binned_sah" (the default): binned SAH, parallel per tree level.

Per node, `bins` bins (default 32) per axis over its centroid bounds; the K-1 bin
boundaries of each axis are costed and the cheapest split taken (kernels/binned_sah.cl).
Axes without centroid extent are skipped; when all centroids coincide the node gets an
object-median split. Leaf rule as everywhere (builders.LeafPolicy, cost.CostModel): at
most leaf_size primitives, or the best split costs at least a leaf and it has at most
max_leaf_size primitives. Below DEPTH_GUARD levels every split is an object median.

Two phases:
- large nodes (more than `small_max` primitives): level by level, all nodes of a level
  in the same launches. Each node's range is cut into tasks of TASK_SIZE primitives that
  bin in parallel (many tasks share one node); one work-item per node merges them and
  chooses; a stable partition moves the primitives. Host reads per level: the number
  of large children and of the next level's tasks (two 4-byte reads).
- small nodes (at most `small_max`, see _small_max): one work-item builds each whole
  subtree sequentially and in place, all in one launch at the end. Nodes of fewer than
  4 * bins primitives use max(4, N / 4) bins: evaluating 3 * bins candidates would cost
  more than binning the N primitives (SAH within ~0.5% on the meshes measured).
  A small node of at most EXACT_MAX primitives whose box has at least EXACT_AREA of
  the root's surface area, and at least EXACT_DENSITY times the scene's area per
  primitive (root area / n) per primitive of its own, is split exactly instead (every
  boundary between sorted centroids, as sweep_sah): few primitives over a large area
  is where one split decides much of the tree's cost, and where the exact one is
  cheap. (Without the density rule engine_2cylinder's many long parts qualified: its
  small phase took 1.5x for 0.1% SAH.) Top-down SAH is greedy, so a split a little
  worse there can cost far more below it: on cad_adis16480 one 253-primitive node at
  depth 2 with 99% of the root's area, binned 0.5% worse than its exact split, left
  the tree 3.8% worse than sweep_sah's. SMALL_MIN >= EXACT_MAX puts every such node in
  the small phase. An exact split costs ~5x binning per primitive, so each subtree has
  a budget of EXACT_BUDGET times its primitives, handed down to the children by their
  sizes (about the top three levels where nodes qualify): where every node does
  (triangles spanning the scene) the small phase then takes 1.6x instead of 3x. Exact
  costs that are not finite (not reached within geometry.area_scale's headroom) keep
  the binned choice.

Primitive records (box with the id in lo.w) move with every partition, so all passes
stream through contiguous memory. Stage timings: setup (records, task lists), bin
(binning and split choice), partition, small (the subtrees); bounds and finalize are
the shared stages.
"""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from ..geometry import reduce_bounds
from ..prims import exclusive_scan
from . import RawTree, register

DEPTH_GUARD = 96          # then median splits: depth <= DEPTH_GUARD + 32 < traversal's 256
TASK_SIZE = 8192          # primitives binned by one work-item in the large-node phase
EXACT_MAX = 1024   # nodes of at most this many primitives may get the exact split
EXACT_AREA = 0.01  # ... when their box has at least this share of the root's area
EXACT_DENSITY = 16.0  # ... and at least 16x the area per primitive of the whole scene
EXACT_BUDGET = 3   # ... within a budget of 3x each subtree's primitives (above)
SMALL_MIN, SMALL_MAX = EXACT_MAX, 16384  # small-subtree threshold range (see _small_max)
SMALL_DIV = 32     # n / SMALL_DIV: leaves >= ~32 subtrees to balance over the cores
MAX_BINS = 128
MAX_PRIMS = 1 << 30     # ids ride in the records' lo.w (kernels/binned_sah.cl ID_TAG)


def _small_max(n: int) -> int:
    """Largest subtree one work-item builds: big enough to skip most levels (and to
    stay in a core's L2 cache), small enough to leave >= ~SMALL_DIV subtrees for load
    balance over the cores."""
    return int(min(SMALL_MAX, max(SMALL_MIN, n // SMALL_DIV)))


def check_bins(bins) -> int:
    if isinstance(bins, (bool, np.bool_)) or not isinstance(bins, (int, np.integer)) \
            or not 2 <= bins <= MAX_BINS:
        raise ValueError(f"bins: expected an integer in [2, {MAX_BINS}], got {bins!r}")
    return int(bins)


@register("binned_sah", "binned SAH per level (bins=32): the default, fast high-quality builder",
          bins=32)
def build_binned_sah(geom, policy, cost, timer, bins=32):
    bins = check_bins(bins)
    dev, n = geom.dev, geom.n
    if n >= MAX_PRIMS:
        raise ValueError(f"mesh: binned_sah supports fewer than {MAX_PRIMS} triangles, got {n}")
    ks = dev.kernels("binned_sah.cl", BINS=bins, EXACT_MAX=EXACT_MAX, EXACT_BUDGET=EXACT_BUDGET)
    ct, ci = float(cost.traversal_cost), float(cost.intersection_cost)
    small_max = max(_small_max(n), policy.max_leaf_size + 1)

    # primitive records (box, id in lo.w; centroid = box centre), ping-pong buffers
    rec = [dev.empty(32 * n), dev.empty(32 * n)]
    dev.run(ks["init_records"], n, n, geom.boxes, rec[0], timer=timer, stage="setup")
    prim_order = dev.empty(4 * n)
    raw = dev.empty(8 * max(1, 2 * n - 1))
    cb_root = reduce_bounds(dev, geom.centroids, n, timer, points=True)   # box centres
    root_box = reduce_bounds(dev, geom.boxes, n, timer)

    # small-node list: node, begin, end, info (uint), centroid bounds (Box); grown on demand
    sm = _SmallList(dev, min(n, 4 * (n // small_max) + 64))
    n_small = 0

    cap_f = n // small_max + 2                       # large nodes of one level are disjoint
    cap_t = n // TASK_SIZE + cap_f + 2
    f = [[dev.empty(4 * cap_f) for _ in range(4)] for _ in range(2)]   # node, begin, end, ntask/first
    f_cb = [dev.empty(32 * cap_f) for _ in range(2)]
    ch = [dev.empty(4 * 2 * cap_f) for _ in range(3)]                  # node, begin, end
    large_flag = dev.empty(4 * 2 * cap_f)
    s_axis, s_bin = dev.empty(4 * cap_f), dev.empty(4 * cap_f)
    tasks = [dev.empty(4 * cap_t) for _ in range(5)]                   # node, begin, end, loff, roff
    t_cb = dev.empty(2 * 32 * cap_t)                                   # per task: left, right
    part_bins = dev.empty(32 * 3 * bins * cap_t)
    part_cnt = dev.empty(4 * 3 * bins * cap_t)

    if n > small_max:
        nf = 1
        dev.seed(f[0], (0, 0, n, 0))
        cl.enqueue_copy(dev.queue, f_cb[0], cb_root, byte_count=32)
        ntask = _expand(dev, ks, f[0], 1, tasks, timer, ntask=-(-n // TASK_SIZE))
    else:
        nf = 0
        dev.seed(sm.bufs, (0, 0, n, 0))
        cl.enqueue_copy(dev.queue, sm.cb, cb_root, byte_count=32)
        n_small = 1

    next_node, depth, par = 1, 0, 0
    while nf:
        fn, fb, fe, ff = f[0]
        dev.run(ks["bin_tasks"], ntask, ntask, tasks[0], tasks[1], tasks[2], f_cb[0],
                rec[par], part_bins, part_cnt, local=1, timer=timer, stage="bin")
        dev.run(ks["split_large"], nf, nf, fn, fb, fe, f_cb[0], ff, tasks[2], part_bins, part_cnt,
                ct, ci, depth >= DEPTH_GUARD, next_node, raw, s_axis, s_bin, tasks[3], tasks[4],
                ch[0], ch[1], ch[2], float(geom.area_scale), local=1, timer=timer, stage="bin")
        dev.run(ks["partition_tasks"], ntask, ntask, tasks[0], tasks[1], tasks[2], f_cb[0], s_axis,
                s_bin, tasks[3], tasks[4], rec[par], rec[1 - par], t_cb,
                local=1, timer=timer, stage="partition")
        nc = 2 * nf
        dev.run(ks["classify_children"], nc, nc, ch[1], ch[2], small_max, large_flag,
                timer=timer, stage="setup")
        n_large = exclusive_scan(dev, large_flag, nc, timer=timer, stage="setup")
        sm.reserve(n_small + nc - n_large)
        gn, gb, ge, gt = f[1]
        info = (1 - par) | ((depth + 1) << 1)
        dev.run(ks["emit_children"], nc, nc, ch[0], ch[1], ch[2], f_cb[0], ff, s_axis, tasks[2],
                t_cb, small_max, large_flag, n_small, info, TASK_SIZE, gn, gb, ge, f_cb[1], gt,
                *sm.bufs[:3], sm.cb, sm.bufs[3], timer=timer, stage="setup")
        n_small += nc - n_large
        next_node += nc
        nf = n_large
        f.reverse()
        f_cb.reverse()
        par = 1 - par
        depth += 1
        if nf:
            ntask = _expand(dev, ks, f[0], nf, tasks, timer)

    n_desc = dev.empty(4 * n_small)
    dev.run(ks["build_small"], n_small, n_small, *sm.bufs[:3], sm.cb, sm.bufs[3], rec[0], rec[1],
            prim_order, policy.leaf_size, policy.max_leaf_size, ct, ci, DEPTH_GUARD, root_box,
            EXACT_AREA, float(EXACT_DENSITY / n), float(geom.area_scale), n_desc,
            local=1, timer=timer, stage="small")
    desc_first = dev.empty(4 * n_small)
    n_raw = next_node + exclusive_scan(dev, n_desc, n_small, out=desc_first, timer=timer,
                                       stage="small")
    dev.run(ks["place_small"], n_small, n_small, sm.bufs[0], sm.bufs[1], rec[1], desc_first,
            n_desc, next_node, raw, timer=timer, stage="small")
    # rec[0] holds the boxes in leaf order (ids in lo.w, which finalize overwrites)
    return RawTree(raw, n_raw, prim_order, sah_collapse=False, boxes_in_order=rec[0],
                   stages=("bounds", "setup", "bin", "partition", "small", "finalize"))


def _expand(dev, ks, fr, nf, tasks, timer, ntask=None):
    """Task list of a level: ceil(count / TASK_SIZE) tasks per node, node-major.
    fr[3] holds each node's task count, scanned here into its first task index (for
    the root alone the caller passes ntask, its first task being 0)."""
    _, fb, fe, ft = fr
    if ntask is None:
        ntask = exclusive_scan(dev, ft, nf, timer=timer, stage="setup")
    dev.run(ks["expand_tasks"], nf, nf, fb, fe, ft, TASK_SIZE, tasks[0], tasks[1], tasks[2],
            timer=timer, stage="setup")
    return int(ntask)


class _SmallList:
    """The small nodes found so far (device arrays); grows by copying when full."""

    def __init__(self, dev, cap):
        self.dev, self.cap = dev, max(1, cap)
        self.bufs = [dev.empty(4 * self.cap) for _ in range(4)]     # node, begin, end, info
        self.cb = dev.empty(32 * self.cap)

    def reserve(self, need):
        if need <= self.cap:
            return
        dev, old, old_cb, n_old = self.dev, self.bufs, self.cb, self.cap
        self.cap = max(need, 2 * self.cap)
        self.bufs = [dev.empty(4 * self.cap) for _ in range(4)]
        self.cb = dev.empty(32 * self.cap)
        for dst, src in zip(self.bufs, old):
            cl.enqueue_copy(dev.queue, dst, src, byte_count=4 * n_old)
        cl.enqueue_copy(dev.queue, self.cb, old_cb, byte_count=32 * n_old)
