"""Wide BVHs (4 or 8 children per node): collapse from the binary tree
(kernels/collapse.cl), traversal of ray packets (kernels/traverse_packet.cl) and of
single rays with vector box tests (kernels/traverse_wide.cl, wide_walk.h), checks,
metrics and file format.

Collapse methods:
  "sah"    SAH-optimal collapse (Ylitie, Karras, Laine 2017): dynamic programming over
           every binary subtree decides which descendants become a wide node's children
           and which subtrees become leaves (at most policy.max_leaf_size primitives; a
           binary subtree's primitives are one contiguous range of prim_ids). Binary
           leaves stay leaves even when larger than that.
  "greedy" every wide node opens its inner child of largest surface area until it has
           W children; binary leaves become leaves, inner nodes wide nodes.
Both keep prim_ids and the leaf-ordered triangles of the binary tree."""
from __future__ import annotations

import pathlib

import numpy as np
import pyopencl as cl

from .builders import LeafPolicy
from .cost import CostModel, box_areas
from .device import PendingTimings, Timer, get_device
from .geometry import tri8_bytes, tri_scale
from .mesh import Mesh, as_path
from .synced import DeviceSyncedNodes
from .prims import exclusive_scan
from .traverse import (Hits, check_rays, miss_results, query_defines, raise_bad_rays, ray_buffers,
                       read_results, result_buffers)

WIDTHS = (4, 8)
METHODS = ("sah", "greedy")
INVALID = 0xFFFFFFFF
FILE_FORMAT = "bvhcl-wide"
FILE_VERSION = 1
STACK_SIZES = (32, 64, 128, 256, 512, 1024)
LOCAL_SIZE = 64
# The largest local_size on a CPU device: PoCL runs a work-group on one thread and keeps
# every work-item's private traversal state (a packet's stacks: ~3-4 KB) on that
# thread's 8 MB stack; the packet kernel at 3072 work-items overflowed it (a crash).
CPU_LOCAL_MAX = 512


def wide_dtype(width: int) -> np.dtype:
    """Wide node layout (DESIGN.md): SoA child boxes, then child and count per slot."""
    _check_width(width)
    f = [(name, "<f4", (width,)) for name in ("lo_x", "lo_y", "lo_z", "hi_x", "hi_y", "hi_z")]
    return np.dtype(f + [("child", "<u4", (width,)), ("count", "<u4", (width,))])


def _check_width(width):
    if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or int(width) not in WIDTHS:
        raise ValueError(f"width: expected 4 or 8, got {width!r}")


