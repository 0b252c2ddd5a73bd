"""The SAH cost model shared by the builders (passed to their kernels) and the metrics.

cost(inner) = traversal_cost * SA(node) + cost(left) + cost(right)
cost(leaf)  = intersection_cost * N * SA(node)
Reported SAH = cost(root) / SA(root), so a single leaf of N triangles costs N *
intersection_cost and a perfect split of it halves the triangle term."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CostModel:
    traversal_cost: float = 1.0     # C_trav: cost of visiting one inner node
    intersection_cost: float = 1.0  # C_isect: cost of testing one triangle

    def __post_init__(self):
        for name in ("traversal_cost", "intersection_cost"):
            v = real_number(name, getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
            object.__setattr__(self, name, v)
        ratio = self.traversal_cost / self.intersection_cost
        if not RATIO_MIN <= ratio <= 1.0 / RATIO_MIN:
            raise ValueError(f"traversal_cost / intersection_cost: expected from {RATIO_MIN:g} "
                             f"to {1.0 / RATIO_MIN:g}, got {ratio:g}")

    @property
    def device_costs(self) -> tuple:
        """(C_trav, C_isect) for the kernels, divided by the larger of the two: every SAH
        decision depends on their ratio alone, and in float32 costs of ~1e14 times the
        (scaled) areas overflowed, so scaled-up costs built worse trees (icosphere(3):
        845 nodes, SAH 28.25 at 1; 455 nodes, 33.15 at 1e16 each). Device sums of costs
        are multiplied back by `device_scale`."""
        m = self.device_scale
        return float(self.traversal_cost / m), float(self.intersection_cost / m)

    @property
    def device_scale(self) -> float:
        return max(self.traversal_cost, self.intersection_cost)


RATIO_MIN = 1e-6        # C_trav / C_isect from 1e-6 to 1e6: the smaller cost stays a normal float32


def integer_in(name: str, v, lo: int, hi: int, lo_from: str = "") -> int:
    """v as an int in [lo, hi]; ValueError naming `name` otherwise (bools, floats and
    strings included): the builders' integer options and the leaf policy. lo_from: what
    lo comes from, for the message ("leaf_size" -> [leaf_size=4, 64])."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
        low = f"{lo_from}={lo}" if lo_from else f"{lo}"
        raise ValueError(f"{name}: expected an integer in [{low}, {hi}], got {v!r}")
    return int(v)


def real_number(name: str, v) -> float:
    """v as a float; ValueError naming `name` for anything but a real number (bools and
    strings included)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    try:
        return float(v)
    except OverflowError:                     # an int beyond float range: 10**400
        raise ValueError(f"{name}: an integer of {len(str(abs(int(v))))} digits is beyond "
                         "float range") from None


def box_areas(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    d = np.maximum(hi.astype(np.float64) - lo.astype(np.float64), 0.0)
    return 2.0 * (d[:, 0] * d[:, 1] + d[:, 1] * d[:, 2] + d[:, 2] * d[:, 0])


def sah_cost(lo, hi, counts, cost: CostModel) -> float:
    """Normalised SAH of a tree given each node's box and primitive count (0 = inner).
    Node 0 is the root; a tree whose root has zero area reports its leaf-count cost."""
    if len(counts) == 0:
        return 0.0
    area = box_areas(lo, hi)
    counts = np.asarray(counts, dtype=np.float64)
    inner = counts == 0
    total = cost.traversal_cost * area[inner].sum() + cost.intersection_cost * (counts * area).sum()
    if area[0] > 0:
        return float(total / area[0])
    return float(cost.intersection_cost * counts.max())


SAH_CHUNK = 512       # kernels/cost.cl: nodes summed per work-item


def sah_cost_device(dev, nodes_buf, n_nodes: int, cost: CostModel) -> float:
    """sah_cost of the canonical tree in `nodes_buf` (NODE_DTYPE) summed on the device:
    one launch and a read of n_nodes / 512 floats instead of reading the nodes back
    (icosphere(8): ~4 ms against ~35 ms). Agrees with sah_cost to ~1e-6 relative (float32
    terms over extents scaled to the root's, Kahan-summed per chunk, chunks added in
    float64); DynamicBVH's per-frame SAH. A sum that is not finite anyway falls back to
    the host."""
    if n_nodes == 0:
        return 0.0
    n_chunks = (n_nodes + SAH_CHUNK - 1) // SAH_CHUNK
    partials = dev.empty(4 * (n_chunks + 1))
    dev.run(dev.kernels("cost.cl")["sah_partials"], n_chunks, nodes_buf, n_nodes,
            *cost.device_costs, partials)
    p = dev.read(partials, np.float32, n_chunks + 1).astype(np.float64)
    total, root_area = p[:-1].sum() * cost.device_scale, p[-1]
    if root_area > 0 and np.isfinite(total / root_area):
        return float(total / root_area)
    from .finalize import NODE_DTYPE       # zero-area root: sah_cost's leaf-count rule
    nodes = dev.read(nodes_buf, NODE_DTYPE, n_nodes)
    return sah_cost(nodes["lo"], nodes["hi"], nodes["count"], cost)
