"""method="lbvh": linear BVH (Karras 2012). Morton codes of the centroids
(bvhcl.geometry.morton_codes), a device radix sort of (code, primitive) pairs, then
every inner node's range and split found in parallel from the sorted codes
(kernels/lbvh.cl). Single-primitive leaves; the shared finalize computes the bounds
bottom-up and collapses subtrees into leaves where the SAH says so.

Options: morton_bits (30): 30 (10 bits per axis, uint keys, 4 sort passes) or 63 (21
per axis, ulong keys, 8 passes). Measured (bench/bench_lbvh_ploc.py): the same SAH on
icosphere(8) and within 0.2% on the large shared meshes, for a sort 2-3x faster; 63
bits pays off only where detail is tiny against the scene (a dense cluster far from
the rest shares one 10-bit cell). Flat axes give their bits to the others."""
from __future__ import annotations

import numpy as np

from ..geometry import MORTON_BITS, gather_boxes, morton_codes
from ..prims import radix_sort
from . import RawTree, register


def sorted_morton(geom, bits: int, timer):
    """(sorted codes, primitive ids in Morton order): shared with PLOC."""
    if isinstance(bits, bool) or bits not in MORTON_BITS:
        raise ValueError(f"morton_bits: expected one of {MORTON_BITS}, got {bits!r}")
    codes, ids = morton_codes(geom.dev, geom, bits, timer, stage="morton")
    return radix_sort(geom.dev, codes, ids, geom.n, key_bits=bits, timer=timer, stage="sort",
                      key_dtype=np.uint64 if bits > 32 else np.uint32)


@register("lbvh", "Morton codes + radix sort + Karras hierarchy (fastest build)", morton_bits=30)
def build_lbvh(geom, policy, cost, timer, morton_bits=30):
    dev, n = geom.dev, geom.n
    codes, order = sorted_morton(geom, morton_bits, timer)
    ks = dev.kernels("lbvh.cl", MORTON_BITS=morton_bits)
    raw = dev.empty(8 * (2 * n - 1))
    dev.run(ks["lbvh_karras"], n, codes, n, raw, timer=timer, stage="hierarchy")
    boxes = gather_boxes(dev, geom, order, timer, stage="hierarchy")
    return RawTree(raw, 2 * n - 1, order, sah_collapse=True, boxes_in_order=boxes,
                   stages=("bounds", "morton", "sort", "hierarchy", "finalize"))
