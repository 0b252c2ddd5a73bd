"""Raw builder tree -> canonical BVH (kernels/finalize.cl), shared by every builder.

Bottom-up in one launch: parent links, exact bounds from primitive boxes, counts,
heights and SAH cost, and (when the builder asks) the SAH leaf collapse; skipped when the
builder made these itself (RawTree.bottom_up: LBVH's walk, PLOC's merges, then the
treelet pass where it ran). Then the emit:
for range trees (RawTree.contiguous) the child pairs sorted by parent height are written
in one launch (one host read); other trees take a breadth-first emit that also lays
leaf primitives out contiguously: one launch set and one read per wide level, the
narrow ones (top and tail) in one-work-group runs. Last, the leaf-ordered triangles for
traversal, unless the builder gathered them (RawTree.tris: LBVH)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .builders import BottomUp, LeafPolicy, RawTree, collapse_rule
from .cost import CostModel
from .device import Timer
from .geometry import Geometry, gather_triangles, scale_triangles, tri_scale
from .prims import exclusive_scan, sort_blocks

NODE_DTYPE = np.dtype([("lo", "<f4", (3,)), ("first", "<u4"), ("hi", "<f4", (3,)), ("count", "<u4")])
assert NODE_DTYPE.itemsize == 32
MAX_HEIGHT = 255     # range emit sort keys are 8 bits; traversal stacks stop at 256 anyway


@dataclass
class Finalized:
    n_nodes: int             # the nodes stay on the device (nodes_buf): BVH reads them lazily
    prim_ids: np.ndarray
    nodes_buf: object
    prims_buf: object
    tris_buf: object
    depth: int
    tri_scale: float        # tris_buf is in these units (geometry.tri_scale)
    too_small: tuple = (0, -1)  # scaled scenes: faces too small to be hit, the first face


def finalize(geom: Geometry, tree: RawTree, policy: LeafPolicy, cost: CostModel,
             timer: Timer) -> Finalized:
    dev, n_raw = geom.dev, tree.n_raw
    ks = dev.kernels("finalize.cl")
    bu = tree.bottom_up
    if bu is None:
        in_order = tree.boxes_in_order is not None
        bu = raw_bottom_up(dev, tree.raw, n_raw, tree.prim_order,
                           tree.boxes_in_order if in_order else geom.boxes, in_order,
                           collapse_rule(policy, cost, tree.sah_collapse, geom.area_scale),
                           timer)
    if tree.contiguous:
        nodes, n_nodes, prims, depth = _emit_range(geom, tree, bu, ks, timer)
    else:
        nodes, n_nodes, prims, depth = _emit_breadth_first(geom, tree, bu, ks, timer)
    if tree.tris is not None and not tree.contiguous:
        # the breadth-first emit lays the leaves out anew: a builder's triangles in
        # prim_order would no longer be in leaf order
        raise RuntimeError("RawTree.tris given for a tree finalize lays out breadth first "
                           "(a builder bug)")
    tris = tree.tris if tree.tris is not None else gather_triangles(dev, geom, prims, timer)
    # the nodes are read back only when the host looks at them (bvhcl.synced: 28 MB and
    # ~6.6 ms for icosphere(8), ~7% of an LBVH build, which a build-and-trace never
    # needs); the root for the triangles' units, the leaf order and the gather's count
    # of faces too small to be hit unscaled, now, in one wait.
    root, host_prims, lost = dev.read_all((nodes, NODE_DTYPE, 1), (prims, np.uint32, geom.n),
                                          (geom.lost, np.uint32, 2))
    scale = tri_scale(root["lo"][0], root["hi"][0]) if n_nodes else 1.0
    lost = scale_triangles(dev, tris, geom.n, scale, timer) if scale != 1.0 else \
        (int(lost[0]), int(lost[1]))
    if lost[0]:
        lost = (lost[0], int(host_prims[lost[1]]))
    return Finalized(n_nodes, host_prims, nodes, prims, tris, depth, scale, lost)


def raw_bottom_up(dev, raw, n_raw: int, prim_order, prim_boxes, boxes_in_order: bool, rule,
                  timer=None, stage: str = "finalize") -> BottomUp:
    """The bottom-up results of a raw tree (kernels/finalize.cl raw_parents, then
    raw_bottom_up): prim_boxes indexed by face through prim_order, or by position when
    boxes_in_order (prim_order may then be None); rule: builders.collapse_rule's tuple."""
    ks = dev.kernels("finalize.cl")
    parent = dev.empty(4 * n_raw)
    dev.run(ks["raw_parents"], n_raw, raw, n_raw, parent, timer=timer, stage=stage)
    bu = BottomUp(dev, n_raw)
    dev.run(ks["raw_bottom_up"], n_raw, raw, n_raw, prim_order, prim_boxes, boxes_in_order,
            parent, dev.zeros(4 * n_raw), bu.box, bu.meta, *rule, timer=timer, stage=stage)
    return bu


