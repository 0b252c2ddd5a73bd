"""Refit (kernels/refit.cl): new vertex positions for the same faces, the tree's topology
kept and every box recomputed bottom-up on the device.

A full refit of a binary tree is one launch (refit_walk): each leaf's work-item
regathers its triangles into the leaf-ordered array that traversal reads, boxes the
leaf, and climbs while it is the second child to arrive at the parent (a per-node visit
counter; no work-item waits on another). A partial refit (``changed=``) and a wide
tree's refit go level by level from the deepest (the canonical layout puts every child
after its parent): one launch for the leaves, then one per level of inner nodes; a
partial refit of more than WALK_ABOVE of the faces runs the full walk instead (when
they are scattered, most of the tree is their ancestors). Each
node gets its exact float32 min/max from scratch, the same formula on every path, so
the result passes validate() exactly like a fresh build, and a partial refit writes
the same bytes a full one would. Either way the boxes stay on the device, where
traversal reads them; the host's ``nodes`` are read back on first access
(bvhcl.synced).

Per-tree bookkeeping (parents, depths, the level order, face -> leaf map, the faces in
leaf order on the device) is computed once on the first refit and cached on the tree;
the topology never changes, so later frames only hand over vertices and launch
kernels."""
from __future__ import annotations

import time

import numpy as np
import pyopencl as cl

from .device import Timer
from .geometry import tri8_bytes
from .mesh import Mesh, _validate, frozen, is_real_dtype

LOCAL = 64
RUN_LOCAL = 256        # the one work-group of refit_inner_run
SMALL_LEVEL = 4096     # levels up to this many nodes are batched into runs
WALK_ABOVE = 1 / 64    # a partial refit of more of the faces runs the full walk


def _vertex_use(mesh: Mesh):
    """(face corners per vertex, whether a face uses it): the checks of a frame's vertices
    read the second, _check_unlisted_unmoved the first."""
    valence = np.bincount(mesh.faces.ravel(), minlength=len(mesh.vertices))
    return valence, valence > 0


class _RefitState:
    """What a refit needs beyond the tree itself; built once per tree (topology)."""

    def __init__(self, bvh):
        from .bvh import node_depths
        nodes = bvh.nodes
        n = len(nodes)
        count = nodes["count"].astype(np.int64)
        first = nodes["first"].astype(np.int64)
        inner = count == 0
        self.n_nodes = n
        self.prim_ids = bvh.prim_ids
        self.inner = inner
        self.first = first
        parent = np.full(n, -1, np.int64)
        ii = np.flatnonzero(inner)
        parent[first[ii]] = ii
        parent[first[ii] + 1] = ii
        self.parent = parent
        self.depth = node_depths(nodes)
        leaves = np.flatnonzero(~inner)
        # leaves in primitive-slot order: the triangle writes then stream through memory
        self.leaves = leaves[np.argsort(first[leaves], kind="stable")].astype(np.uint32)
        # face -> leaf holding it
        F = len(bvh.prim_ids)
        self.slot_of_face = np.empty(F, np.int64)
        self.slot_of_face[bvh.prim_ids.astype(np.int64)] = np.arange(F)
        by_first = self.leaves.astype(np.int64)
        self.leaf_of_slot = np.repeat(by_first, count[by_first])
        self.valence, self.used = _vertex_use(bvh.mesh)
        self.faces = bvh.mesh.faces
        self._dev = None
        self.last_seconds = {}

    def device_lists(self, dev):
        """Faces in leaf order, the leaves, parents and the walk's visit counters (all
        zero between refits), on `dev` (uploaded once)."""
        if self._dev is not dev:
            self.faces_buf = _slot_faces(dev, self.faces, self.prim_ids)
            self.leaves_buf = dev.to_device(self.leaves)
            self.parent_buf = dev.to_device(self.parent.astype(np.uint32))   # root: -1 -> INVALID
            self.visits_buf = dev.zeros(4 * self.n_nodes)
            self._dev = dev
        return self.faces_buf, self.leaves_buf

    def scratch(self):
        if getattr(self, "_scratch", None) is None:
            self._scratch = (np.zeros(self.n_nodes, bool), np.empty(self.n_nodes, np.int64))
        return self._scratch

    def matches(self, bvh) -> bool:
        return self.prim_ids is bvh.prim_ids and self.n_nodes == bvh.n_nodes


def _slot_faces(dev, faces, prim_ids):
    """faces[prim_ids] on `dev`: slot s's face is row s, so the leaf gather reads faces
    in order instead of through prim_ids at random (1.3M faces: ~20% faster)."""
    return dev.to_device(np.ascontiguousarray(faces[prim_ids], dtype=np.uint32))


