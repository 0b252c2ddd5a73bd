"""BVH: the canonical binary tree (NODE_DTYPE nodes + prim_ids), its checks, metrics,
queries and file format; build() runs geometry -> builder -> finalize on a device."""
from __future__ import annotations

import errno
import json
import os
import pathlib
import secrets
import stat
import time
import warnings

import numpy as np

from . import traverse
from .builders import LeafPolicy, get_builder
from .builders.auto import candidates as auto_candidates
from .cost import CostModel, sah_cost
from .device import PendingTimings, Timer, get_device
from .finalize import NODE_DTYPE, finalize
from .geometry import (mesh_tri_scale, too_small_to_hit, tri8_bytes, tri_scale, upload,
                       warn_lost_faces, warn_too_small)
from .mesh import Mesh, as_mesh, as_path
from .synced import DeviceSyncedNodes

FILE_FORMAT = "bvhcl-bvh"
FILE_VERSION = 1


class InvalidBVH(Exception):
    """A tree breaks the node contract; the message names the first broken node."""


class BVH(DeviceSyncedNodes):
    """Binary BVH over a mesh. ``nodes`` (NODE_DTYPE) and ``prim_ids`` follow the data
    contract in DESIGN.md; ``timings`` holds per-stage device seconds (compile excluded,
    which is ``compile_seconds``)."""

    def __init__(self, mesh: Mesh, nodes, prim_ids, depth: int, method: str, options: dict,
                 cost: CostModel, policy: LeafPolicy, timings=None, compile_seconds=0.0,
                 device=None, buffers=None, tri_scale=None):
        self.mesh = mesh
        self.nodes = nodes
        # the device triangles' units (geometry.tri_scale; `buffers` made in them); a
        # refit writes in these, and the next query moves them to what the new root box
        # asks for (synced.py _follow_tri_scale)
        self.tri_scale = root_tri_scale(nodes) if tri_scale is None else tri_scale
        self.prim_ids = prim_ids
        self.depth = int(depth)
        self.method = method
        self.options = dict(options)
        self.cost = cost
        self.policy = policy
        self.timings = timings
        self.compile_seconds = compile_seconds
        self._device = device
        self._buffers = buffers      # (nodes, tri8 triangles, prim_ids) on self._device
        self._sah_at_build = None

    def __repr__(self):
        return (f"<bvhcl.BVH {self.method}: {len(self.prim_ids)} prims, {self.n_nodes} nodes, "
                f"depth {self.depth}>")

    # --- device buffers ------------------------------------------------------------
    @staticmethod
    def _root_tri_scale(root):
        return root_tri_scale(root)

    def _release_device_buffers(self, keep_nodes: bool = True):
        """Drops the tree's device copies (nodes, triangles, prim_ids; they return to the
        device's buffer pool, bvhcl.pool). The host arrays stay: the next query uploads
        them again. keep_nodes=False: for a tree about to be discarded, whose nodes on the
        device (a build's or a refit's, synced.py) need not be read back first; it must
        not be used again."""
        if keep_nodes:
            self.nodes               # the device's boxes back to the host first (synced.py)
        self._buffers = None
        st = getattr(self, "_refit_state", None)
        if st is not None:
            st.tris_buf = None

    # --- queries -------------------------------------------------------------------
    def intersect(self, origins, directions, tmin=0.0, tmax=np.inf, *, uv=True,
                  return_steps=False, device=None) -> traverse.Hits:
        """Closest hit per ray. origins, directions: (n, 3) (or (3,), broadcast); t is in
        units of |direction|; tmin/tmax scalars or (n,) arrays; hits with tmin <= t < tmax.
        uv=False skips barycentrics (zeros); return_steps adds per-ray step counts."""
        dev, (nb, tb, pb) = self._device_buffers(device)
        t, prim, u, v, steps = traverse.trace(dev, nb, self.n_nodes, tb, self.tri_scale, pb,
                                              self.depth, origins, directions, tmin, tmax,
                                              want_uv=uv, count_steps=return_steps)
        return traverse.Hits(t, prim, u, v, steps)

    def occluded(self, origins, directions, tmin=0.0, tmax=np.inf, *, device=None) -> np.ndarray:
        """True where any triangle is hit with tmin <= t < tmax (stops at the first)."""
        dev, (nb, tb, pb) = self._device_buffers(device)
        _, hit, _, _, _ = traverse.trace(dev, nb, self.n_nodes, tb, self.tri_scale, pb,
                                         self.depth, origins, directions, tmin, tmax,
                                         any_hit=True)
        return hit.astype(bool)

    # --- layouts and updates (implemented in wide.py and refit.py) -------------------
    def collapse(self, width: int = 8, method: str = "sah"):
        """Wide BVH (width 4 or 8) from this tree; see bvhcl.wide."""
        from .wide import collapse
        return collapse(self, width=width, method=method)

    def refit(self, vertices, changed=None):
        """New vertex positions, same faces and topology: boxes updated bottom-up on the
        device; see bvhcl.refit."""
        from .refit import refit
        return refit(self, vertices, changed=changed)

    @property
    def sah_at_build(self) -> float:
        if getattr(self, "_sah_at_build", None) is None:
            self._sah_at_build = sah_cost(self.nodes["lo"], self.nodes["hi"], self.nodes["count"], self.cost)
        return self._sah_at_build

    @property
    def degradation(self) -> float:
        """SAH now / SAH when built (1.0 until a refit moves things)."""
        now = sah_cost(self.nodes["lo"], self.nodes["hi"], self.nodes["count"], self.cost)
        return now / self.sah_at_build if self.sah_at_build > 0 else 1.0

    # --- checks and metrics ----------------------------------------------------------
    def validate(self) -> "BVH":
        """Checks the node contract; raises InvalidBVH naming the first broken node."""
        validate_tree(self.nodes, self.prim_ids, self.mesh)
        return self

    def stats(self) -> dict:
        nodes = self.nodes
        count = nodes["count"]
        leaves = count > 0
        depth = node_depths(nodes)
        degenerate = int(self.mesh.degenerate_mask().sum()) if self.mesh.n_faces else 0
        sizes, freq = np.unique(count[leaves], return_counts=True)
        nbytes = nodes.nbytes + self.prim_ids.nbytes + tri8_bytes(len(self.prim_ids))
        return {
            "method": self.method,
            "prims": int(len(self.prim_ids)),
            "sah": sah_cost(nodes["lo"], nodes["hi"], count, self.cost),
            "sah_at_build": self.sah_at_build,
            "depth_max": int(depth.max()) if len(nodes) else 0,
            "depth_mean": float(depth[leaves].mean()) if leaves.any() else 0.0,
            "nodes": int(len(nodes)),
            "inner": int((~leaves).sum()),
            "leaves": int(leaves.sum()),
            "leaf_size_max": int(count.max()) if len(nodes) else 0,
            "leaf_size_mean": float(count[leaves].mean()) if leaves.any() else 0.0,
            "leaf_size_hist": {int(s): int(c) for s, c in zip(sizes, freq)},
            "degenerate_prims": degenerate,
            "bytes": int(nbytes),
            "traversal_cost": self.cost.traversal_cost,
            "intersection_cost": self.cost.intersection_cost,
        }

    # --- files -----------------------------------------------------------------------
    def save(self, path):
        """Writes an .npz (versioned); bvhcl.load() reads it back."""
        meta = {"format": FILE_FORMAT, "version": FILE_VERSION, "method": self.method,
                "options": self.options, "depth": self.depth,
                "traversal_cost": self.cost.traversal_cost,
                "intersection_cost": self.cost.intersection_cost,
                "leaf_size": self.policy.leaf_size, "max_leaf_size": self.policy.max_leaf_size}
        save_npz(path, meta, nodes=self.nodes, prim_ids=self.prim_ids,
                 vertices=self.mesh.vertices, faces=self.mesh.faces)