# --- collapse ----------------------------------------------------------------------
def collapse(bvh, width: int = 8, method: str = "sah", device=None) -> "WideBVH":
    """Wide BVH of `width` (4 or 8) children per node from a binary BVH, on the device."""
    _check_width(width)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    W = int(width)
    dt = wide_dtype(W)
    n = bvh.n_nodes
    if n == 0:
        return WideBVH(bvh.mesh, np.zeros(0, dt), bvh.prim_ids, W, 0, method, bvh.method,
                       bvh.cost, bvh.policy, device=get_device(device) if device is not None else None)
    dev, (nb, tb, pb) = bvh._device_buffers(device)
    defines = {"WIDTH": W}
    if method == "sah":
        defines["SAH_DP"] = True
    ks = dev.kernels("collapse.cl", **defines)
    compile0 = dev.compile_seconds
    timer = Timer()
    st = "collapse"
    root = bvh._root_node()              # not all the nodes: a refit may have them on the device
    # areas on the device in units of the root's largest extent, so that float32 neither
    # overflows (1e20-unit scenes) nor underflows (1e-20) them; the root's in float64
    f32max = float(np.finfo(np.float32).max)
    extent = float(np.max(root["hi"][0].astype(np.float64) - root["lo"][0]))
    scale = min(1.0 / extent, f32max) if extent > 0 else 1.0
    root_area = float(box_areas(root["lo"].astype(np.float64) * scale,
                                root["hi"].astype(np.float64) * scale)[0])
    inv_root = min(1.0 / root_area, f32max) if root_area > 0 else 1.0
    parent = dev.empty(4 * n)
    dev.run(ks["bin_parents"], n, nb, n, parent, timer=timer, stage=st)
    visits = dev.zeros(4 * n)
    prim_first, prim_count = dev.handoff_buffer(4 * n), dev.handoff_buffer(4 * n)
    dp = method == "sah"
    cost_t = dev.handoff_buffer(4 * n * W if dp else 16)
    choice = dev.empty(n * W if dp else 16)
    kint = dev.empty(n if dp else 16)
    dev.run(ks["bin_bottom_up"], n, nb, n, parent, visits, prim_first, prim_count, cost_t,
            choice, kint, float(scale), float(inv_root), *bvh.cost.device_costs,
            bvh.policy.max_leaf_size, timer=timer, stage=st)

    # top-down, one level of wide nodes at a time; at most one wide node per binary
    # inner node (plus the root when it is a binary leaf)
    cap = n
    wide = dev.empty(dt.itemsize * cap)
    fr = [dev.empty(4 * cap), dev.empty(4 * cap)]
    sel = dev.empty(4 * W * cap)
    n_inner = dev.empty(4 * cap)
    slot = dev.empty(4 * cap)
    dev.seed((fr[0],), (0,))
    base, nf, levels = 0, 1, 0
    while nf:
        dev.run(ks["wide_select"], nf, fr[0], nf, nb, choice, kint, float(scale), sel, n_inner,
                timer=timer, stage=st)
        nxt = exclusive_scan(dev, n_inner, nf, out=slot, timer=timer, stage=st)
        dev.run(ks["wide_emit"], nf, fr[0], nf, base, base + nf, sel, slot, nb, prim_first,
                prim_count, wide, fr[1], timer=timer, stage=st)
        base += nf
        nf = nxt
        fr.reverse()
        levels += 1
    nodes = dev.read(wide, dt, base)
    timings = PendingTimings(timer, total=False)
    out = WideBVH(bvh.mesh, nodes, bvh.prim_ids, W, levels - 1, method, bvh.method, bvh.cost,
                  bvh.policy, timings=timings, device=dev, buffers=(wide, tb, pb),
                  tri_scale=bvh.tri_scale)
    st = getattr(bvh, "_refit_state", None)
    if st is not None:       # tb is shared now: the binary tree's next refit copies it first
        st.tris_buf = None
    out.compile_seconds = dev.compile_seconds - compile0
    return out