def _levels(sorted_depths):
    """(begin, count) runs of equal depth in an array sorted deepest first."""
    if len(sorted_depths) == 0:
        return []
    cut = np.flatnonzero(np.diff(sorted_depths)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(sorted_depths)]])
    return [(int(s), int(e - s)) for s, e in zip(starts, ends)]


def _plan(levels, offset=0):
    """Launch plan for inner levels [(begin, n), ...] (deepest first): big levels get a
    launch each, consecutive small ones one refit_inner_run. Items: ("level", begin, n)
    or ("run", level starts as a uint32 array with the end appended)."""
    plan, run = [], []

    def flush():
        if run:
            starts = [b for b, _ in run] + [run[-1][0] + run[-1][1]]
            plan.append(("run", np.asarray(starts, np.uint32) + np.uint32(offset)))
            run.clear()
    for begin, n in levels:
        if n <= SMALL_LEVEL:
            run.append((begin, n))
        else:
            flush()
            plan.append(("level", offset + begin, n))
    flush()
    return plan


def _pack(order, plan):
    """The node list with every run's level starts appended, as one uint32 array (one
    buffer per refit, nothing allocated per launch), and the plan with each run as
    ("run", position of its starts in that array, number of levels)."""
    parts, packed, at = [np.asarray(order, np.uint32)], [], len(order)
    for item in plan:
        if item[0] == "run":
            parts.append(item[1])
            packed.append(("run", at, len(item[1]) - 1))
            at += len(item[1])
        else:
            packed.append(item)
    return np.concatenate(parts).astype(np.uint32), packed


def _run_inner(dev, ks, plan, list_buf, nodes_buf, timer):
    for item in plan:
        if item[0] == "level":
            _, begin, n = item
            dev.run(ks["refit_inner"], n, list_buf, begin, n, nodes_buf,
                    local=LOCAL, timer=timer, stage="inner")
        else:
            _, at, n_levels = item
            dev.run(ks["refit_inner_run"], RUN_LOCAL, list_buf, at, n_levels, nodes_buf,
                    local=RUN_LOCAL, timer=timer, stage="inner")


def _state(bvh) -> _RefitState:
    st = getattr(bvh, "_refit_state", None)
    if st is None or not st.matches(bvh):
        st = _RefitState(bvh)
        bvh._refit_state = st
    return st


def check_vertices(mesh: Mesh, vertices, used=None) -> np.ndarray:
    """New positions for `mesh`'s faces as a fresh float32 (V, 3) array; ValueError (the
    BVH untouched) for a wrong shape or count, a non-numeric dtype, or NaN/Inf in a
    vertex that a face uses (bvhcl.mesh's checks and messages)."""
    v = check_vertex_shape(mesh, vertices)
    V = len(mesh.vertices)
    v32 = _aligned_empty((V, 3))                # never alias the caller's array
    with np.errstate(over="ignore"):            # overflow to Inf is reported below
        v32[...] = v
    if not np.isfinite(v32).all():              # (a flat test: 20x faster than per row)
        finite = np.isfinite(v32).all(axis=1)
        if used is None:
            used = np.zeros(V, bool)
            used[mesh.faces.ravel()] = True
        if not finite[used].all():
            _validate(v, mesh.faces)        # raises with the mesh module's message
            raise ValueError("vertices: NaN or Inf in a vertex that a face uses")
    return v32


def check_vertex_shape(mesh: Mesh, vertices) -> np.ndarray:
    """np.asarray(vertices) if it has a numeric dtype and the mesh's (V, 3) shape (what
    check_vertices checks without reading the values), else ValueError."""
    v = np.asarray(vertices)
    V = len(mesh.vertices)
    if not is_real_dtype(v.dtype):
        raise ValueError(f"vertices: expected a float array, got dtype {v.dtype}")
    if v.shape != (V, 3):
        raise ValueError(f"vertices: expected shape ({V}, 3) (the mesh's vertex count; refit "
                         f"keeps the faces), got {v.shape}")
    return v


def _aligned_empty(shape, align=4096):
    """float32 array on a page boundary, so a CPU OpenCL device can use it in place."""
    nbytes = int(np.prod(shape)) * 4
    raw = np.empty(nbytes + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off:off + nbytes].view(np.float32).reshape(shape)


def _unique_faces(faces: np.ndarray, n_faces: int) -> np.ndarray:
    """Sorted distinct face indices: by a sort when few, by a mask over the faces when
    many (a sort of 1.3M indices takes ~0.1 s, the mask ~2 ms)."""
    if len(faces) * 64 < n_faces:
        return np.unique(faces)
    mask = np.zeros(n_faces, bool)
    mask[faces] = True
    return np.flatnonzero(mask)


