"""method="ploc": parallel locally-ordered clustering (Meister & Bittner 2018) on the
device (kernels/ploc.cl). Primitives in Morton order (shared with LBVH) are the first
clusters; each iteration every cluster finds its nearest neighbour among `radius`
clusters on either side (surface area of the merged box), mutual nearest neighbours
merge and a prefix scan of per-chunk counts compacts the survivors. Each merge also makes the merged
node's bounds, count, SAH cost and leaf-collapse decision (kernels/bottom_up.h), so
finalize skips its bottom-up pass and only lays the tree out.

Options: radius (16), 1..64: search window on either side. Measured with the sweep SAH
top below (bench/bench_lbvh_ploc.py, plot bench/results/ploc_radius.png; build times
interleaved in one process): 16 against 8 lowers the SAH of the architectural scenes by
1-3% (Sponza 0.886 -> 0.863 of sweep SAH, Vianney house 0.990 -> 0.980, engine_2cylinder
1.034 -> 1.012: below binned SAH's 1.011, 0.989, 1.013 on all three only from 16) and of
the scanned meshes by 0-1% (lucy 1.070 -> 1.060, turbine_blade 1.087 -> 1.086), for
1.1-1.3x the build time; 32 against 16 moves the SAH by -1.3..+0.3% for 1.3-1.5x the
time; 4 against 8 raises it by 0.4-3.4%.
morton_bits (30): the initial order, as for LBVH.
treelet_rounds (1), 0..3: rounds of treelet restructuring (bvhcl.treelet) over the
finished tree: the SAH-optimal arrangement of the 7 subtrees (6 under nodes of fewer
than 64 primitives) under every node the leaf collapse keeps inner, kept where it is
cheaper. One round against none, SAH against sweep_sah (bench/bench_lbvh_ploc.py):
bunny 1.065 -> 1.042, armadillo 1.054 -> 1.024, lucy 1.060 -> 1.026, turbine_blade
1.086 -> 1.048, Sponza 0.863 -> 0.834, Vianney house 0.980 -> 0.888, for 1.7-1.9x the
build time (stop 26: bunny 19.6 -> 34.5 ms, turbine_blade 47.6 -> 83.9, Sponza 57.9
-> 105.8); a second round gains another 0.3-0.8%. With the pass the radius matters less on scanned
meshes (bunny: radius 4 gives 1.035, 16 gives 1.040) and still on architectural ones
(Sponza 0.870 at 4, 0.834 at 16), so radius stays 16. treelet_rounds=0 gives the tree
without the pass (PLOC's merges and its sweep SAH top) and the faster build.

Host round trips: the live count stays on the device; the host queues `SYNC_EVERY`
iterations and then reads 8 bytes to learn the new count (the launch size of the next
batch) and whether the batch merged anything (if not, the next iteration forces a
merge, so degenerate inputs always terminate). Once at most `TAIL` clusters are left,
one sequential work-item runs the remaining iterations (same rule, same tree; each
neighbour pair's distance computed once for both ends): the last ~25 iterations would
otherwise cost ~5 launches each for little work.

The top both ways (SAH_TOP): a second work-group of that launch, on the other core at
the same time, builds the top over the same clusters by a top-down sweep SAH (each
cluster a primitive with its box and triangle count), and a one-item launch
(ploc_choose) keeps whichever of the two tops costs less (bottom-up SAH with the leaf
collapse; ties keep PLOC's), or the sweep's where PLOC's would make the tree deeper than
traversal goes (MAX_DEPTH), but never a sweep top that is itself too deep and deeper
than PLOC's.
Merging by area places the top levels of closed scanned surfaces badly and those of
architectural scenes well: at radius 16 the SAH against sweep_sah falls from 1.125 to
1.041 on fandisk, 1.105 to 1.065 on the bunny, 1.111 to 1.060 on lucy, 1.131 to 1.086
on turbine_blade, while Sponza, Van Gogh room and Vianney house keep PLOC's top (0.863,
0.837, 0.980); a numpy PLOC topped the same way gives the same costs (tests). Side by
side, the top adds ~0.2-0.5 ms to a build (its ~1.6 ms on the bunny were added in
sequence before; the "ploc" stage, interleaved: bunny 8.9 -> 7.9 ms, Sponza 25.4 ->
21.7 with the pair-once search). TAIL 8192 would bring the bunny to 1.054, armadillo
1.047, lucy 1.049 (turbine_blade 1.084) for 0-9% more build time, 16384 the bunny to
1.041 for 13-37% more; turbine_blade stays above 1.07 either way."""
from __future__ import annotations

import numpy as np

from ..cost import integer_in
from ..geometry import check_morton_bits
from ..prims import SCAN_BLOCK, exclusive_scan
from ..traverse import MAX_DEPTH
from ..treelet import check_rounds, restructure
from . import BottomUp, RawTree, collapse_rule, register
from .lbvh import sorted_morton

