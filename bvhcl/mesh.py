"""Triangle mesh input: normalisation to float32 vertices and uint32 faces, validation."""
from __future__ import annotations

import os
import pathlib
import warnings

import numpy as np


def as_path(path, what: str = "path") -> pathlib.Path:
    """str, bytes or os.PathLike as a Path; ValueError naming `what` for anything else
    and for an empty path (which Path would take for the current directory)."""
    try:
        name = os.fsdecode(path)
    except TypeError:
        raise ValueError(f"{what}: expected a file path, got {type(path).__name__}") from None
    if not name:
        raise ValueError(f"{what}: empty")
    return pathlib.Path(name)


class Mesh:
    """A triangle mesh: ``vertices`` (V, 3) float32, ``faces`` (F, 3) uint32.

    Accepts float32/float64 (or integer) vertices and integer faces; raises ValueError
    for wrong shapes or dtypes, out-of-range or negative indices, and NaN/Inf in a vertex
    that a face uses. Degenerate faces (zero area, repeated indices) are kept."""

    def __init__(self, vertices, faces):
        self.vertices, self.faces = _validate(vertices, faces)

    @classmethod
    def from_triangles(cls, triangles) -> "Mesh":
        """From an (n, 3, 3) array of triangle corner positions."""
        tri = np.asarray(triangles)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3):
            raise ValueError(f"triangles: expected shape (n, 3, 3), got {tri.shape}")
        n = tri.shape[0]
        return cls(tri.reshape(-1, 3), np.arange(3 * n, dtype=np.uint32).reshape(n, 3))

    @classmethod
    def from_trimesh(cls, tm) -> "Mesh":
        return cls(np.asarray(tm.vertices), np.asarray(tm.faces))

    @classmethod
    def load(cls, path) -> "Mesh":
        """Anything trimesh loads; scenes are flattened into one mesh (transforms applied).
        Files cut short or malformed in ways trimesh reads without an error (bvhcl.mesh_file:
        OBJ faces with index 0 or under 3 corners, ASCII PLY and STL cut short) raise
        ValueError naming the line or the count; OBJ statements trimesh would skip
        (indented, or a tab after the keyword) are rewritten for it."""
        import trimesh
        from . import mesh_file
        path = as_path(path, "mesh file")
        if not path.is_file():
            what = "is a directory, not a mesh file" if path.is_dir() else "does not exist"
            raise ValueError(f"mesh file {str(path)!r} {what}")
        # the path, or an OBJ's text rewritten where trimesh would skip statements
        src = mesh_file.source(path)
        try:
            if isinstance(src, str):
                tm = trimesh.load(src, force="mesh", process=False)
            else:
                tm = trimesh.load(src, file_type="obj", force="mesh", process=False,
                                  resolver=trimesh.resolvers.FilePathResolver(str(path)))
        except Exception as e:  # trimesh raises many types for broken files
            # trimesh tries formats in turn (an STL as binary, then as text, which wants
            # an optional module): the last failure that is not a missing module, and
            # the first where that differs (a cut binary STL's header length)
            chain = []
            while isinstance(e, Exception):
                if not isinstance(e, ImportError):
                    chain.append(e)
                e = e.__context__
            last, first = (chain[0], chain[-1]) if chain else (None, None)
            why = f"{type(last).__name__}: {last}" if last else "unknown error"
            if first is not last:
                why += f"; first tried: {type(first).__name__}: {first}"
            raise ValueError(f"mesh file {str(path)!r} could not be read ({why})") from None
        n_vertices, n_faces = (0 if getattr(tm, k, None) is None else len(getattr(tm, k))
                               for k in ("vertices", "faces"))
        mesh_file.check_after(path, n_faces)
        if n_faces == 0:
            size = path.stat().st_size
            if size:
                # garbage read as OBJ, an STL cut short after its header: an empty mesh,
                # which bvhcl builds and traces, but most likely not what was meant
                warnings.warn(f"mesh file {str(path)!r}: no triangles read from {size} bytes",
                              UserWarning, stacklevel=2)
            if n_vertices == 0:
                return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
        return cls.from_trimesh(tm)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float32 corner positions."""
        return self.vertices[self.faces]

    def degenerate_mask(self) -> np.ndarray:
        """Faces that can never be hit: repeated indices or zero area in float32. The
        edges' cross product is taken in float64 from each corner in turn, and a face is
        degenerate only when all three vanish: edges from one corner can round away a
        coordinate far smaller than the others' ((0,1,1), (0,0,0), (0,0,1.4e-24) has
        area 6.8e-25, and the watertight test hits it at (0,0,0), but from (0,1,1) both
        edges round to (0,-1,-1))."""
        f = self.faces
        repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
        return repeated | zero_area(self.triangles())

    def __repr__(self):
        return f"<bvhcl.Mesh {len(self.vertices)} vertices, {len(self.faces)} faces>"


ZERO_AREA_CHUNK = 1 << 16


def zero_area(tris: np.ndarray) -> np.ndarray:
    """Triangles (n, 3, 3) whose edges' cross product, in float64, is exactly zero from
    each corner in turn (Mesh.degenerate_mask; kernels/degenerate.h zero_area is the same
    test on the device)."""
    zero = np.ones(len(tris), bool)
    for s in range(0, len(tris), ZERO_AREA_CHUNK):     # small temporaries, reused
        part = zero[s:s + ZERO_AREA_CHUNK]
        tri = np.asarray(tris[s:s + ZERO_AREA_CHUNK], np.float64)
        for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):   # later corners: where still 0
            rest = np.flatnonzero(part)
            t = tri[rest]
            part[rest] = ~np.any(np.cross(t[:, b] - t[:, a], t[:, c] - t[:, a]) != 0, axis=1)
    return zero


def as_mesh(obj, faces=None) -> Mesh:
    """Mesh from a Mesh, (vertices, faces) or [vertices, faces] (see _vertices_faces_pair),
    an (n,3,3) array, a trimesh.Trimesh or a path."""
    if faces is not None:
        return Mesh(obj, faces)
    if isinstance(obj, Mesh):
        return obj
    if isinstance(obj, (str, bytes, os.PathLike)):
        return Mesh.load(obj)
    if isinstance(obj, tuple) and len(obj) == 2:
        return Mesh(*obj)
    if hasattr(obj, "vertices") and hasattr(obj, "faces"):
        return Mesh.from_trimesh(obj)
    if isinstance(obj, list) and len(obj) == 2:
        pair = _vertices_faces_pair(obj)
        if pair is not None:
            return Mesh(*pair)
    try:
        arr = np.asarray(obj)
    except ValueError:                      # ragged: a [vertices, faces] list?
        if isinstance(obj, list) and len(obj) == 2:
            return Mesh(*obj)
        raise ValueError("mesh: a ragged nested list is neither an (n, 3, 3) triangle array "
                         "nor [vertices, faces]") from None
    if arr.ndim == 3:
        return Mesh.from_triangles(arr)
    raise ValueError("mesh: expected a Mesh, (vertices, faces), an (n, 3, 3) triangle array, "
                     f"a trimesh.Trimesh or a file path; got {type(obj).__name__}")


def _vertices_faces_pair(obj: list):
    """A two-item list read as [vertices, faces] when it can only be that: two (k, 3)
    arrays, unless both are (3, 3), which is also two triangles; then float vertices
    with faces given as an integer numpy array are the pair, anything else the two
    triangles (an (n, 3, 3) nested list, integer corners included). None: not a pair
    (the caller goes on)."""
    try:
        a, b = np.asarray(obj[0]), np.asarray(obj[1])
    except ValueError:
        return None
    if not (a.ndim == 2 and b.ndim == 2 and a.shape[1] == 3 and b.shape[1] == 3):
        return None
    if a.shape != (3, 3) or b.shape != (3, 3):
        return a, b
    if (isinstance(obj[1], np.ndarray) and np.issubdtype(b.dtype, np.integer)
            and np.issubdtype(a.dtype, np.floating)):
        return a, b
    return None


def _check_indices(f: np.ndarray, n_vertices: int):
    """ValueError naming the first face with an index < 0 or >= n_vertices."""
    if f.min() < 0:
        bad = np.flatnonzero((f < 0).any(axis=1))
        raise ValueError(f"faces: {len(bad)} faces have negative indices; first is face "
                         f"{bad[0]} {f[bad[0]].tolist()}")
    if f.max() >= n_vertices:
        bad = np.flatnonzero((f >= n_vertices).any(axis=1))
        raise ValueError(f"faces: {len(bad)} faces index past the {n_vertices} vertices; "
                         f"first is face {bad[0]} {f[bad[0]].tolist()}")


def is_real_dtype(dtype) -> bool:
    """Floats or integers: not bools, complex numbers, strings, objects, nor timedelta /
    datetime (which numpy's type tree puts under the integers)."""
    return np.dtype(dtype).kind in "fiu"


def as_array(name: str, x, problem: str = "not a numeric array") -> np.ndarray:
    """np.asarray(x); what numpy cannot make an array of (ragged nested lists and the
    like) is a ValueError naming `name` and the problem."""
    try:
        return np.asarray(x)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{name}: {problem} ({e})") from None


def _validate(vertices, faces):
    v = as_array("vertices", vertices, "a ragged nested list, not an array of shape (V, 3)")
    f = as_array("faces", faces, "a ragged nested list, not an array of shape (F, 3)")
    if not is_real_dtype(v.dtype):
        raise ValueError(f"vertices: expected a float array, got dtype {v.dtype}")
    # empty: [], (0,) or (0, k); (3, 0) is three vertices without coordinates
    if v.ndim != 2 or v.shape[1] != 3:
        if not (v.size == 0 and v.ndim <= 2 and len(v) == 0):
            raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
        v = v.reshape(0, 3)
    if f.size == 0 and f.ndim <= 2 and len(f) == 0:
        f = f.reshape(0, 3).astype(np.int64)
    if f.dtype.kind not in "iu":
        if f.dtype.kind == "f" and np.all(np.isfinite(f)) and np.all(f == np.round(f)):
            if f.ndim == 2 and f.shape[1:] == (3,) and len(f):
                _check_indices(f, len(v))        # before the cast: 1e20 would wrap around
            f = f.astype(np.int64)
        else:
            raise ValueError(f"faces: expected an integer array, got dtype {f.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {f.shape}")
    if len(f):
        _check_indices(f, len(v))
    with np.errstate(over="ignore"):
        v32 = v.astype(np.float32)      # overflow to inf is reported below
    if len(f):
        finite_v = np.isfinite(v32).all(axis=1)
        if not finite_v.all():
            bad = np.flatnonzero(~finite_v[f].all(axis=1))
            if len(bad):
                what = "overflows float32 or is NaN/Inf" if np.isfinite(v).all() else "is NaN or Inf"
                raise ValueError(f"vertices: {len(bad)} faces use a vertex that {what}; first is "
                                 f"face {bad[0]} {f[bad[0]].tolist()}")
    return frozen(np.ascontiguousarray(v32)), frozen(np.ascontiguousarray(f.astype(np.uint32)))


def frozen(a: np.ndarray) -> np.ndarray:
    """`a` (the mesh's own copy) made read-only: a tree is built for these positions,
    so changing them in place would leave its boxes and triangles stale (refit()
    takes the new positions instead)."""
    a.flags.writeable = False
    return a
