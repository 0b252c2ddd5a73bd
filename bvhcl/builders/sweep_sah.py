"""method="sweep_sah": the exact full-sweep SAH builder, the quality reference.

Per node and axis the primitives are sorted by centroid (the presorted lists, kept
partitioned per level by builders/presorted.py) and all N-1 split positions are costed
with prefix/suffix bounds (kernels/sweep_sah.cl). A node becomes a leaf at <= leaf_size
primitives, or when the best split costs at least a leaf and it has <= max_leaf_size.
Identical centroids get an object-median split; below DEPTH_GUARD levels every split is
an object median, so depth stays bounded whatever the input."""
from __future__ import annotations

from . import register
from .presorted import build_levels, presort

DEPTH_GUARD = 96     # then median splits: depth <= DEPTH_GUARD + 32 < traversal's 256


@register("sweep_sah", "exact SAH over all N-1 splits of each sorted axis (quality reference)")
def build_sweep_sah(geom, policy, cost, timer):
    dev, n = geom.dev, geom.n
    ks = dev.kernels("sweep_sah.cl")
    order = presort(geom, timer)
    suffix_area = dev.empty(4 * 3 * n)
    best_cost = dev.empty(4 * 3 * n)
    best_pos = dev.empty(4 * 3 * n)
    node_area = dev.empty(4 * n)
    depth = [0]

    def choose(level):
        nf = level.nf
        dev.run(ks["sweep_axis"], 3 * nf, nf, level.f_begin, level.f_end, level.order, n,
                geom.boxes, policy.leaf_size, suffix_area, best_cost, best_pos, node_area,
                float(geom.area_scale), local=16, timer=timer, stage="sweep")
        dev.run(ks["sweep_choose"], nf, nf, level.f_begin, level.f_end, level.order, n,
                geom.centroids, best_cost, best_pos, node_area, policy.leaf_size,
                policy.max_leaf_size, *cost.device_costs,
                depth[0] >= DEPTH_GUARD, level.split_axis, level.split_pos,
                timer=timer, stage="split")
        depth[0] += 1

    tree = build_levels(geom, order, choose, timer)
    tree.stages = ("bounds", "presort", "sweep", "split", "partition", "finalize")
    return tree
