"""Raw builder tree -> canonical BVH (kernels/finalize.cl), shared by every builder.

Bottom-up: parent links, exact bounds from primitive boxes, counts and SAH cost, and
(when the builder asks) the SAH leaf collapse. Top-down, one launch set per level: the
breadth-first emit that puts each node's children side by side after it and lays out
every leaf's primitives contiguously. Then the leaf-ordered triangles for traversal."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from .builders import LeafPolicy, RawTree
from .cost import CostModel
from .device import Timer
from .geometry import Geometry, gather_triangles
from .prims import exclusive_scan

NODE_DTYPE = np.dtype([("lo", "<f4", (3,)), ("first", "<u4"), ("hi", "<f4", (3,)), ("count", "<u4")])
assert NODE_DTYPE.itemsize == 32


@dataclass
class Finalized:
    nodes: np.ndarray
    prim_ids: np.ndarray
    nodes_buf: object
    prims_buf: object
    tris_buf: object
    depth: int


def finalize(geom: Geometry, tree: RawTree, policy: LeafPolicy, cost: CostModel,
             timer: Timer) -> Finalized:
    dev, n, n_raw = geom.dev, geom.n, tree.n_raw
    ks = dev.kernels("finalize.cl")
    parent = dev.empty(4 * n_raw)
    dev.run(ks["raw_parents"], n_raw, tree.raw, n_raw, parent, timer=timer, stage="finalize")
    visits = dev.zeros(4 * n_raw)
    node_box = dev.empty(32 * n_raw)
    node_count = dev.empty(4 * n_raw)
    node_cost = dev.empty(4 * n_raw)
    collapse = dev.empty(n_raw)
    dev.run(ks["raw_bottom_up"], n_raw, tree.raw, n_raw, tree.prim_order, geom.boxes, parent,
            visits, node_box, node_count, node_cost, collapse,
            float(cost.traversal_cost), float(cost.intersection_cost),
            policy.leaf_size, policy.max_leaf_size, bool(tree.sah_collapse),
            timer=timer, stage="finalize")

    nodes = dev.empty(32 * n_raw)
    prims = dev.empty(4 * n)
    cap = max(1, n)
    fr = [dev.empty(4 * cap), dev.empty(4 * cap)]
    st = [dev.empty(4 * cap), dev.empty(4 * cap)]
    flags = dev.empty(4 * cap)
    zero = np.zeros(1, np.uint32)
    cl.enqueue_copy(dev.queue, fr[0], zero)
    cl.enqueue_copy(dev.queue, st[0], zero)
    base, nf, levels = 0, 1, 0
    while nf:
        dev.run(ks["emit_flags"], nf, fr[0], nf, tree.raw, collapse, flags, timer=timer,
                stage="finalize")
        inner = exclusive_scan(dev, flags, nf, timer=timer, stage="finalize")
        dev.run(ks["emit_level"], nf, fr[0], st[0], nf, base, base + nf, flags, tree.raw,
                collapse, parent, node_box, node_count, tree.prim_order, nodes, prims,
                fr[1], st[1], timer=timer, stage="finalize")
        base += nf
        nf = 2 * inner
        fr.reverse()
        st.reverse()
        levels += 1
    tris = gather_triangles(dev, geom, prims, timer)
    host_nodes = dev.read(nodes, NODE_DTYPE, base)
    host_prims = dev.read(prims, np.uint32, n)
    return Finalized(host_nodes, host_prims, nodes, prims, tris, levels - 1)