# --- the wide tree -----------------------------------------------------------------
class WideBVH(DeviceSyncedNodes):
    """Wide BVH: ``nodes`` (wide_dtype(width)) and ``prim_ids`` (the binary tree's)
    per the data contract in DESIGN.md; same queries as BVH."""

    def __init__(self, mesh: Mesh, nodes, prim_ids, width: int, depth: int, method: str,
                 source_method: str, cost: CostModel, policy: LeafPolicy, timings=None,
                 device=None, buffers=None, tri_scale=None):
        self.mesh = mesh
        self.nodes = nodes
        # the device triangles' units, as BVH.tri_scale (a collapse shares the binary
        # tree's triangles, and its scale)
        self.tri_scale = wide_tri_scale(nodes) if tri_scale is None else tri_scale
        self.prim_ids = prim_ids
        self.width = int(width)
        self.depth = int(depth)
        self.method = method
        self.source_method = source_method
        self.cost = cost
        self.policy = policy
        self.timings = timings
        self.compile_seconds = 0.0
        self.last_kernel_seconds = 0.0   # device time of the latest query's trace kernel
        self._device = device
        self._buffers = buffers      # (nodes, tri8 triangles, prim_ids) on self._device

    def __repr__(self):
        return (f"<bvhcl.WideBVH{self.width} {self.method} from {self.source_method}: "
                f"{len(self.prim_ids)} prims, {self.n_nodes} nodes, depth {self.depth}>")

    @staticmethod
    def _root_tri_scale(root):
        return wide_tri_scale(root)

    # --- queries -------------------------------------------------------------------
    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf, *, uv=True,
                  return_steps=False, device=None, packets=True,
                  local_size=LOCAL_SIZE) -> Hits:
        """Closest hit per ray, as BVH.intersect (steps: wide nodes visited, triangles
        tested; in a packet, the visits and tests the ray took part in). packets
        (default True): trace 8 consecutive rays together where they agree in direction
        signs and dominant axis (a camera's rays in raster order, their shadow rays; see
        coherent()), the others one by one; the same hits up to ties between triangles
        at equal t; not on GPU devices (see trace_wide). False: every ray alone.
        local_size: work-items per work-group (default 64; a work-item traces a packet
        or a ray), an integer from 1 to the device's (and kernel's) largest work-group,
        at most CPU_LOCAL_MAX (512) on a CPU device; ValueError otherwise."""
        dev, bufs = self._device_buffers(device)
        ks = []
        t, prim, u, v, steps = trace_wide(dev, bufs, self.tri_scale, self.n_nodes, self.width,
                                          self.depth, origins, directions, tmin, tmax, want_uv=uv,
                                          count_steps=return_steps, local=local_size,
                                          kernel_seconds=ks, packets=packets)
        self.last_kernel_seconds = ks[0] if ks else 0.0
        return Hits(t, prim, u, v, steps)

    def occluded(self, origins, directions, tmin=0.0, tmax=np.inf, *, device=None,
                 packets=True, local_size=LOCAL_SIZE) -> np.ndarray:
        """True where any triangle is hit with tmin <= t < tmax (stops at the first);
        packets and local_size as intersect's."""
        dev, bufs = self._device_buffers(device)
        ks = []
        _, hit, _, _, _ = trace_wide(dev, bufs, self.tri_scale, self.n_nodes, self.width,
                                     self.depth, origins, directions, tmin, tmax, any_hit=True,
                                     local=local_size, kernel_seconds=ks, packets=packets)
        self.last_kernel_seconds = ks[0] if ks else 0.0
        return hit.astype(bool)

    def refit(self, vertices, changed=None):
        """New vertex positions, same faces and topology; see bvhcl.refit.refit_wide."""
        from .refit import refit_wide
        return refit_wide(self, vertices, changed)

    # --- checks and metrics ----------------------------------------------------------
    def validate(self) -> "WideBVH":
        """Checks the wide-node contract; raises InvalidBVH naming the first broken node."""
        validate_wide(self.nodes, self.prim_ids, self.mesh, self.width)
        return self

    def node_boxes(self):
        """(lo, hi) of every node: the union of its children's boxes."""
        nd = self.nodes
        valid = nd["child"] != INVALID
        lo = np.stack([np.where(valid, nd[k], np.inf).min(1) for k in ("lo_x", "lo_y", "lo_z")], 1)
        hi = np.stack([np.where(valid, nd[k], -np.inf).max(1) for k in ("hi_x", "hi_y", "hi_z")], 1)
        return lo.astype(np.float32), hi.astype(np.float32)

    def sah(self) -> float:
        """SAH of the wide tree, normalised by the root's area: traversal_cost per wide
        node visited, intersection_cost per triangle, as CostModel (cost.py)."""
        if len(self.nodes) == 0:
            return 0.0
        nd = self.nodes
        lo, hi = self.node_boxes()
        area = box_areas(lo, hi)
        leaf = nd["count"] > 0
        slo = np.stack([nd["lo_x"][leaf], nd["lo_y"][leaf], nd["lo_z"][leaf]], 1)
        shi = np.stack([nd["hi_x"][leaf], nd["hi_y"][leaf], nd["hi_z"][leaf]], 1)
        leaf_area = box_areas(slo, shi)
        total = self.cost.traversal_cost * area.sum() + \
            self.cost.intersection_cost * (nd["count"][leaf].astype(np.float64) * leaf_area).sum()
        if area[0] > 0:
            return float(total / area[0])
        return float(self.cost.intersection_cost * nd["count"].max())

    def stats(self) -> dict:
        nd = self.nodes
        valid = nd["child"] != INVALID if len(nd) else np.zeros((0, self.width), bool)
        leaf = nd["count"] > 0
        counts = nd["count"][leaf]
        return {
            "method": self.method,
            "source_method": self.source_method,
            "width": self.width,
            "prims": int(len(self.prim_ids)),
            "sah": self.sah(),
            "nodes": int(len(nd)),
            "leaves": int(leaf.sum()),
            "fill_rate": float(valid.sum(1).mean()) if len(nd) else 0.0,
            "depth": self.depth,
            "leaf_size_max": int(counts.max()) if len(counts) else 0,
            "leaf_size_mean": float(counts.mean()) if len(counts) else 0.0,
            "bytes": int(nd.nbytes + self.prim_ids.nbytes + tri8_bytes(len(self.prim_ids))),
            "node_bytes": int(nd.nbytes),
            "traversal_cost": self.cost.traversal_cost,
            "intersection_cost": self.cost.intersection_cost,
        }

    # --- files -----------------------------------------------------------------------
    def save(self, path):
        """Writes an .npz (versioned); bvhcl.wide.load_wide() reads it back."""
        meta = {"format": FILE_FORMAT, "version": FILE_VERSION, "width": self.width,
                "method": self.method, "source_method": self.source_method, "depth": self.depth,
                "traversal_cost": self.cost.traversal_cost,
                "intersection_cost": self.cost.intersection_cost,
                "leaf_size": self.policy.leaf_size, "max_leaf_size": self.policy.max_leaf_size}
        from .bvh import save_npz
        save_npz(path, meta, nodes=self.nodes, prim_ids=self.prim_ids,
                 vertices=self.mesh.vertices, faces=self.mesh.faces)