def save_target(path) -> pathlib.Path:
    """The file a save to `path` (str, bytes or os.PathLike) writes: symlinks resolved;
    ValueError, before anything is built or written, for an empty path, a missing
    directory or something there that is not a regular file."""
    name = str(as_path(path))
    target = pathlib.Path(os.path.realpath(name))
    if target.exists() and not target.is_file():
        # the rename in save_npz would replace a FIFO, a device or a socket with a file
        raise ValueError(f"path: {name} exists and is not a regular file")
    if not target.parent.is_dir():
        raise ValueError(f"path: {name}: directory {target.parent} does not exist")
    return target


def save_npz(path, meta: dict, **arrays):
    """meta (as JSON) and arrays into the .npz `path`, all or nothing where it can be: to
    a new temporary file beside the file (the target of a symlink) and renamed over it,
    so a failure (metadata that is not JSON, a full disk) leaves an existing file as it
    was. Only a directory that refuses new files (permissions, read-only) gets the file
    written in place."""
    text = json.dumps(meta)                       # fails before any file is touched
    target = save_target(path)
    try:
        fd, tmp = _new_file_beside(target)
    except OSError as e:
        if e.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise OSError(e.errno, f"{path}: cannot write ({e.strerror})") from None
        fd = None
    if fd is None:
        try:
            with open(target, "wb") as f:
                np.savez(f, meta=np.array(text), **arrays)
        except OSError as e:
            raise OSError(e.errno, f"{path}: cannot write ({e.strerror})") from None
        return
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(text), **arrays)
        if target.exists():                       # an existing file keeps its mode
            os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
        os.replace(tmp, target)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, f"{path}: cannot write ({e.strerror}, writing {tmp})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _new_file_beside(target: pathlib.Path):
    """(fd, path) of a new file in target's directory under a random name, created with
    mode 0666 so the process's umask applies as to any new file."""
    while True:
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666), tmp
        except FileExistsError:
            continue


