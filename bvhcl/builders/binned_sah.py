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
  chooses; a stable partition moves the primitives. A level's counts (its nodes and
  tasks, the small nodes so far, the next raw node) stay on the device: the kernels
  are launched over the level's capacity and read them there, and the host learns
  whether the phase goes on from a non-blocking read, LOOKAHEAD levels late
  (_LevelCounts), so the device never waits for it between levels (Sponza: ~3 ms of
  ~50 less idle time). The work-items of a launch pick their task by spread_index so
  that the level's tasks, the first ones of the launch, spread over all cores.
- small nodes (at most `small_max`, see _small_max): one work-item builds each whole
  subtree sequentially, all in one launch at the end: each node's records are binned,
  then partitioned stably and without branches into the other record buffer (the left
  count is known from the bins; the in-place Hoare partition before mispredicted: small
  phase 1.15x on icosphere(8)), and the two halves of a range are binned in turn (two
  chains of bin updates overlap: 1.1x). Nodes of fewer than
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

from ..cost import integer_in
from ..prims import exclusive_scan
from . import RawTree, register

DEPTH_GUARD = 96          # then median splits: depth <= DEPTH_GUARD + 32 < traversal's 256
TASK_SIZE = 8192          # primitives binned by one work-item in the large-node phase
EXACT_MAX = 1024   # nodes of at most this many primitives may get the exact split
EXACT_AREA = 0.01  # ... when their box has at least this share of the root's area
EXACT_DENSITY = 16.0  # ... and at least 16x the area per primitive of the whole scene
EXACT_BUDGET = 3   # ... within a budget of 3x each subtree's primitives (above)
EXACT_SCENE = 256  # scenes of at most this many primitives split every node exactly
SMALL_MIN, SMALL_MAX = EXACT_MAX, 16384  # small-subtree threshold range (see _small_max)
SMALL_DIV = 32     # n / SMALL_DIV: leaves >= ~32 subtrees to balance over the cores
MAX_BINS = 128
MAX_PRIMS = 1 << 30     # ids ride in the records' lo.w (kernels/binned_sah.cl ID_TAG)
LOOKAHEAD = 1      # large-node levels enqueued before the host knows they have nodes
# levels of the large-node phase: DEPTH_GUARD binned ones, then median splits, which
# halve (n < 2^30), and the LOOKAHEAD ones enqueued after the last
MAX_LARGE_LEVELS = DEPTH_GUARD + 32 + LOOKAHEAD


def _exact_rule(n: int) -> tuple:
    """build_small's (exact_frac, exact_density, exact_budget). A scene of at most
    EXACT_SCENE primitives has every node split exactly, so binned SAH's tree is the
    sweep's: the Cornell box's 36 triangles had 1.155x sweep SAH's cost, as its root,
    like every root, fails the density rule. Interleaved builds: Cornell box 1.24 ->
    1.25 ms, a 256-triangle soup 1.19 -> 1.44 ms (1000 triangles: 1.47 -> 2.37 ms, for
    SAH 1.008 -> 1.000: not taken); the rule with its budget but without the density
    condition fixed the Cornell box too, but left a 256-triangle soup at 1.011 (0.991
    before: top-down SAH is greedy)."""
    if n <= EXACT_SCENE:
        return 1e-30, 0.0, 1 << 16
    return EXACT_AREA, float(EXACT_DENSITY / n), EXACT_BUDGET