def load_wide(path, device=None, data=None) -> WideBVH:
    """Reads a file written by WideBVH.save; ValueError for anything it does not
    understand. `data`: the file's arrays when the caller (bvhcl.load) already read them."""
    from .bvh import (meta_int, check_arrays, check_format, checked_load, cost_and_policy,
                      read_meta, read_npz)
    path = as_path(path)
    # a warning from checked_load points at our caller's caller when bvhcl.load called
    stacklevel = 4 if data is None else 5
    if data is None:
        data = read_npz(path)
    meta = read_meta(path, data)
    check_format(path, meta, FILE_FORMAT, FILE_VERSION, "wide version")
    try:
        W = meta_int(meta, "width")
        _check_width(W)
    except (KeyError, ValueError, TypeError):
        raise ValueError(f"{path}: bad width {meta.get('width')!r}") from None
    check_arrays(path, data, wide_dtype(W))
    return checked_load(path, lambda: WideBVH(
        Mesh(data["vertices"], data["faces"]), data["nodes"], data["prim_ids"], W,
        meta_int(meta, "depth"), meta["method"], meta.get("source_method", "?"),
        *cost_and_policy(meta), device=get_device(device) if device is not None else None),
        wide_depths, "wide ", stacklevel)


def wide_tri_scale(nodes) -> float:
    """geometry.tri_scale of a wide tree's root box (the union of the root's slots):
    the binary root's box, which a collapse keeps exactly."""
    if len(nodes) == 0:
        return 1.0
    root = nodes[0]
    used = (root["count"] > 0) | (root["child"] != INVALID)
    if not used.any():
        return 1.0
    lo = [root[f"lo_{a}"][used].min() for a in "xyz"]
    hi = [root[f"hi_{a}"][used].max() for a in "xyz"]
    return tri_scale(np.array(lo), np.array(hi))


# --- checks ------------------------------------------------------------------------
def wide_depths(nodes) -> np.ndarray:
    """Depth of every wide node (root 0)."""
    from .bvh import tree_depths

    def children(frontier):
        ch, cnt = nodes["child"][frontier], nodes["count"][frontier]
        return ch[(cnt == 0) & (ch != INVALID)].astype(np.int64)
    return tree_depths(len(nodes), children)