def _emit_range(geom, tree, bu, ks, timer):
    dev = geom.dev
    # the raw nodes that can be inner: the height sort and the pair emit scan only those
    # (LBVH: the first n - 1; icosphere(8) 18.6 -> 15.6 ms of finalize, interleaved)
    n_scan = tree.inner_end or tree.n_raw
    # pair indices of the kept inner nodes: by decreasing height, ties by raw index
    block, nblocks = sort_blocks(n_scan)
    hist = dev.empty(4 * 256 * nblocks)
    dev.run(ks["height_histogram"], nblocks, bu.meta, n_scan, block, nblocks, hist, local=1,
            timer=timer, stage="finalize")
    total = exclusive_scan(dev, hist, 256 * nblocks, timer=timer, stage="finalize",
                           read_total=False)
    # one read for both numbers: every host sync costs ~90 us on PoCL
    dev.run(ks["tree_info"], 1, bu.meta, total, local=1, timer=timer, stage="finalize")
    both = dev.read(total, np.uint32, 2)
    n_pairs, depth = int(both[0]), int(both[1])
    if depth > MAX_HEIGHT:
        raise RuntimeError(f"tree depth {depth} exceeds {MAX_HEIGHT} (a builder bug)")
    dev.run(ks["height_scatter"], nblocks, bu.meta, n_scan, block, nblocks, hist, local=1,
            timer=timer, stage="finalize")
    n_nodes = 1 + 2 * n_pairs
    nodes = dev.empty(32 * n_nodes)
    dev.run(ks["emit_pairs"], n_scan, n_scan, tree.raw, bu.box, bu.meta, nodes,
            timer=timer, stage="finalize")
    return nodes, n_nodes, tree.prim_order, depth


EMIT_RUN_MAX = 4096     # levels this small run in one work-group (<= finalize.cl's)
EMIT_RUN_WG = 256


def _emit_breadth_first(geom, tree, bu, ks, timer):
    """Level by level from the root; consecutive levels of at most EMIT_RUN_MAX nodes
    (the top and the tail) in one launch of emit_levels_run, one read after each run,
    the wider levels one launch set and one read each."""
    dev, n, n_raw = geom.dev, geom.n, tree.n_raw
    nodes = dev.empty(32 * n_raw)
    prims = dev.empty(4 * n)
    cap = max(1, n)
    fr = [dev.empty(4 * cap), dev.empty(4 * cap)]
    st = [dev.empty(4 * cap), dev.empty(4 * cap)]
    flags = dev.empty(4 * cap)
    state = dev.empty(16)
    dev.seed((fr[0], st[0]), (0, 0))
    base, nf, levels, which = 0, 1, 0, 0
    common = (tree.raw, bu.meta, bu.box, tree.prim_order, nodes, prims)
    while nf:
        if nf <= EMIT_RUN_MAX:
            dev.run(ks["emit_levels_run"], EMIT_RUN_WG, EMIT_RUN_MAX, nf, base, levels, which,
                    fr[0], st[0], fr[1], st[1], *common, state, local=EMIT_RUN_WG,
                    timer=timer, stage="finalize")
            nf, base, levels, which = (int(x) for x in dev.read(state, np.uint32, 4))
            continue
        cur, nxt = which, 1 - which
        dev.run(ks["emit_flags"], nf, fr[cur], nf, bu.meta, flags, timer=timer, stage="finalize")
        inner = exclusive_scan(dev, flags, nf, timer=timer, stage="finalize")
        dev.run(ks["emit_level"], nf, fr[cur], st[cur], nf, base, base + nf, flags, *common,
                fr[nxt], st[nxt], timer=timer, stage="finalize")
        base += nf
        nf = 2 * inner
        which = nxt
        levels += 1
    return nodes, base, prims, levels - 1
