"""method="lbvh": linear BVH (Karras 2012). Morton codes of the centroids
(bvhcl.geometry.morton_codes), a device radix sort of (code, primitive) pairs, then
the binary radix tree of the sorted codes and finalize's bottom-up pass (bounds, counts,
SAH cost, leaf collapse) in one walk from the leaves (Apetrei 2014, kernels/lbvh.cl
lbvh_apetrei); finalize then only lays the tree out. On icosphere(8) the walk took
~26 ms (~15 ms since) where Karras's top-down search (lbvh_karras, 32 ms; it builds the same tree bit
for bit and is the tests' reference) plus finalize's parent links and bottom-up pass
took ~59 ms. Stage "hierarchy" is that walk and the gather of the triangles into
Morton order, which is the leaf order (finalize keeps them), with the boxes the walk
reads; the upload computes centroids only. With treelet_rounds the leaf order changes:
the boxes are gathered from the upload's instead and finalize gathers the triangles.

Options: morton_bits (30): 30 (10 bits per axis, uint keys, 4 sort passes) or 63 (21
per axis, ulong keys, 8 passes). Measured (bench/bench_lbvh_ploc.py): the same SAH on
icosphere(8) and within 0.2% on the large shared meshes, for a sort 2-3x faster; 63
bits pays off only where detail is tiny against the scene (a dense cluster far from
the rest shares one 10-bit cell). Flat axes give their bits to the others.
treelet_rounds (0): rounds of treelet restructuring after the walk (bvhcl.treelet, as
PLOC's default 1); 0 keeps LBVH the fastest build. One round, against sweep_sah's SAH
(bench/bench_lbvh_ploc.py): bunny 1.184 -> 1.057, turbine_blade 1.306 -> 1.086, Sponza
1.303 -> 0.924, geometric mean over the shared meshes 1.262 -> 1.020, for 1.1-2.8x
LBVH's build time below ~22k triangles and 3-4.6x above (bunny 8.2 -> 30.1 ms, Sponza
22.2 -> 101.9)."""
from __future__ import annotations

import numpy as np

from ..geometry import check_morton_bits, gather_boxes, gather_triangles, morton_codes
from ..prims import radix_sort
from ..treelet import check_rounds, restructure
from . import BottomUp, RawTree, collapse_rule, register


def sorted_morton(geom, bits: int, timer):
    """(sorted codes, primitive ids in Morton order): shared with PLOC."""
    codes, ids = morton_codes(geom.dev, geom, bits, timer, stage="morton")
    return radix_sort(geom.dev, codes, ids, geom.n, key_bits=bits, timer=timer, stage="sort",
                      key_dtype=np.uint64 if bits > 32 else np.uint32)


@register("lbvh", "Morton codes + radix sort + bottom-up radix tree (fastest build)",
          checks={"morton_bits": check_morton_bits, "treelet_rounds": check_rounds},
          needs_boxes=lambda options: bool(options["treelet_rounds"]),
          morton_bits=30, treelet_rounds=0)
def build_lbvh(geom, policy, cost, timer, morton_bits=30, treelet_rounds=0):
    dev, n = geom.dev, geom.n
    codes, order = sorted_morton(geom, morton_bits, timer)
    ks = dev.kernels("lbvh.cl", MORTON_BITS=morton_bits)
    n_raw = 2 * n - 1
    tris = None
    if treelet_rounds:
        boxes = gather_boxes(dev, geom, order, timer, stage="hierarchy")
    else:
        # the leaves stay in Morton order: their triangles are gathered now, with the
        # boxes the walk reads, in one pass over the corners (upload computed centroids
        # only; icosphere(8) ~3.3 ms less than prim_bounds + gather_boxes + finalize's
        # gather, interleaved)
        boxes = dev.empty(32 * n)
        tris = gather_triangles(dev, geom, order, timer, boxes=boxes, stage="hierarchy")
    raw, bu = dev.empty(8 * n_raw), BottomUp(dev, n_raw)
    ends, visits = dev.handoff_buffer(8 * n), dev.zeros(4 * n)
    rule = collapse_rule(policy, cost, True, geom.area_scale)
    dev.run(ks["lbvh_apetrei"], n, codes, n, boxes, ends, visits, raw, bu.box, bu.meta,
            *rule, timer=timer, stage="hierarchy")
    if treelet_rounds:
        # raw leaves are [n - 1, 2n - 1); the rearranged subtrees no longer cover ranges
        # of the Morton order, so finalize lays them out breadth first (as PLOC's)
        restructure(dev, raw, n_raw, n - 1, n_raw, bu, rule, treelet_rounds, timer)
        return RawTree(raw, n_raw, order, sah_collapse=True, bottom_up=bu, contiguous=False,
                       stages=("bounds", "morton", "sort", "hierarchy", "treelet", "finalize"))
    return RawTree(raw, n_raw, order, sah_collapse=True, bottom_up=bu, tris=tris,
                   inner_end=max(1, n - 1),          # Karras numbering: inner nodes first
                   stages=("bounds", "morton", "sort", "hierarchy", "finalize"))