def validate_wide(nodes, prim_ids, mesh: Mesh, width: int):
    """The wide-node contract, checked with numpy; InvalidBVH at the first broken node."""
    from .bvh import InvalidBVH, check_shape, check_tight, uncovered_message
    F, n, W = mesh.n_faces, len(nodes), width
    if not check_shape(nodes, prim_ids, mesh, wide_dtype(W), f"wide_dtype({W})"):
        return
    child = nodes["child"].astype(np.int64)
    count = nodes["count"].astype(np.int64)
    empty = (count == 0) & (child == INVALID)
    inner = (count == 0) & ~empty
    leaf = count > 0
    idx = np.arange(n)[:, None]

    def fail(mask, what):
        rows = np.flatnonzero(mask.any(1) if mask.ndim == 2 else mask)
        if len(rows):
            k = int(rows[0])
            raise InvalidBVH(f"wide node {k}: {what} (child={child[k].tolist()}, "
                             f"count={count[k].tolist()}; {len(rows)} nodes affected)")

    fail(~(inner | leaf).any(1), "no children")
    fail(inner & (child <= idx), "child index not greater than the node's own")
    fail(inner & (child >= n), "child index past the last node")
    fail(leaf & (child + count > F), "leaf primitive range past the end of prim_ids")
    parents = np.bincount(child[inner], minlength=n)
    if n > 1:
        bad = np.flatnonzero(parents[1:] != 1)
        if len(bad):
            raise InvalidBVH(f"wide node {int(bad[0]) + 1}: referenced by {parents[bad[0] + 1]} "
                             f"parents, expected 1")
    if parents[0]:
        raise InvalidBVH("wide node 0: the root is some node's child")
    box = np.stack([nodes[k] for k in ("lo_x", "lo_y", "lo_z", "hi_x", "hi_y", "hi_z")], 2)
    fail(np.isnan(box).any(2) & ~empty, "NaN in a child box")
    # every primitive slot covered by exactly one leaf, prim_ids a permutation
    lf, lc = child[leaf], count[leaf]
    cover = np.zeros(F + 1, np.int64)
    np.add.at(cover, lf, 1)
    np.add.at(cover, lf + lc, -1)
    cover = np.cumsum(cover)[:F]
    if (cover != 1).any():
        s = int(np.flatnonzero(cover != 1)[0])
        rows, cols = np.nonzero(leaf)
        raise InvalidBVH(uncovered_message(s, int(cover[s]), child[rows, cols],
                                           child[rows, cols] + count[rows, cols],
                                           lambda j: f"wide node {rows[j]}, slot {cols[j]}"))
    seen = np.bincount(prim_ids.astype(np.int64), minlength=F)
    if len(seen) > F or (seen != 1).any():
        f = int(np.flatnonzero(seen != 1)[0])
        raise InvalidBVH(f"prim_ids: face {f} appears {seen[f]} times")
    # containment: leaf boxes hold their triangles, inner boxes their child's children
    tri = mesh.vertices[mesh.faces[prim_ids]]
    tlo, thi = tri.min(axis=1), tri.max(axis=1)
    rows, cols = np.nonzero(leaf)
    starts = child[rows, cols]
    order = np.argsort(starts, kind="stable")
    lrows, lcols, starts = rows[order], cols[order], starts[order]
    llo = np.minimum.reduceat(tlo, starts, axis=0)
    lhi = np.maximum.reduceat(thi, starts, axis=0)
    b = box[lrows, lcols]
    bad = (b[:, :3] > llo).any(1) | (b[:, 3:] < lhi).any(1)
    if bad.any():
        raise InvalidBVH(f"wide node {int(lrows[bad].min())}: leaf box does not contain its triangles")
    rows, cols = np.nonzero(inner)
    c = child[rows, cols]
    valid_c = ~empty[c]
    clo = np.where(valid_c[..., None], box[c, :, :3], np.inf).min(1)
    chi = np.where(valid_c[..., None], box[c, :, 3:], -np.inf).max(1)
    b = box[rows, cols]
    bad = (b[:, :3] > clo).any(1) | (b[:, 3:] < chi).any(1)
    if bad.any():
        raise InvalidBVH(f"wide node {int(rows[bad].min())}: child box does not contain its "
                         f"node's children")
    # exact bounds of every slot's contents, bottom up a level at a time (children
    # follow their parents); a slot holds no looser a box (bvh.check_tight)
    exact = np.full((n, W, 6), np.nan, np.float32)
    exact[lrows, lcols, :3], exact[lrows, lcols, 3:] = llo, lhi
    levels, level = [], np.zeros(1, np.int64)
    while len(level):
        levels.append(level)
        level = child[level][inner[level]]
    for level in reversed(levels):
        r, c = np.nonzero(inner[level])
        kid = exact[child[level][r, c]]                   # (k, W, 6), NaN in empty slots
        used = ~empty[child[level][r, c]][..., None]
        exact[level[r], c, :3] = np.where(used, kid[..., :3], np.inf).min(1)
        exact[level[r], c, 3:] = np.where(used, kid[..., 3:], -np.inf).max(1)
    ur, uc = np.nonzero(~empty)
    check_tight(box[ur, uc, :3], box[ur, uc, 3:], exact[ur, uc, :3], exact[ur, uc, 3:],
                lambda k: f"wide node {ur[k]}, slot {uc[k]}")


