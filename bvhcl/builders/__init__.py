"""Builder registry. A builder sees only primitive boxes and centroids (Geometry) and
returns a RawTree; the shared finalize turns every raw tree into the canonical BVH.

Each builder registers its own options with their defaults; build() rejects unknown
options by name. A builder that reads no per-face boxes says so (register's
needs_boxes): the upload then computes centroids only (LBVH, whose leaf-order gather
makes the boxes it needs)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..cost import integer_in

MAX_LEAF = 64     # the largest leaf_size and max_leaf_size build() accepts


@dataclass(frozen=True)
class LeafPolicy:
    leaf_size: int = 4        # a node of at most this many primitives is always a leaf
    max_leaf_size: int = 8    # cost-based termination never makes a leaf larger than this

    def __post_init__(self):
        ls = integer_in("leaf_size", self.leaf_size, 1, MAX_LEAF)
        ms = integer_in("max_leaf_size", self.max_leaf_size, ls, MAX_LEAF, lo_from="leaf_size")
        object.__setattr__(self, "leaf_size", ls)
        object.__setattr__(self, "max_leaf_size", ms)


@dataclass
class RawTree:
    raw: object              # uint2[n_raw] device buffer (kernels/bvh.h RAW_LEAF encoding)
    n_raw: int
    prim_order: object       # uint[n]: leaf primitive ranges index into this order
    sah_collapse: bool       # finalize collapses subtrees into leaves where the SAH says so
    contiguous: bool = True  # every subtree covers a contiguous range of prim_order
    boxes_in_order: object = None   # optional Box[n] in prim_order order: finalize streams it
    tris: object = None      # optional leaf-ordered triangles (geometry.gather_triangles of
                             # prim_order), gathered by the builder: finalize uses them
    bottom_up: object = None        # BottomUp, when the builder's own walk computed it
    stages: tuple = ()       # stage names this builder reports, in order, for display
    inner_end: int = 0       # > 0: raw nodes [0, inner_end) hold every inner node


class BottomUp:
    """Per raw node results of the bottom-up pass (kernels/bottom_up.h): boxes carrying
    SAH cost and count in their w lanes, and meta = (range start, height | IS_LEAF).
    finalize's raw_bottom_up computes them, or the builder itself: LBVH in the walk that
    builds its hierarchy, PLOC as its clusters merge; the treelet pass (bvhcl.treelet)
    keeps them current as it rearranges either builder's tree."""

    def __init__(self, dev, n_raw):
        self.box = dev.handoff_buffer(32 * n_raw)
        self.meta = dev.handoff_buffer(8 * n_raw)


def collapse_rule(policy, cost, sah_collapse: bool, area_scale: float) -> tuple:
    """kernels/bottom_up.h CollapseRule's fields, as kernel arguments (area_scale:
    the Geometry's, see bvhcl.geometry.area_scale)."""
    return (*cost.device_costs, policy.leaf_size,
            policy.max_leaf_size, bool(sah_collapse), float(area_scale))


@dataclass(frozen=True)
class Builder:
    name: str
    build: Callable          # (geom, policy, cost, timer, **options) -> RawTree
    defaults: dict           # option -> default
    doc: str
    checks: dict             # option -> check(value) -> value (ValueError naming it)
    needs_boxes: Callable = lambda options: True   # reads Geometry.boxes (geometry.upload)

    def checked(self, options: dict) -> dict:
        """The options with every value checked (bvh.build, before any shortcut)."""
        return {k: self.checks[k](v) if k in self.checks else v for k, v in options.items()}


BUILDERS: dict[str, Builder] = {}


def register(name: str, doc: str, checks: dict | None = None, needs_boxes=None, **defaults):
    """needs_boxes: options -> whether the build reads the per-face boxes (default: it
    does); upload then computes them with the centroids, in the same pass."""
    def deco(fn):
        BUILDERS[name] = Builder(name, fn, defaults, doc, dict(checks or {}),
                                 needs_boxes or Builder.needs_boxes)
        return fn
    return deco


def methods() -> list[str]:
    return list(BUILDERS)


def get_builder(method: str) -> Builder:
    if not isinstance(method, str) or method not in BUILDERS:
        raise ValueError(f"method: unknown builder {method!r}; choose one of {', '.join(BUILDERS)}")
    return BUILDERS[method]


from . import midpoint  # noqa: E402,F401  (registers)
from . import lbvh  # noqa: E402,F401
from . import sweep_sah  # noqa: E402,F401
from . import ploc  # noqa: E402,F401
from . import binned_sah  # noqa: E402,F401