def load(path, device=None):
    """Reads a file written by BVH.save or WideBVH.save (a BVH or a WideBVH); ValueError
    for anything it does not understand."""
    path = as_path(path)
    data = read_npz(path)
    meta = read_meta(path, data)
    from . import wide
    if meta.get("format") == wide.FILE_FORMAT:
        return wide.load_wide(path, device, data)
    check_format(path, meta, FILE_FORMAT, FILE_VERSION, "version")
    check_arrays(path, data, NODE_DTYPE)
    return checked_load(path, lambda: BVH(
        Mesh(data["vertices"], data["faces"]), data["nodes"], data["prim_ids"],
        meta_int(meta, "depth"), meta["method"], meta_options(meta), *cost_and_policy(meta),
        device=get_device(device) if device is not None else None), node_depths, "")


# --- file checks shared with wide.load_wide ---------------------------------------------
def read_npz(path: pathlib.Path) -> dict:
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
        if magic != b"PK\x03\x04":          # np.load would read a .npy or try unpickling
            raise ValueError(f"{path}: not a bvhcl .npz file (not a zip archive)")
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except Exception as e:
        if isinstance(e, ValueError) and str(e).startswith(f"{path}:"):
            raise
        raise ValueError(f"{path}: not a readable bvhcl .npz file ({type(e).__name__}: {e})") from None