# --- traversal ---------------------------------------------------------------------
def stack_size(width: int, depth: int) -> int:
    need = (width - 1) * (depth + 1) + 1
    for s in STACK_SIZES:
        if need <= s:
            return s
    raise ValueError(f"wide tree depth {depth} needs a traversal stack of {need} > {STACK_SIZES[-1]}")


PACKET = 8                # rays per packet (kernels/traverse_packet.cl)
PACKET_SAMPLES = 64       # packets that coherent() looks at


def coherent(d: np.ndarray) -> bool:
    """Whether the rays come in packets worth tracing together: at least half of
    PACKET_SAMPLES packets spread over the query have rays that agree in direction signs
    and dominant axis, the packet kernel's own test (on others it traces ray by ray at
    a few % over the single-ray kernel; this test ~25 us). A camera's rays in raster
    order: nearly all; random directions: none."""
    n = len(d) // PACKET
    if n == 0:
        return True
    p = d[: n * PACKET].reshape(n, PACKET, 3)[:: max(1, n // PACKET_SAMPLES)][:PACKET_SAMPLES]
    # one small int per ray, sign bits and dominant axis: few numpy calls (each ~1-2 us,
    # most of a small query's test)
    sig = (p < 0) @ np.array([1, 2, 4], np.uint8) + np.abs(p).argmax(2).astype(np.uint8) * 8
    return bool(2 * (sig == sig[:, :1]).all(1).sum() >= len(sig))


def trace_wide(dev, bufs, tri_scale: float, n_nodes: int, width: int, depth: int, origins,
               directions, tmin, tmax, any_hit=False, want_uv=True, count_steps=False,
               local=LOCAL_SIZE, kernel_seconds=None, packets=True):
    """Traces the rays through a wide tree: where packets and the rays look coherent
    (coherent()), packets of 8 consecutive rays (kernels/traverse_packet.cl; the rays of
    a packet that disagree in direction go alone), else one ray per work-item
    (kernels/traverse_wide.cl). Never packets on a GPU: its SIMT lanes already trace
    neighbouring work-items' rays side by side, and a work-item's 8 rays would run one
    after another there (not measured: no GPU here)."""
    nodes_buf, tri8_buf, prims_buf = bufs
    if not isinstance(packets, (bool, np.bool_)):
        raise ValueError(f"packets: expected True or False, got {packets!r}")
    largest = min(dev.max_local, CPU_LOCAL_MAX) if dev.is_cpu else dev.max_local
    if (isinstance(local, (bool, np.bool_)) or not isinstance(local, (int, np.integer))
            or not 1 <= local <= largest):
        raise ValueError(f"local_size: expected an integer in [1, {largest}] (the "
                         f"device's largest work-group"
                         f"{f', at most {CPU_LOCAL_MAX} on a CPU device' if dev.is_cpu else ''}), "
                         f"got {local!r}")
    local = int(local)
    o, d, (tmin_a, tmin_s), (tmax_a, tmax_s) = check_rays(origins, directions, tmin, tmax,
                                                          finite=False)
    n = len(o)
    defines = query_defines(any_hit, want_uv, count_steps, tri_scale, WIDTH=width,
                            STACK_SIZE=stack_size(width, depth))
    if n == 0 or n_nodes == 0:
        raise_bad_rays(o, d)
        return miss_results(n, any_hit, count_steps)
    if packets and not dev.is_gpu and coherent(d):
        k = dev.kernels("traverse_packet.cl", **defines)["trace_packet"]
        items = (n + PACKET - 1) // PACKET
    else:
        k, items = dev.kernels("traverse_wide.cl", **defines)["trace_wide"], n
    limit = k.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, dev.cl_device)
    if local > limit:           # within the device's limit, a kernel may have a lower one
        raise ValueError(f"local_size: {local} is more than this kernel's largest "
                         f"work-group on {dev.name}, {limit}")
    ob, db, tmin_b, tmax_b = ray_buffers(dev, o, d, tmin_a, tmax_a)
    out = result_buffers(dev, n, count_steps)
    ev = dev.run(k, items, nodes_buf, n_nodes, tri8_buf, float(tri_scale), prims_buf, ob, db, n,
                 tmin_b, tmax_b, float(tmin_s), float(tmax_s), *out[1], local=local)
    results = read_results(dev, out, n, "wide traversal", o, d)
    if kernel_seconds is not None:
        kernel_seconds.append((ev.profile.end - ev.profile.start) * 1e-9)
    return results
