"""method="midpoint": the naive builder. Per node: the longest axis of its centroid
bounds, split at the object median along it, until leaf_size or fewer primitives.
Depth is log2(n / leaf_size): identical centroids still split in half."""
from __future__ import annotations

from . import register
from .presorted import build_levels, presort


@register("midpoint", "longest centroid axis, object median split (naive reference)")
def build_midpoint(geom, policy, cost, timer):
    dev, n = geom.dev, geom.n
    ks = dev.kernels("midpoint.cl")
    order = presort(geom, timer)

    def choose(level):
        dev.run(ks["midpoint_choose"], level.nf, level.f_begin, level.f_end, level.nf,
                level.order, n, geom.centroids, policy.leaf_size, level.split_axis,
                level.split_pos, timer=timer, stage="split")

    return build_levels(geom, order, choose, timer)