def _check_unlisted_unmoved(valence, mesh: Mesh, v32: np.ndarray, listed) -> None:
    """ValueError unless every face with a moved vertex is among `listed` (unique face
    indices): a partial refit recomputes only those, and an unlisted face that moved
    left a tree whose boxes miss its triangles (validate failed, rays missed). Also where
    the refit would take the full walk anyway, and in DynamicBVH's rebuilds: changed=
    means the same everywhere. One pass over the vertices; the moved vertices' corners
    (valence: face corners per vertex, _vertex_use) against those of the listed faces: no
    pass over every face unless one is missing."""
    # the moved vertices, usually few: ~1 ms for 655k vertices (a mask by any(axis=1)
    # and a dot with the valence took ~9)
    moved = np.unique(np.flatnonzero(v32 != mesh.vertices) // 3)
    mask = np.zeros(len(v32), bool)
    mask[moved] = True
    if int(valence[moved].sum()) == int(mask[mesh.faces[listed]].sum()):
        return
    unlisted = mask[mesh.faces].any(axis=1)
    unlisted[listed] = False
    bad = np.flatnonzero(unlisted)
    raise ValueError(f"changed: {len(bad)} faces moved but are not listed (a partial refit "
                     f"recomputes only the listed ones); first is face {int(bad[0])}: list "
                     "every face with a moved vertex (bvhcl.refit.changed_faces) or pass "
                     "changed=None")


def listed_faces(valence, mesh: Mesh, v32: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The distinct faces of a checked changed= (check_changed), after
    _check_unlisted_unmoved: every face with a moved vertex must be among them."""
    listed = _unique_faces(faces, mesh.n_faces)
    _check_unlisted_unmoved(valence, mesh, v32, listed)
    return listed


def check_changed(changed, n_faces: int) -> np.ndarray:
    """Face indices from a list of indices or a bool mask over faces (ValueError else)."""
    c = np.asarray(changed)
    if c.dtype == bool:
        if c.shape != (n_faces,):
            raise ValueError(f"changed: a bool mask must have shape ({n_faces},) (one per face), "
                             f"got {c.shape}")
        return np.flatnonzero(c)
    if c.size == 0:
        return np.zeros(0, np.int64)
    if c.dtype.kind not in "iu" or c.ndim != 1:
        raise ValueError(f"changed: expected 1-d face indices or a bool mask over the faces, "
                         f"got dtype {c.dtype} shape {c.shape}")
    if c.min() < 0 or c.max() >= n_faces:
        bad = c[(c < 0) | (c >= n_faces)]
        raise ValueError(f"changed: {len(bad)} face indices out of range [0, {n_faces}); "
                         f"first is {int(bad[0])}")
    return c.astype(np.int64)


def changed_faces(mesh: Mesh, vertices) -> np.ndarray:
    """Indices of the faces of `mesh` that have a vertex whose position differs in
    `vertices`: the `changed=` argument for a frame where only some vertices move."""
    moved = np.any(np.asarray(vertices, np.float32) != mesh.vertices, axis=1)
    return np.flatnonzero(moved[mesh.faces].any(axis=1))


def _same_positions(a: np.ndarray, b: np.ndarray, head: int = 1 << 14) -> bool:
    """a == b everywhere. A moving frame usually differs within its first rows, so
    those are compared first: the full pass (~1 ms per million vertices) only runs
    for frames that are, or nearly are, unchanged."""
    return bool(np.array_equal(a[:head], b[:head]) and np.array_equal(a[head:], b[head:]))


def _with_vertices(mesh: Mesh, v32: np.ndarray) -> Mesh:
    """A Mesh sharing `mesh`'s (already validated) faces, without re-checking them."""
    m = Mesh.__new__(Mesh)
    m.vertices, m.faces = frozen(v32), mesh.faces
    return m


def refit(bvh, vertices, changed=None):
    """Moves the tree's mesh to `vertices` ((V, 3), same V and faces) and updates every
    box bottom-up: the device node and triangle buffers, bvh.nodes (in place, read back
    from the device on first access: bvhcl.synced), and
    bvh.mesh (a new Mesh holding a copy of `vertices`).

    changed: None (refit everything), or the faces whose vertices moved (indices or a
    bool mask over faces): only the leaves holding them and their ancestors are
    recomputed; a face not listed whose vertex moved is a ValueError (one pass over the
    vertices: ~1.2 ms for 655k, on a ~4.3 ms refit of 1,800 faces). An empty `changed` returns
    at once and leaves the BVH as it is (vertices' shape checked, its values not read);
    so does a frame whose vertices equal the current ones (one comparison pass, no
    kernels). Bad input raises ValueError before anything is touched. Returns the BVH;
    per-stage device seconds of the last refit are in ``bvh._refit_state.last_seconds``."""
    mesh = bvh.mesh
    F = mesh.n_faces
    faces_changed = None if changed is None else check_changed(changed, F)
    if faces_changed is not None and len(faces_changed) == 0:
        check_vertex_shape(mesh, vertices)          # its values are not read
        return bvh                                  # nothing moved: touch nothing
    if F == 0:
        bvh.mesh = _with_vertices(mesh, check_vertices(mesh, vertices))
        return bvh
    st = _state(bvh)
    v32 = check_vertices(mesh, vertices, st.used)
    if faces_changed is None and _same_positions(v32, mesh.vertices):
        return bvh                                  # identical frame: one compare, no kernels
    if faces_changed is not None:       # on the walk's path too: one rule for changed=
        faces_changed = listed_faces(st.valence, mesh, v32, faces_changed)
    partial = faces_changed is not None and len(faces_changed) <= WALK_ABOVE * F
    bvh.sah_at_build                                # pin the build-time SAH before boxes move
    t0 = time.perf_counter()
    dev, bufs = bvh._device_buffers()
    tris_buf = _own_tris(bvh, st, dev, bufs)
    nodes_buf = bvh._buffers[0]
    ks = dev.kernels("refit.cl")
    faces_buf, leaves_buf = st.device_lists(dev)
    vbuf = dev.read_only(v32)      # CPU: read in place, no 8 MB copy a frame
    timer = Timer()
    if not partial:
        # all of it, or so many faces that their ancestors are a good part of the tree:
        # the one-launch walk (same bytes as the level path; faces not listed keep their
        # positions) beats listing the ancestors on the host
        dev.run(ks["refit_walk"], len(st.leaves), leaves_buf, len(st.leaves), vbuf, faces_buf,
                st.parent_buf, st.visits_buf, nodes_buf, tris_buf, float(bvh.tri_scale),
                local=LOCAL, timer=timer, stage="walk")
    else:
        dirty = _mark_ancestors(st.parent, st.leaf_of_slot[st.slot_of_face[faces_changed]],
                                st.n_nodes, st.scratch())
        leaves = dirty[~st.inner[dirty]]
        leaves = leaves[np.argsort(st.first[leaves], kind="stable")]
        inner = dirty[st.inner[dirty]]
        inner = inner[np.argsort(-st.depth[inner], kind="stable")]
        order = np.concatenate([leaves, inner]).astype(np.uint32)
        packed, plan = _pack(order, _plan(_levels(st.depth[inner]), offset=len(leaves)))
        list_buf = dev.upload(packed)
        dev.run(ks["refit_leaves"], len(leaves), list_buf, 0, len(leaves), vbuf, faces_buf,
                nodes_buf, tris_buf, float(bvh.tri_scale), local=LOCAL, timer=timer,
                stage="leaves")
        _run_inner(dev, ks, plan, list_buf, nodes_buf, timer)
    bvh._nodes_updated_on_device()       # read back only when someone looks (synced.py)
    bvh.mesh = _with_vertices(mesh, v32)
    st.last_seconds = timer.seconds()
    st.last_seconds["wall"] = time.perf_counter() - t0
    return bvh


def _mark_ancestors(parent, start, n, scratch=None):
    """Sorted indices of the nodes in `start` and all their ancestors, one numpy step
    per level. Duplicates (siblings sharing a parent) drop out through a scratch
    array, in O(frontier) without sorting or hashing. scratch: a cached (mark, slot)
    pair of length n (fresh arrays cost page faults on every call)."""
    if scratch is None:
        scratch = (np.zeros(n, bool), np.empty(n, np.int64))
    mark, slot = scratch
    mark[:] = False
    cur = np.unique(start)
    mark[cur] = True
    while len(cur):
        p = parent[cur]
        p = p[p >= 0]
        p = p[~mark[p]]
        slot[p] = np.arange(len(p))
        p = p[slot[p] == np.arange(len(p))]          # keep one copy of each
        mark[p] = True
        cur = p
    return np.flatnonzero(mark)


class _WideRefitState:
    """Wide-tree bookkeeping: levels of wide nodes, parents, face -> owning node."""

    def __init__(self, wide):
        from .wide import INVALID, wide_depths
        nodes = wide.nodes
        n = len(nodes)
        child = nodes["child"].astype(np.int64)
        count = nodes["count"].astype(np.int64)
        inner = (count == 0) & (child != INVALID)
        self.n_nodes = n
        self.prim_ids = wide.prim_ids
        self.depth = wide_depths(nodes)
        rows, cols = np.nonzero(inner)
        self.parent = np.full(n, -1, np.int64)
        self.parent[child[rows, cols]] = rows
        order = np.argsort(-self.depth, kind="stable")
        self.order = order.astype(np.uint32)
        self.levels = _levels(self.depth[order])
        F = len(wide.prim_ids)
        self.slot_of_face = np.empty(F, np.int64)
        self.slot_of_face[wide.prim_ids.astype(np.int64)] = np.arange(F)
        rows, cols = np.nonzero(count > 0)
        starts = child[rows, cols]
        by = np.argsort(starts, kind="stable")
        self.owner_of_slot = np.repeat(rows[by], count[rows[by], cols[by]])
        self.valence, self.used = _vertex_use(wide.mesh)
        self.faces = wide.mesh.faces
        self._dev = None
        self.last_seconds = {}

    matches = _RefitState.matches
    scratch = _RefitState.scratch

    def device_lists(self, dev):
        if self._dev is not dev:
            self.faces_buf = _slot_faces(dev, self.faces, self.prim_ids)
            self.order_buf = dev.to_device(self.order)
            self._dev = dev
        return self.faces_buf, self.order_buf


def _own_tris(tree, st, dev, buffers):
    """A collapse shares the binary tree's triangle buffer with its wide tree (and then
    forgets the binary tree's ownership of it, wide.collapse); the first refit of either
    after that gives it a buffer of its own (a device copy), so refitting one never moves
    the other's triangles under its boxes."""
    nodes_buf, tris_buf, prims_buf = buffers
    if getattr(st, "tris_buf", None) is not tris_buf:
        own = dev.empty(tri8_bytes(len(tree.prim_ids)))
        cl.enqueue_copy(dev.queue, own, tris_buf, byte_count=tri8_bytes(len(tree.prim_ids)))
        tree._buffers = (nodes_buf, own, prims_buf)
        st.tris_buf = own
    return st.tris_buf


def refit_wide(wide, vertices, changed=None):
    """WideBVH refit: as refit() for a binary tree, on the wide layout. The wide nodes
    are updated level by level, deepest first, one work-item per wide node recomputing
    all its slots; changed= recomputes only the nodes whose leaf slots hold changed
    faces, and their ancestors."""
    mesh = wide.mesh
    F = mesh.n_faces
    faces_changed = None if changed is None else check_changed(changed, F)
    if faces_changed is not None and len(faces_changed) == 0:
        check_vertex_shape(mesh, vertices)
        return wide
    if F == 0:
        wide.mesh = _with_vertices(mesh, check_vertices(mesh, vertices))
        return wide
    st = getattr(wide, "_refit_state", None)
    if st is None or not st.matches(wide):
        st = _WideRefitState(wide)
        wide._refit_state = st
    v32 = check_vertices(mesh, vertices, st.used)
    if faces_changed is not None:
        faces_changed = listed_faces(st.valence, mesh, v32, faces_changed)
    t0 = time.perf_counter()
    dev, bufs = wide._device_buffers()
    tris_buf = _own_tris(wide, st, dev, bufs)
    nodes_buf = wide._buffers[0]
    W = wide.width
    k = dev.kernels("refit.cl", WIDTH=W)["refit_wide"]
    faces_buf, order_buf = st.device_lists(dev)
    vbuf = dev.read_only(v32)      # CPU: read in place, no 8 MB copy a frame
    timer = Timer()
    if faces_changed is None:
        for begin, n in st.levels:
            dev.run(k, n, order_buf, begin, n, vbuf, faces_buf, nodes_buf, tris_buf,
                    float(wide.tri_scale), local=LOCAL, timer=timer, stage="refit")
    else:
        dirty = _mark_ancestors(st.parent, st.owner_of_slot[st.slot_of_face[faces_changed]],
                                st.n_nodes, st.scratch())
        order = dirty[np.argsort(-st.depth[dirty], kind="stable")]
        list_buf = dev.upload(order.astype(np.uint32))
        for begin, n in _levels(st.depth[order]):
            dev.run(k, n, list_buf, begin, n, vbuf, faces_buf, nodes_buf, tris_buf,
                    float(wide.tri_scale), local=LOCAL, timer=timer, stage="refit")
    wide._nodes_updated_on_device()      # read back only when someone looks (synced.py)
    wide.mesh = _with_vertices(mesh, v32)
    st.last_seconds = timer.seconds()
    st.last_seconds["wall"] = time.perf_counter() - t0
    return wide