SYNC_EVERY = 3
TAIL = 4096         # at most this many clusters left: the sequential tail launch finishes
SAH_TOP = True      # ... and builds their top by sweep SAH too, keeping the cheaper
NN_CHUNK = 64       # kernels/ploc.cl: clusters per work-item of the neighbour search
# compaction: clusters per work-item at least, and at most SCAN_BLOCK / 2 chunks, so that
# the scan of their (survivor, merge) counts is one launch
COMPACT_CHUNK_MIN = 256
COMPACT_CHUNKS_MAX = SCAN_BLOCK // 2
RADIUS_MAX = 64


@register("ploc", "parallel locally-ordered clustering over Morton order (SAH-like quality)",
          checks={"radius": lambda v: integer_in("radius", v, 1, RADIUS_MAX),
                  "morton_bits": check_morton_bits, "treelet_rounds": check_rounds},
          radius=16, morton_bits=30, treelet_rounds=1)
def build_ploc(geom, policy, cost, timer, radius=16, morton_bits=30, treelet_rounds=1):
    dev, n = geom.dev, geom.n
    _, order = sorted_morton(geom, morton_bits, timer)
    ks = dev.kernels("ploc.cl", RADIUS=radius)
    raw = dev.empty(8 * (2 * n - 1))
    node = [dev.empty(4 * n), dev.empty(4 * n)]
    box = [dev.empty(32 * n), dev.empty(32 * n)]
    meta = [dev.empty(8 * n), dev.empty(8 * n)]
    state = [dev.empty(8), dev.empty(8)]
    nn = dev.empty(4 * n)
    sums, total = dev.empty(4 * 2 * COMPACT_CHUNKS_MAX), dev.empty(4)
    bu = BottomUp(dev, 2 * n - 1)
    rule = collapse_rule(policy, cost, True, geom.area_scale)
    dev.run(ks["ploc_init"], n, geom.boxes, order, n, raw, node[0], box[0], meta[0], state[0],
            bu.box, bu.meta, cost.device_costs[1], float(geom.area_scale), timer=timer,
            stage="ploc")
    m, force = n, False
    while m > TAIL:
        cap = m                      # a bound on the live count for this batch
        chunk = max(COMPACT_CHUNK_MIN, -(-cap // COMPACT_CHUNKS_MAX))
        n_chunks = -(-cap // chunk)
        for _ in range(SYNC_EVERY):
            dev.run(ks["ploc_nearest"], (cap + NN_CHUNK - 1) // NN_CHUNK, box[0],
                    state[0], force, nn, float(geom.area_scale), local=16, timer=timer,
                    stage="ploc")
            force = False
            dev.run(ks["ploc_count"], n_chunks, nn, state[0], chunk, n_chunks, sums,
                    timer=timer, stage="ploc")
            exclusive_scan(dev, sums, 2 * n_chunks, timer=timer, stage="ploc",
                           read_total=False, total=total)
            dev.run(ks["ploc_compact"], n_chunks, nn, state[0], chunk, n_chunks, sums, total,
                    node[0], box[0], meta[0], raw, node[1], box[1], meta[1], state[1], bu.box,
                    bu.meta, *rule, timer=timer, stage="ploc")
            for pair in (node, box, meta, state):
                pair.reverse()
        live = int(dev.read(state[0], np.uint32, 2)[0])
        force = live == m            # a whole batch without a merge: force one
        m = live
    if m > 1:
        top = max(2, m) if SAH_TOP else 2
        # kernels/ploc.cl sah_top's scratch: keys, ktmp, idx (3 per cluster), side, rcost,
        # stack (3 per cluster); its tree: td_raw, td_box, td_meta
        scratch = (dev.empty(8 * top), dev.empty(8 * top), dev.empty(12 * top),
                   dev.empty(4 * top), dev.empty(4 * top), dev.empty(12 * top),
                   dev.empty(8 * top), dev.empty(32 * top), dev.empty(8 * top))
        best = dev.empty(8 * m)          # the tail's neighbour candidates (ulong each)
        # two work-groups, on two cores: the PLOC tail into the other cluster buffers,
        # and the sweep top into scratch; then ploc_choose keeps one
        dev.run(ks["ploc_finish"], 2, node[0], box[0], meta[0], state[0], node[1], box[1],
                meta[1], nn, best, raw, bu.box, bu.meta, SAH_TOP, *scratch, *rule,
                local=1, timer=timer, stage="ploc")
        if SAH_TOP:
            dev.run(ks["ploc_choose"], 1, state[0], raw, bu.box, bu.meta, *scratch[6:],
                    MAX_DEPTH, local=1, timer=timer, stage="ploc")
    # raw leaves are [n - 1, 2n - 1) (ploc_init)
    restructure(dev, raw, 2 * n - 1, n - 1, 2 * n - 1, bu, rule, treelet_rounds, timer)
    return RawTree(raw, 2 * n - 1, order, sah_collapse=True, contiguous=False, bottom_up=bu,
                   stages=("bounds", "morton", "sort", "ploc", "treelet", "finalize"))
