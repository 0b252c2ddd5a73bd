"""Per-primitive bounds and centroids on the device (kernels/geometry.cl)."""
from __future__ import annotations

import math
import warnings

from dataclasses import dataclass

import numpy as np
import pyopencl.cltypes as cltypes

from .device import Device, Timer
from .mesh import Mesh, zero_area

BOX_DTYPE = np.dtype([("lo", "<f4", 4), ("hi", "<f4", 4)])
REDUCE_CHUNK = 1024
STREAM_LOCAL = 1024  # work-group size of the streaming kernels: one fence per group (bvh.h)


def stream_local(dev: Device) -> int:
    """The streaming kernels' work-group size: each group ends in one fence (bvh.h
    STREAM_FENCE), which waits for its streamed lines to reach memory (at 64 work-items
    a group those fences doubled the kernels' time on icosphere(8)). Streaming stores
    and fences are x86 only, so other devices keep the usual 64."""
    return min(STREAM_LOCAL, dev.max_local) if dev.is_cpu else 64


BOUNDS_CHUNK = 64   # faces per work-item of prim_bounds / prim_centroids (each writes
                    # its chunk's bounds: the scene's come from n / 64 partial boxes)


@dataclass
class Geometry:
    """What builders see: n primitives' centroids (float4[n]) and boxes (Box[n]), and
    the scene's bounds of both (`bounds`, `centroid_bounds`: device buffers of one Box),
    plus the uploaded mesh for finalize and traversal. upload computes boxes and
    centroids in one pass, or the centroids alone for a builder that reads no per-face
    boxes (Builder.needs_boxes); boxes are then computed on first use. The pass leaves
    each chunk's bounds behind, so the scene's need no pass over every face again."""
    dev: Device
    n: int
    vertices: object
    faces: object
    centroids: object
    area_scale: float         # power of two: scaled_area's s (kernels/bvh.h, area_scale())
    timer: Timer
    _boxes: object = None
    _parts: dict = None       # "bounds" / "centroid_bounds" -> chunk partials, then the Box
    # uint[2] on the device, written by gather_triangles: how many of the triangles it
    # gathered the test cannot hit in their own units (tri_scale 1), and the first one's
    # leaf position; finalize reads it with the root when no rescale follows
    lost: object = None

    @property
    def n_chunks(self) -> int:
        return -(-self.n // BOUNDS_CHUNK)

    @property
    def boxes(self):
        if self._boxes is None:
            self._boxes = self.dev.empty(32 * self.n)
            parts = {k: self.dev.empty(32 * self.n_chunks) for k in ("bounds", "centroid_bounds")}
            self._run("prim_bounds", self._boxes, self.centroids, parts["bounds"],
                      parts["centroid_bounds"])
            self._parts = {k: (v, False) for k, v in parts.items()}
        return self._boxes

    def _centroids_only(self):
        part = self.dev.empty(32 * self.n_chunks)
        self._run("prim_centroids", self.centroids, part)
        self._parts = {"centroid_bounds": (part, False)}

    def _run(self, kernel, *outs):
        self.dev.run(self.dev.kernels("geometry.cl")[kernel], self.n_chunks, self.vertices,
                     self.faces, self.n, BOUNDS_CHUNK, *outs, local=64, timer=self.timer,
                     stage="bounds")

    def _reduced(self, key):
        if key not in self._parts:
            self.boxes                  # noqa: B018  (the boxes' pass leaves their bounds)
        buf, done = self._parts[key]
        if not done:
            buf = reduce_bounds(self.dev, buf, self.n_chunks, self.timer)
            self._parts[key] = (buf, True)
        return buf

    @property
    def bounds(self):
        """The scene's box (a device Box[1])."""
        return self._reduced("bounds")

    @property
    def centroid_bounds(self):
        """The box of the faces' centroids (box centres; a device Box[1])."""
        return self._reduced("centroid_bounds")


def upload(dev: Device, mesh: Mesh, timer: Timer, boxes: bool = True) -> Geometry:
    n = mesh.n_faces
    # read in place on CPU devices (the build ends in a blocking read, and a Mesh's
    # arrays do not change): no 24 MB copy into new buffers per icosphere(8) build
    vbuf = dev.read_only(mesh.vertices)
    fbuf = dev.read_only(mesh.faces)
    geom = Geometry(dev, n, vbuf, fbuf, dev.empty(16 * n), area_scale(mesh.vertices), timer)
    if boxes:
        geom.boxes                  # noqa: B018  (prim_bounds: boxes and centroids at once)
    else:
        geom._centroids_only()
    return geom


AREA_TOP = 40   # area_scale puts the largest coordinate at 2^40 (areas up to ~2^82)


def area_scale(vertices) -> float:
    """The power of two s with s * max|coordinate| in [2^40, 2^41): builders compare
    surface areas in units scaled by s (kernels/bvh.h scaled_area). Unscaled, float32
    areas of scene-sized boxes overflow near 1e19 units and vanish near 1e-19; scaled,
    areas stay normal for extents from 2^41 down to ~2^-63, i.e. for anything larger than
    ~1e-31 of the largest coordinate, and costs (area x count, up to 2^30 primitives)
    stay below 2^113. A power of two scales every area by the same exact factor, so trees
    at ordinary scales are bit-identical to unscaled ones. NaN/Inf coordinates (allowed
    in vertices no face uses) are ignored; a finite unused vertex counts, so one more
    than ~1e31 times farther out than the geometry is large would underflow its areas."""
    if len(vertices) == 0:
        return 1.0
    big = max(abs(float(vertices.max())), abs(float(vertices.min())))
    if not math.isfinite(big):
        finite = np.abs(vertices[np.isfinite(vertices)])
        big = float(finite.max()) if finite.size else 0.0
    if not big > 0.0:
        return 1.0
    _, e = math.frexp(big)                    # big = f * 2^e, f in [0.5, 1)
    return math.ldexp(1.0, max(-125, min(125, AREA_TOP + 1 - e)))


def reduce_bounds(dev: Device, buf, n: int, timer: Timer):
    """Union of n boxes into a device buffer holding one Box."""
    kernel = dev.kernels("geometry.cl")["reduce_boxes"]
    while True:
        groups = max(1, (n + REDUCE_CHUNK - 1) // REDUCE_CHUNK)
        out = dev.empty(32 * groups)
        dev.run(kernel, groups, buf, n, REDUCE_CHUNK, out, timer=timer, stage="bounds")
        if groups == 1:
            return out
        buf, n = out, groups


def gather_boxes(dev: Device, geom: Geometry, prim_order, timer: Timer, stage: str):
    """Box[n] in prim_order order (RawTree.boxes_in_order)."""
    out = dev.empty(32 * geom.n)
    dev.run(dev.kernels("geometry.cl")["gather_boxes"], geom.n, geom.boxes, prim_order, geom.n,
            out, local=stream_local(dev), timer=timer, stage=stage)
    return out


def tri8_bytes(n: int) -> int:
    """Bytes of n triangles in the device layout (tri_blocks): 36 a triangle, whole
    blocks of 8."""
    return 288 * max(1, (n + 7) // 8)


def tri_blocks(tris: np.ndarray, scale: float = 1.0, flatten: bool = True) -> np.ndarray:
    """Leaf-ordered triangles (n, 3, 3) in the device layout both traversals read
    (kernels/bvh.h tri8_at): per block of 8 triangles 9 rows of 8 lanes, v0x v0y v0z
    v1x ... v2z (36 bytes a triangle; padding lanes 0), so a leaf is tested 8 triangles
    at a time with float8 operations; times `scale` (the tree's tri_scale). With
    flatten, zero-area triangles collapse to their first corner, as the device's own
    gathers do where it has doubles (kernels/degenerate.h traced_corners): then never
    hit; the caller passes the device's has_fp64, so that a loaded tree traces as a
    built one."""
    nb = (len(tris) + 7) // 8
    out = np.zeros((max(nb, 1) * 8, 3, 3), np.float32)
    out[:len(tris)] = tris
    if flatten:
        flat = np.flatnonzero(zero_area(out[:len(tris)]))
        out[flat, 1:] = out[flat, :1]
    if scale != 1.0:
        out *= np.float32(scale)
    return np.ascontiguousarray(out.reshape(-1, 8, 9).transpose(0, 2, 1))


TRI_SAFE = 40   # tri_scale leaves scenes whose coordinates are within 2^+-40 unscaled
TRI_TOP = 20    # ... and puts a larger scene's largest coordinate at most near 2^20


def tri_scale(lo, hi) -> float:
    """The power of two s the device triangles are stored in (s times mesh units; the
    rays are scaled alike in kernels/ray.h, exactly, so hits do not change): 1 for a
    scene whose largest coordinate magnitude M = f 2^e (of its root box lo, hi) is within
    2^+-TRI_SAFE. Unscaled, the watertight test's products (U ~ (s r)^2, T ~ (s r)^2 t,
    t in units of |direction|) overflow beyond ~1e19 units and vanish below ~1e-19, and
    every ray missed (with unit directions, t ~ r, from ~1e13). A larger scene gets s M
    near 2^top, top = min(TRI_TOP, (128 - e) // 2 - 4): as high as leaves T finite for
    unit directions (t ~ M: (s M)^2 M < 2^120), for the most headroom below it for small
    detail (s M ~ 1 lost a unit sphere beside a triangle 1e19 away; top 20 everywhere
    lost unit-direction rays beyond ~1e27). A smaller scene gets s M in [0.5, 1). A
    function of the root box alone, so a saved tree, and a refitted one (BVH.tri_scale
    follows refits), get their scale back from it."""
    big = max(float(np.max(np.abs(lo))), float(np.max(np.abs(hi))))
    if not (math.isfinite(big) and big > 0.0) or 2.0 ** -TRI_SAFE <= big <= 2.0 ** TRI_SAFE:
        return 1.0
    _, e = math.frexp(big)                    # big = f * 2^e, f in [0.5, 1)
    top = max(0, min(TRI_TOP, (128 - e) // 2 - 4)) if big > 1.0 else 0
    return math.ldexp(1.0, max(-126, min(126, top - e)))


def too_small_to_hit(mesh: Mesh, s: float) -> np.ndarray:
    """Faces that the float32 triangle test can never hit in units of s (tri_scale)
    although they have an edge: its determinant, the triangle's doubled area projected
    along the ray, is at most sqrt(3) |e1 x e2| <= 3 x the largest cross component (the
    ray's dominant component is at least 1/sqrt(3) of it), here below float32's smallest
    normal, which the test rejects (degenerate faces, never hit anyway, not counted). On
    the host, for one-leaf scenes and loads; builds and refits count them on the device
    (kernels/geometry.cl count_rows_lost: a float filter, then this rule in double)."""
    if mesh.n_faces == 0:
        return np.zeros(0, bool)
    t32 = mesh.triangles()
    tri = (t32 * np.float32(s)).astype(np.float64)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    tiny = 3.0 * np.abs(np.cross(e1, e2)).max(axis=1) < 2.0 ** -126
    few = np.flatnonzero(tiny)        # usually none: the checks below only for these
    if len(few):
        # an edge as given (one that vanishes in units of s was lost too), and not a
        # face the traversal never hits anyway (degenerate: stored as its first corner)
        t = t32[few]
        edge = (t[:, 1] != t[:, 0]).any(axis=1) | (t[:, 2] != t[:, 0]).any(axis=1)
        tiny[few] = edge & ~zero_area(t)
    return tiny


def lost_counter(dev: Device):
    """kernels/geometry.cl count_rows_lost's (count, first position) buffer, no face yet."""
    return dev.to_device(np.array([0, 0xFFFFFFFF], np.uint32))


def _count_lost(dev: Device, kernel: str, tri8, n: int, args: tuple, timer) -> tuple[int, int]:
    """One launch of a geometry.cl kernel that counts lost faces over tri8's blocks of 8
    (args between n and the counter), then the 8-byte read of (count, first)."""
    out = lost_counter(dev)
    dev.run(dev.kernels("geometry.cl")[kernel], (n + 7) // 8, tri8, n, *args, out,
            timer=timer, stage="finalize")
    count, first = dev.read(out, np.uint32, 2)
    return int(count), int(first)


def count_too_small(dev: Device, tri8, n: int, timer: Timer) -> tuple[int, int]:
    """(how many, the first's leaf position) of tri8's triangles too_small_to_hit finds
    in tri8's units: one launch and an 8-byte read (a refitted tree's triangles)."""
    return _count_lost(dev, "count_too_small", tri8, n, (), timer)


def mesh_tri_scale(mesh: Mesh) -> float:
    """tri_scale of the mesh's exact bounds (its faces' corners): the units a fresh
    build's root box gives."""
    if mesh.n_faces == 0:
        return 1.0
    corners = mesh.triangles().reshape(-1, 3)
    return tri_scale(corners.min(axis=0), corners.max(axis=0))


def warn_lost_faces(mesh: Mesh, s: float, stacklevel: int):
    """warn_too_small for the mesh's faces in units of s, counted on the host (loads)."""
    lost = np.flatnonzero(too_small_to_hit(mesh, s))
    warn_too_small(len(lost), lost[0] if len(lost) else -1, mesh.n_faces, s, stacklevel + 1)


def warn_too_small(count: int, first_face: int, n_faces: int, s: float, stacklevel: int = 3):
    """RuntimeWarning for `count` faces too small to be hit in units of s (first_face:
    the first of them), raised from bvh.build (by default) for its caller."""
    if count:
        units = ("in the mesh's units" if s == 1.0 else
                 f"in units of {s:g} (tri_scale, set by the largest coordinate so that far "
                 "hits do not overflow)")
        warnings.warn(f"mesh: {count} of {n_faces} faces are too small to be hit at this "
                      f"scene's size (first: face {first_face}): the float32 triangle test "
                      f"runs {units}, where their determinant underflows",
                      RuntimeWarning, stacklevel=stacklevel)


def scale_triangles(dev: Device, tri8, n: int, s: float, timer: Timer) -> tuple[int, int]:
    """tri8 (n triangles) times s (!= 1), in place; returns count_too_small's pair for
    the new units, counted in the same pass with each face's edges judged as given (an
    edge that vanished in the new units was lost too)."""
    return _count_lost(dev, "scale_triangles", tri8, n, (float(s),), timer)


def gather_triangles(dev: Device, geom: Geometry, prim_order, timer: Timer, boxes=None,
                     stage: str = "finalize"):
    """Leaf-ordered triangles in the device layout (tri_blocks), gathered on the device;
    with boxes (a Box[n] buffer), also the faces' boxes in prim_order order, in the same
    pass (kernels/geometry.cl gather_triangles), which also counts into geom.lost the
    faces the test cannot hit unscaled."""
    tri8 = dev.empty(tri8_bytes(geom.n))
    ks = dev.kernels("geometry.cl")
    geom.lost = lost_counter(dev)          # faces the test cannot hit at tri_scale 1
    dev.run(ks["gather_triangles"], (geom.n + 7) // 8, geom.vertices, geom.faces, prim_order,
            geom.n, tri8, boxes is not None, boxes, geom.lost, local=stream_local(dev),
            timer=timer, stage=stage)
    return tri8


# ---- Morton codes -----------------------------------------------------------------
MORTON_BITS = (30, 63)
# An axis whose centroid extent is below this fraction of the largest extent carries
# no information at 2^21 resolution: its bits go to the other axes.
MORTON_FLAT = 2.0 ** -21
FLT_MAX = float(np.finfo(np.float32).max)


def morton_axes(lo, hi, bits: int):
    """(rows, n_axes, max_q): per live axis a row 2^b / extent on that axis, b the bits
    it gets (bits split evenly; for two axes the first gets the smaller half). Python
    floats (float64) throughout: numpy on 3-element arrays cost ~10x more per build."""
    ext = [max(float(hi[a]) - float(lo[a]), 0.0) for a in range(3)]
    big = max(ext) if all(e == e for e in ext) else math.nan   # NaN: no live axis
    live = [a for a in range(3) if big > 0 and ext[a] > big * MORTON_FLAT]
    k = len(live)
    per = [bits // k + (1 if j >= k - bits % k else 0) for j in range(k)] if k else []
    rows = np.zeros((3, 4), np.float32)
    max_q = [0, 0, 0]
    for j, (a, b) in enumerate(zip(live, per)):
        # one float32 below 2^b (2^b - 2^(b-24)) so that the far end quantises to
        # 2^b - 1, not 2^b; at most FLT_MAX, not inf, where the extent is tiny (below
        # ~1e-29): finite codes there
        row = (2.0 ** b - 2.0 ** (b - 24)) / ext[a]
        rows[j, a] = min(row, FLT_MAX)
        max_q[j] = (1 << b) - 1
    return rows, k, max_q


def check_morton_bits(bits) -> int:
    if isinstance(bits, (bool, np.bool_)) or not isinstance(bits, (int, np.integer)) or \
            bits not in MORTON_BITS:
        raise ValueError(f"morton_bits: expected one of {MORTON_BITS}, got {bits!r}")
    return int(bits)


def morton_codes(dev: Device, geom: Geometry, bits: int, timer: Timer, stage: str = "morton"):
    """(codes, ids): Morton code of every centroid (uint for 30 bits, ulong for 63) and
    the identity permutation, ready for radix_sort(key_bits=bits). One 32-byte read of
    the centroid bounds picks the live axes."""
    bits = check_morton_bits(bits)
    n = geom.n
    cb = dev.read(geom.centroid_bounds, BOX_DTYPE, 1)[0]
    rows, k, max_q = morton_axes(cb["lo"], cb["hi"], bits)
    ks = dev.kernels("geometry.cl", MORTON_BITS=bits)
    codes = dev.empty((8 if bits > 32 else 4) * n)
    ids = dev.empty(4 * n)
    lo = np.array([cb["lo"][0], cb["lo"][1], cb["lo"][2], 0], np.float32)
    # a centroid extent past FLT_MAX (a scene from -3e38 to 3e38) makes c - lo inf and
    # the codes of the far half all max_q (LBVH's SAH 1.11x its tree of the same scene
    # scaled down): there the kernel works in half units, 0.5 c - 0.5 lo, times 2 row
    # (exact, and finite)
    with np.errstate(over="ignore"):
        wide = bool(np.isinf(cb["hi"][:3] - cb["lo"][:3]).any())
    unit = 0.5 if wide else 1.0
    if wide:
        lo = lo * np.float32(unit)
        rows = np.minimum(rows.astype(np.float64) / unit, FLT_MAX).astype(np.float32)
    # float4 arguments as numpy scalars of pyopencl's float4 type: its invoker packs those
    # directly (arrays took the slow path, ~60 us a launch)
    lo, r0, r1, r2 = (np.ascontiguousarray(v, np.float32).view(cltypes.float4)[0]
                      for v in (lo, rows[0], rows[1], rows[2]))
    lanes = 4 if bits > 32 else 8    # codes per work-item (kernels/geometry.cl MORTON_LANES)
    dev.run(ks["morton_codes"], -(-n // lanes), geom.centroids, n, unit, lo, r0, r1, r2, k,
            *[np.uint64(q) for q in max_q], codes, ids, timer=timer, stage=stage)
    return codes, ids