def _small_max(n: int) -> int:
    """Largest subtree one work-item builds: big enough to skip most levels (and to
    stay in a core's L2 cache), small enough to leave >= ~SMALL_DIV subtrees for load
    balance over the cores."""
    return int(min(SMALL_MAX, max(SMALL_MIN, n // SMALL_DIV)))


@register("binned_sah", "binned SAH per level (bins=32): the default, fast high-quality builder",
          checks={"bins": lambda v: integer_in("bins", v, 2, MAX_BINS)}, bins=32)
def build_binned_sah(geom, policy, cost, timer, bins=32):
    dev, n = geom.dev, geom.n
    if n >= MAX_PRIMS:
        raise ValueError(f"mesh: binned_sah supports fewer than {MAX_PRIMS} triangles, got {n}")
    ks = dev.kernels("binned_sah.cl", BINS=bins, EXACT_MAX=EXACT_MAX)
    ct, ci = cost.device_costs
    small_max = max(_small_max(n), policy.max_leaf_size + 1)

    # primitive records (box, id in lo.w; centroid = box centre), ping-pong buffers
    rec = [dev.empty(32 * n), dev.empty(32 * n)]
    dev.run(ks["init_records"], n, n, geom.boxes, rec[0], timer=timer, stage="setup")
    prim_order = dev.empty(4 * n)
    raw = dev.empty(8 * max(1, 2 * n - 1))
    cb_root = geom.centroid_bounds          # of the box centres
    root_box = geom.bounds

    cap_f = n // small_max + 2                       # large nodes of one level are disjoint
    cap_t = n // TASK_SIZE + cap_f + 2
    # launch sizes of the per-level kernels that spread work over the cores: powers of
    # two (kernels/binned_sah.cl spread_index)
    task_launch, node_launch = (1 << (c - 1).bit_length() for c in (cap_t, cap_f))
    # small-node list: node, begin, end, info (uint), centroid bounds (Box); at most
    # 2 cap_f children a level, each with a primitive of its own
    cap_s = max(1, min(n, 2 * cap_f * MAX_LARGE_LEVELS))
    sm_bufs = [dev.empty(4 * cap_s) for _ in range(4)]
    sm_cb = dev.empty(32 * cap_s)
    f = [[dev.empty(4 * cap_f) for _ in range(4)] for _ in range(2)]   # node, begin, end, ntask/first
    f_cb = [dev.empty(32 * cap_f) for _ in range(2)]
    ch = [dev.empty(4 * 2 * cap_f) for _ in range(3)]                  # node, begin, end
    large_flag = dev.empty(4 * 2 * cap_f)
    s_axis, s_bin = dev.empty(4 * cap_f), dev.empty(4 * cap_f)
    tasks = [dev.empty(4 * cap_t) for _ in range(5)]                   # node, begin, end, loff, roff
    t_cb = dev.empty(2 * 32 * cap_t)                                   # per task: left, right
    part_bins = dev.empty(32 * 3 * bins * cap_t)
    part_cnt = dev.empty(4 * 3 * bins * cap_t)
    # the level's counters live on the device: nodes on this level, its tasks, small
    # nodes so far, the next raw node, and the next level's nodes (a scan's total)
    n_level, n_tasks, n_small, next_node, n_next = (dev.empty(4) for _ in range(5))

    if n > small_max:
        dev.seed(f[0] + [n_level, n_tasks, n_small, next_node],
                 (0, 0, n, 0, 1, -(-n // TASK_SIZE), 0, 1))
        cl.enqueue_copy(dev.queue, f_cb[0], cb_root, byte_count=32)
        dev.run(ks["expand_tasks"], 1, n_level, f[0][1], f[0][2], f[0][3], TASK_SIZE,
                tasks[0], tasks[1], tasks[2], timer=timer, stage="setup")
        levels = _LevelCounts(dev, n_next)
    else:
        dev.seed(sm_bufs + [n_small, next_node], (0, 0, n, 0, 1, 1))
        cl.enqueue_copy(dev.queue, sm_cb, cb_root, byte_count=32)
        levels = None

    depth, par = 0, 0
    while levels is not None and levels.more(depth):
        fn, fb, fe, ff = f[0]
        dev.run(ks["bin_tasks"], task_launch, n_tasks, tasks[0], tasks[1], tasks[2], f_cb[0],
                rec[par], part_bins, part_cnt, local=1, timer=timer, stage="bin")
        dev.run(ks["split_large"], node_launch, n_level, fn, fb, fe, f_cb[0], ff, tasks[2],
                part_bins, part_cnt, ct, ci, depth >= DEPTH_GUARD, next_node, raw, s_axis,
                s_bin, tasks[3], tasks[4], ch[0], ch[1], ch[2], float(geom.area_scale),
                local=1, timer=timer, stage="bin")
        dev.run(ks["partition_tasks"], task_launch, n_tasks, tasks[0], tasks[1], tasks[2], f_cb[0],
                s_axis, s_bin, tasks[3], tasks[4], rec[par], rec[1 - par], t_cb,
                local=1, timer=timer, stage="partition")
        dev.run(ks["classify_children"], 2 * cap_f, n_level, ch[1], ch[2], small_max, 2 * cap_f,
                large_flag, timer=timer, stage="setup")
        exclusive_scan(dev, large_flag, 2 * cap_f, timer=timer, stage="setup",
                       read_total=False, total=n_next)
        gn, gb, ge, gt = f[1]
        cl.enqueue_fill_buffer(dev.queue, gt, np.uint32(0), 0, 4 * cap_f)   # tasks per node
        info = (1 - par) | ((depth + 1) << 1)
        dev.run(ks["emit_children"], 2 * cap_f, n_level, ch[0], ch[1], ch[2], f_cb[0], ff,
                s_axis, tasks[2], t_cb, small_max, large_flag, n_small, info, TASK_SIZE,
                gn, gb, ge, f_cb[1], gt, *sm_bufs[:3], sm_cb, sm_bufs[3], timer=timer,
                stage="setup")
        dev.run(ks["next_level"], 1, n_level, n_next, n_small, next_node, local=1,
                timer=timer, stage="setup")
        levels.read_next()
        f.reverse()
        f_cb.reverse()
        par = 1 - par
        depth += 1
        exclusive_scan(dev, f[0][3], cap_f, timer=timer, stage="setup", read_total=False,
                       total=n_tasks)
        dev.run(ks["expand_tasks"], cap_f, n_level, f[0][1], f[0][2], f[0][3], TASK_SIZE,
                tasks[0], tasks[1], tasks[2], timer=timer, stage="setup")

    n_small, next_node = (int(c[0]) for c in dev.read_all((n_small, np.uint32, 1),
                                                          (next_node, np.uint32, 1)))
    n_desc = dev.empty(4 * n_small)
    slots = dev.empty(16 * n)          # the subtrees' nodes (< 2 per primitive) until placed
    dev.run(ks["build_small"], n_small, n_small, *sm_bufs[:3], sm_cb, sm_bufs[3], rec[0], rec[1],
            slots, prim_order, policy.leaf_size, policy.max_leaf_size, ct, ci, DEPTH_GUARD, root_box,
            *_exact_rule(n), float(geom.area_scale), n_desc,
            local=1, timer=timer, stage="small")
    desc_first = dev.empty(4 * n_small)
    n_raw = next_node + exclusive_scan(dev, n_desc, n_small, out=desc_first, timer=timer,
                                       stage="small")
    dev.run(ks["place_small"], n_small, n_small, sm_bufs[0], sm_bufs[1], slots, desc_first,
            n_desc, next_node, raw, timer=timer, stage="small")
    # rec[0] holds the boxes in leaf order (ids in lo.w, which finalize overwrites)
    return RawTree(raw, n_raw, prim_order, sah_collapse=False, boxes_in_order=rec[0],
                   stages=("bounds", "setup", "bin", "partition", "small", "finalize"))


class _LevelCounts:
    """Whether the large-node phase goes on, from the device's count of each level's
    large children (n_next), read without blocking: the host enqueues up to LOOKAHEAD
    levels before it knows whether they have nodes, so the device has the next level
    queued instead of idling while the host reads (the kernels took the level's sizes
    from two blocking 4-byte reads a level before, ~0.2 ms each on PoCL). A level
    enqueued after the last one finds n_level = 0 and does nothing."""

    def __init__(self, dev, n_next):
        self.dev, self.n_next = dev, n_next
        self.pending = []                 # (host array, event) per level, oldest first
        self.last = 1                     # nodes on the newest level known: the root's

    def read_next(self):
        out = np.empty(1, np.uint32)
        ev = cl.enqueue_copy(self.dev.queue, out, self.n_next, is_blocking=False)
        self.pending.append((out, ev))

    def more(self, depth: int) -> bool:
        """Level `depth` may have nodes: the newest level known had some."""
        while len(self.pending) > LOOKAHEAD:
            out, ev = self.pending.pop(0)
            ev.wait()
            self.last = int(out[0])
        if self.last == 0:
            return False
        if depth >= MAX_LARGE_LEVELS:
            raise RuntimeError("binned_sah: the large-node phase did not terminate")
        return True