def read_meta(path: pathlib.Path, data: dict) -> dict:
    try:
        meta = json.loads(str(data["meta"]))
    except (KeyError, ValueError):
        meta = None
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: no bvhcl metadata (not written by bvhcl's save)")
    return meta


def check_format(path, meta: dict, fmt: str, version: int, what: str):
    if meta.get("format") != fmt:
        raise ValueError(f"{path}: format {meta.get('format')!r} is not {fmt!r}")
    if meta.get("version") != version:
        raise ValueError(f"{path}: file version {meta.get('version')!r}; this bvhcl reads "
                         f"{what} {version}")


def check_arrays(path, data: dict, node_dtype):
    for key, dtype in (("nodes", np.dtype(node_dtype)), ("prim_ids", np.dtype(np.uint32))):
        if key not in data:
            raise ValueError(f"{path}: missing array {key!r}")
        if data[key].dtype != dtype or data[key].ndim != 1:
            raise ValueError(f"{path}: array {key!r} has dtype {data[key].dtype} shape "
                             f"{data[key].shape}, expected 1-d {dtype}")
    if "vertices" not in data or "faces" not in data:
        raise ValueError(f"{path}: missing the mesh arrays")


def cost_and_policy(meta: dict):
    """(CostModel, LeafPolicy) from saved metadata; bad values raise ValueError."""
    return (CostModel(meta["traversal_cost"], meta["intersection_cost"]),
            LeafPolicy(meta_int(meta, "leaf_size"), meta_int(meta, "max_leaf_size")))


def meta_options(meta) -> dict:
    """The builder options of saved metadata: a mapping (ValueError otherwise)."""
    options = meta.get("options", {})
    if not isinstance(options, dict):
        raise ValueError(f"metadata 'options' is {options!r}, expected a mapping")
    return options


def meta_int(meta, key) -> int:
    """An integer field of saved metadata (12.7 or "12" is not one: ValueError)."""
    v = meta[key]
    if not isinstance(v, int) or isinstance(v, bool):
        raise ValueError(f"metadata {key!r} is {v!r}, expected an integer")
    return v


def root_tri_scale(nodes) -> float:
    """geometry.tri_scale of a binary tree's root box (1 for an empty tree)."""
    return tri_scale(nodes["lo"][0], nodes["hi"][0]) if len(nodes) else 1.0


def single_leaf(mesh: Mesh) -> np.ndarray:
    """The whole tree of a scene with at most leaf_size faces: one leaf over them all."""
    tri = mesh.vertices[mesh.faces]
    node = np.zeros(1, NODE_DTYPE)
    node["lo"] = tri.reshape(-1, 3).min(axis=0)
    node["hi"] = tri.reshape(-1, 3).max(axis=0)
    node["count"] = mesh.n_faces
    return node


def tree_depths(n: int, children) -> np.ndarray:
    """Depth of every node of an n-node tree rooted at 0, one numpy pass per level:
    children(frontier) gives the child indices of the frontier's nodes (binary and wide
    layouts differ only there). InvalidBVH if the child links have a cycle."""
    depth = np.zeros(n, np.int64)
    if n == 0:
        return depth
    frontier = np.array([0])
    d = 0
    while len(frontier):
        depth[frontier] = d
        frontier = children(frontier)
        d += 1
        if d > n:
            raise InvalidBVH("node graph has a cycle")
    return depth


def node_depths(nodes) -> np.ndarray:
    """Depth of every node of a binary tree (root 0)."""
    def children(frontier):
        first = nodes["first"][frontier[nodes["count"][frontier] == 0]].astype(np.int64)
        return np.concatenate([first, first + 1])
    return tree_depths(len(nodes), children)


def checked_load(path, make, depths, what: str, stacklevel: int = 4):
    """make() -> the tree read from `path`, validated and its recorded depth checked
    against depths(nodes); any inconsistency is a ValueError naming the file.
    stacklevel: of the lost-faces warning, counted from here (4: load's caller)."""
    try:
        tree = make()
        tree.validate()
        if depths(tree.nodes).max(initial=0) != tree.depth:
            raise InvalidBVH("recorded depth does not match the tree")
    except (InvalidBVH, KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: corrupt bvhcl {what}file: {e}") from None
    # the triangles' units from the mesh, not from the saved root box (a root grown to
    # 1e30 picked units in which every ray missed, when validate still accepted any box
    # that contains its subtree). Faces too small to be hit in them are reported, as by
    # build.
    tree.tri_scale = mesh_tri_scale(tree.mesh)
    warn_lost_faces(tree.mesh, tree.tri_scale, stacklevel)
    return tree


def check_shape(nodes, prim_ids, mesh: Mesh, dtype, dtype_name: str) -> bool:
    """The checks every layout starts with (node dtype, one prim id per face, nodes iff
    faces); InvalidBVH on the first that fails. False for an empty mesh: nothing else
    to check."""
    F, n = mesh.n_faces, len(nodes)
    if nodes.dtype != dtype:
        raise InvalidBVH(f"nodes have dtype {nodes.dtype}, expected {dtype_name}")
    if len(prim_ids) != F:
        raise InvalidBVH(f"prim_ids has {len(prim_ids)} entries for {F} faces")
    if F == 0:
        if n:
            raise InvalidBVH("an empty mesh must have no nodes")
        return False
    if n == 0:
        raise InvalidBVH("no nodes for a non-empty mesh")
    if prim_ids.dtype != np.uint32 or prim_ids.ndim != 1:
        raise InvalidBVH(f"prim_ids have dtype {prim_ids.dtype} and {prim_ids.ndim} "
                         "dimension(s), expected one dimension of uint32")
    if int(prim_ids.max()) >= F:                 # before any bincount: no huge allocation
        raise InvalidBVH(f"prim_ids: entry {int(np.argmax(prim_ids >= F))} is "
                         f"{int(prim_ids.max())}, past the {F} faces")
    return True


def uncovered_message(s: int, cover: int, starts, ends, name) -> str:
    """The message for primitive slot s covered by `cover` leaves (not 1): named after a
    leaf that covers it, else the leaf that ends at the gap or the next one after it;
    starts, ends: the leaves' ranges, name(j): how leaf j is called."""
    own = np.flatnonzero((starts <= s) & (s < ends))
    if not len(own):
        own = np.flatnonzero(ends == s)
    if not len(own):
        after = np.flatnonzero(starts > s)
        own = after[np.argsort(starts[after], kind="stable")[:1]]
    where = name(int(own[0])) if len(own) else "a leaf"
    return f"{where}: primitive slot {s} is covered by {cover} leaves"


def check_tight(lo, hi, exact_lo, exact_hi, where) -> None:
    """Bounds no looser than the exact ones (contained is checked before): the contract
    allows growth by rounding, a few ulps; a box grown beyond (to 1e30, say) made a tree
    pick other triangle units and normalised its SAH by the wrong area."""
    tol_lo = 4 * np.spacing(np.abs(exact_lo).astype(np.float32))
    tol_hi = 4 * np.spacing(np.abs(exact_hi).astype(np.float32))
    loose = (lo < exact_lo - tol_lo).any(-1) | (hi > exact_hi + tol_hi).any(-1)
    loose |= ~np.isfinite(lo).all(-1) | ~np.isfinite(hi).all(-1)
    if loose.any():
        k = int(np.flatnonzero(loose)[0])
        raise InvalidBVH(f"{where(k)}: box {lo[k].tolist()} .. {hi[k].tolist()} is looser than "
                         f"its contents' bounds {exact_lo[k].tolist()} .. {exact_hi[k].tolist()}")


def validate_tree(nodes, prim_ids, mesh: Mesh):
    """The node contract, checked with numpy; raises InvalidBVH at the first broken node."""
    if not check_shape(nodes, prim_ids, mesh, NODE_DTYPE, "NODE_DTYPE"):
        return
    F = mesh.n_faces
    n = len(nodes)
    first = nodes["first"].astype(np.int64)
    count = nodes["count"].astype(np.int64)
    idx = np.arange(n)
    inner = count == 0

    def fail(mask, what):
        bad = np.flatnonzero(mask)
        if len(bad):
            k = int(bad[0])
            raise InvalidBVH(f"node {k}: {what} (first={first[k]}, count={count[k]}; "
                             f"{len(bad)} nodes affected)")

    fail(inner & (first <= idx), "child index not greater than the node's own")
    fail(inner & (first + 1 >= n), "child index past the last node")
    fail(~inner & (first + count > F), "leaf primitive range past the end of prim_ids")
    parents = np.zeros(n, np.int64)
    np.add.at(parents, first[inner], 1)
    np.add.at(parents, first[inner] + 1, 1)
    fail(parents[1:] != 1, "not referenced by exactly one parent") if n > 1 else None
    if n > 1 and parents[0]:
        raise InvalidBVH("node 0: the root is some node's child")
    fail(np.isnan(nodes["lo"]).any(1) | np.isnan(nodes["hi"]).any(1), "NaN in bounds")
    # every primitive slot covered by exactly one leaf, and prim_ids a permutation
    cover = np.zeros(F + 1, np.int64)
    np.add.at(cover, first[~inner], 1)
    np.add.at(cover, first[~inner] + count[~inner], -1)
    cover = np.cumsum(cover)[:F]
    if (cover != 1).any():
        s = int(np.flatnonzero(cover != 1)[0])
        leaves = np.flatnonzero(~inner)
        raise InvalidBVH(uncovered_message(s, int(cover[s]), first[leaves],
                                           first[leaves] + count[leaves],
                                           lambda j: f"node {leaves[j]}"))
    seen = np.bincount(prim_ids.astype(np.int64), minlength=F)
    if len(seen) > F or (seen != 1).any():
        f = int(np.flatnonzero(seen != 1)[0])
        raise InvalidBVH(f"prim_ids: face {f} appears {seen[f]} times")
    # exact containment: leaves hold their triangles' vertices, parents their children
    tri = mesh.vertices[mesh.faces[prim_ids]]
    tlo, thi = tri.min(axis=1), tri.max(axis=1)
    leaf = np.flatnonzero(~inner)
    order = np.argsort(first[leaf], kind="stable")
    leaf = leaf[order]
    starts = first[leaf]
    llo = np.minimum.reduceat(tlo, starts, axis=0)
    lhi = np.maximum.reduceat(thi, starts, axis=0)
    bad = (nodes["lo"][leaf] > llo).any(1) | (nodes["hi"][leaf] < lhi).any(1)
    if bad.any():
        k = int(leaf[np.flatnonzero(bad)].min())
        raise InvalidBVH(f"node {k}: leaf box does not contain its triangles")
    par = np.flatnonzero(inner)
    for c in (first[par], first[par] + 1):
        bad = (nodes["lo"][par] > nodes["lo"][c]).any(1) | (nodes["hi"][par] < nodes["hi"][c]).any(1)
        if bad.any():
            k = int(par[np.flatnonzero(bad)].min())
            raise InvalidBVH(f"node {k}: box does not contain its child's box")
    # exact bounds of every subtree, bottom up a level at a time (children follow their
    # parents, so the levels from the root come out in one pass each)
    elo, ehi = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
    elo[leaf], ehi[leaf] = llo, lhi
    levels, level = [], np.zeros(1, np.int64)
    while len(level):
        levels.append(level)
        kids = first[level[inner[level]]]
        level = np.concatenate([kids, kids + 1])
    for level in reversed(levels):
        p = level[inner[level]]
        elo[p] = np.minimum(elo[first[p]], elo[first[p] + 1])
        ehi[p] = np.maximum(ehi[first[p]], ehi[first[p] + 1])
    check_tight(nodes["lo"], nodes["hi"], elo, ehi, lambda k: f"node {k}")


MAX_FACES = 1 << 30      # kernels/bottom_up.h COUNT_TAG, binned_sah.cl ID_TAG


DEPTH_FALLBACK = "binned_sah"   # the builder of trees too deep to trace (build())


def build(mesh, method: str = "binned_sah", leaf_size: int = 4, device=None, *,
          max_leaf_size: int | None = None, traversal_cost: float = 1.0,
          intersection_cost: float = 1.0, **options) -> BVH:
    """Builds a BVH on an OpenCL device.

    mesh: a Mesh, (vertices, faces), an (n, 3, 3) array, a trimesh.Trimesh or a path.
    method: a registered builder (bvhcl.methods()), or "auto" with option quality =
    "fast" | "balanced" (default) | "high" (bvhcl.builders.auto.TABLE picks the builder
    from the scene size; "high" builds two candidates and keeps the lower SAH;
    bvh.method tells which; with several candidates bvh.options["auto_sah"] holds the
    SAH of each). A scene of at most leaf_size faces is
    one leaf, built without any kernel launch. leaf_size (4): nodes with at most
    this many primitives become leaves. max_leaf_size (default max(8, leaf_size)): the
    largest leaf that SAH termination or collapse may make. traversal_cost (1.0),
    intersection_cost (1.0): the SAH cost model. Other keyword options go to the builder.
    At most 2^30 - 1 faces (ValueError above). A tree deeper than traversal can go
    (traverse.MAX_DEPTH, 255) is built again, with a RuntimeWarning: without the
    treelet pass where it ran (treelet_rounds, which can deepen a tree), else (PLOC on
    long chains of nested triangles) with DEPTH_FALLBACK."""
    mesh = as_mesh(mesh)
    if method == "auto":
        return _build_auto(mesh, leaf_size, device, options, max_leaf_size=max_leaf_size,
                           traversal_cost=traversal_cost, intersection_cost=intersection_cost)
    builder = get_builder(method)
    unknown = set(options) - set(builder.defaults)
    if unknown:
        known = ", ".join(builder.defaults) or "none"
        raise ValueError(f"method {method!r}: unknown option(s) {', '.join(sorted(unknown))} "
                         f"(its options: {known})")
    # numpy scalars as Python values: options are saved as JSON (BVH.save)
    opts = builder.checked({**builder.defaults, **{k: v.item() if isinstance(v, np.generic) else v
                                                   for k, v in options.items()}})
    if max_leaf_size is None:
        max_leaf_size = max(8, leaf_size) if isinstance(leaf_size, (int, np.integer)) else 8
    policy = LeafPolicy(leaf_size, max_leaf_size)       # ValueErrors name the argument
    cost = CostModel(traversal_cost, intersection_cost)
    dev = get_device(device)
    if mesh.n_faces >= MAX_FACES:
        raise ValueError(f"mesh: {mesh.n_faces} faces; bvhcl builds at most {MAX_FACES - 1} "
                         "(primitive ids and counts are 30-bit on the device)")
    if mesh.n_faces == 0:                     # no tree, no kernel launch: timings as one leaf's
        return BVH(mesh, np.zeros(0, NODE_DTYPE), np.zeros(0, np.uint32), 0, method, opts,
                   cost, policy, timings={"total": 0.0, "wall": 0.0}, device=dev)
    if mesh.n_faces <= policy.leaf_size:      # one leaf: no builder, no kernel launch
        bvh = BVH(mesh, single_leaf(mesh), np.arange(mesh.n_faces, dtype=np.uint32), 0, method,
                  opts, cost, policy, timings={"total": 0.0, "wall": 0.0}, device=dev)
        lost = np.flatnonzero(too_small_to_hit(mesh, bvh.tri_scale))
        warn_too_small(len(lost), lost[0] if len(lost) else -1, mesh.n_faces, bvh.tri_scale)
        return bvh
    compile0 = dev.compile_seconds
    timer = Timer()
    wall0 = time.perf_counter()
    try:
        geom = upload(dev, mesh, timer, boxes=builder.needs_boxes(opts))
        raw = builder.build(geom, policy, cost, timer, **opts)
        fin = finalize(geom, raw, policy, cost, timer)
    except BaseException:
        # a CPU device reads the mesh's arrays in place (Device.read_only): let the queued
        # kernels finish before the error frees them (a bad option raised after the
        # upload used to crash the process)
        dev.finish()
        raise
    if fin.depth > traverse.MAX_DEPTH and opts.get("treelet_rounds"):
        # the treelet pass can deepen a tree (bvhcl.treelet); the same builder without it
        # keeps the method (PLOC chooses its top within the limit)
        warnings.warn(f"method {method!r}: the tree's depth {fin.depth} after the treelet "
                      f"pass exceeds the traversal's limit {traverse.MAX_DEPTH}; built "
                      "again with treelet_rounds=0", RuntimeWarning, stacklevel=2)
        return build(mesh, method, leaf_size, dev, max_leaf_size=max_leaf_size,
                     traversal_cost=traversal_cost, intersection_cost=intersection_cost,
                     **{**options, "treelet_rounds": 0})
    if fin.depth > traverse.MAX_DEPTH and method != DEPTH_FALLBACK:
        # only a clustering builder gets here (PLOC on nested triangles: one merge per
        # level); binned SAH bounds its depth (DEPTH_GUARD)
        warnings.warn(f"method {method!r}: the tree's depth {fin.depth} exceeds the "
                      f"traversal's limit {traverse.MAX_DEPTH}; built with "
                      f"{DEPTH_FALLBACK!r} instead (bvh.method)", RuntimeWarning, stacklevel=2)
        return build(mesh, DEPTH_FALLBACK, leaf_size, dev, max_leaf_size=max_leaf_size,
                     traversal_cost=traversal_cost, intersection_cost=intersection_cost)
    wall = time.perf_counter() - wall0
    compile_s = dev.compile_seconds - compile0
    timings = PendingTimings(timer, wall=wall - compile_s)
    bvh = BVH(mesh, np.empty(fin.n_nodes, NODE_DTYPE), fin.prim_ids, fin.depth, method, opts,
              cost, policy, timings, compile_s, dev, (fin.nodes_buf, fin.tris_buf, fin.prims_buf),
              fin.tri_scale)
    bvh._nodes_stale = True         # the nodes are on the device; read on first access (synced.py)
    warn_too_small(*fin.too_small, mesh.n_faces, fin.tri_scale)
    return bvh


def _build_auto(mesh, leaf_size, device, options, **common) -> BVH:
    """method="auto": the candidates of auto.TABLE for this size and quality, the tree of
    lowest SAH kept (ties: the first candidate). Builder options cannot be passed: which
    builder runs depends on the scene."""
    options = dict(options)
    quality = options.pop("quality", "balanced")
    if options:
        raise ValueError(f"method 'auto': unknown option(s) {', '.join(sorted(options))} (its "
                         "only option is quality; builder options need an explicit method)")
    picks = auto_candidates(mesh.n_faces, quality)
    if len(picks) == 1:             # nothing to compare: no SAH pass
        bvh = build(mesh, picks[0], leaf_size, device, **common)
        bvh.options["auto_quality"] = quality
        return bvh
    best, sahs = None, {}
    for method in picks:
        bvh = build(mesh, method, leaf_size, device, **common)
        sahs[method] = bvh.sah_at_build
        if best is None or sahs[method] < best.sah_at_build:
            best = bvh
        del bvh                     # the loser's buffers go back to the pool
    best.options.update(auto_quality=quality, auto_sah=sahs)
    return best

