"""Animated test scenes for refit and the dynamic policies: a waving cloth (small
deformation), a twisting mesh (large, growing deformation) and an explosion (parts
flying apart). Each is an Animation whose frames are made on demand: frame(k) returns
the (V, 3) float32 vertex array of frame k; the faces never change."""
from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import scenes
from .cost import integer_in, real_number
from .mesh import Mesh

FRAMES = 60
LIMIT = 1 << 20     # frames, grid size, fragments: far beyond any test scene
_MESH_DIR = pathlib.Path(os.environ.get(
    "BVHCL_MESHES", pathlib.Path(__file__).resolve().parents[2] / "shared" / "meshes"))


@dataclass
class Animation:
    name: str
    mesh: Mesh                      # the rest pose: faces for every frame, frame 0's positions
    n_frames: int
    _frame: Callable[[int], np.ndarray]

    def frame(self, k: int) -> np.ndarray:
        """Vertex positions of frame k (an integer, 0 <= k < n_frames), float32 (V, 3)."""
        k = integer_in("frame", k, 0, self.n_frames - 1)
        return np.ascontiguousarray(self._frame(k), np.float32)

    def mesh_at(self, k: int) -> Mesh:
        return Mesh(self.frame(k), self.mesh.faces)

    def __len__(self):
        return self.n_frames

    def __iter__(self):
        return (self.frame(k) for k in range(self.n_frames))


def cloth(n: int = 128, frames: int = FRAMES, amplitude: float = 0.04) -> Animation:
    """An n x n grid (2 n^2 triangles, the unit square) waving in z: a travelling wave
    whose height grows away from the pinned edge y = 0. Small deformation: boxes grow
    a little, the tree's quality stays close to a fresh build's."""
    n, frames = integer_in("n", n, 1, 4096), integer_in("frames", frames, 1, LIMIT)
    amplitude = _finite("amplitude", amplitude)
    mesh = scenes.grid(n, n)
    rest = mesh.vertices.astype(np.float64)
    x, y = rest[:, 0], rest[:, 1]

    def frame(k):
        phase = 2 * np.pi * k / frames
        v = rest.copy()
        v[:, 2] = amplitude * y * np.sin(2 * np.pi * 1.5 * x - phase) * np.cos(np.pi * y - 0.5 * phase)
        v[:, 1] = y - 0.3 * amplitude * y * np.sin(phase + 2 * np.pi * x)
        return v
    return Animation("cloth", Mesh(frame(0), mesh.faces), frames, frame)


def twist_mesh() -> Mesh:
    """The Stanford bunny from the shared meshes when present, else an icosphere(5)."""
    path = _MESH_DIR / "stanford_bunny.ply"
    if path.is_file():
        return Mesh.load(path)
    return scenes.icosphere(5)


def twist(mesh: Mesh | None = None, frames: int = FRAMES, max_degrees: float = 180.0) -> Animation:
    """The mesh twisted about its vertical (y) axis through its box centre: a vertex at
    height h (0 at the bottom, 1 at the top) turns by h * angle, the angle growing
    linearly from 0 at frame 0 to max_degrees at the last frame."""
    mesh = twist_mesh() if mesh is None else mesh
    frames = integer_in("frames", frames, 1, LIMIT)
    max_degrees = _finite("max_degrees", max_degrees)
    if mesh.n_faces == 0:
        raise ValueError("mesh: twist needs a mesh with faces, got an empty one")
    rest = mesh.vertices.astype(np.float64)
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    cx, cz = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2])
    h = (rest[:, 1] - lo[1]) / max(hi[1] - lo[1], 1e-30)

    def frame(k):
        a = np.radians(max_degrees) * (k / max(frames - 1, 1)) * h
        c, s = np.cos(a), np.sin(a)
        x, z = rest[:, 0] - cx, rest[:, 2] - cz
        v = rest.copy()
        v[:, 0] = cx + c * x - s * z
        v[:, 2] = cz + s * x + c * z
        return v
    return Animation("twist", mesh, frames, frame)


def explosion(frames: int = FRAMES, subdivisions: int = 6, fragments: int = 256,
              seed: int = 0, spread: float = 3.0) -> Animation:
    """A sphere shell (icosphere(subdivisions)) shattered into `fragments` pieces
    (faces grouped by nearest of random seed points) around a solid core that stays
    put. Each piece flies outwards along its seed's direction at its own speed (up to
    `spread` radii by the last frame) and tumbles about its own random axis."""
    frames = integer_in("frames", frames, 1, LIMIT)
    subdivisions = integer_in("subdivisions", subdivisions, 0, 8)
    fragments = integer_in("fragments", fragments, 1, LIMIT)
    spread = _finite("spread", spread)
    rng = np.random.default_rng(seed)
    shell = scenes.icosphere(subdivisions).triangles().astype(np.float64)
    core = scenes.icosphere(3, radius=0.5).triangles().astype(np.float64)
    seeds = rng.normal(size=(fragments, 3))
    seeds /= np.linalg.norm(seeds, axis=1, keepdims=True)
    cent = shell.mean(axis=1)
    piece = np.argmax(cent @ seeds.T, axis=1)               # nearest seed on the sphere
    tri = np.concatenate([shell, core])                     # unshared corners: pieces separate
    rest = tri.reshape(-1, 3)
    F = len(tri)
    faces = np.arange(3 * F, dtype=np.uint32).reshape(F, 3)
    vpiece = np.repeat(np.concatenate([piece, np.full(len(core), -1)]), 3)
    moving = vpiece >= 0
    vp = vpiece[moving]
    centres = np.zeros((fragments, 3))
    np.add.at(centres, piece, cent)
    centres /= np.maximum(np.bincount(piece, minlength=fragments), 1)[:, None]
    speed = spread * rng.uniform(0.4, 1.0, fragments)
    axes = rng.normal(size=(fragments, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    spin = rng.uniform(-2 * np.pi, 2 * np.pi, fragments)    # radians over the animation

    def frame(k):
        t = k / max(frames - 1, 1)
        a, th = axes[vp], (spin * t)[vp][:, None]
        p = rest[moving] - centres[vp]
        c, s = np.cos(th), np.sin(th)                        # Rodrigues, per vertex
        p = p * c + np.cross(a, p) * s + a * (np.einsum("ij,ij->i", a, p)[:, None] * (1 - c))
        v = rest.copy()
        v[moving] = p + centres[vp] + (seeds * speed[:, None])[vp] * t
        return v
    return Animation("explosion", Mesh(rest, faces), frames, frame)


def _finite(name: str, v) -> float:
    v = real_number(name, v)
    if not np.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v!r}")
    return v


ANIMATIONS = {"cloth": cloth, "twist": twist, "explosion": explosion}


def all_animations(frames: int = FRAMES) -> list[Animation]:
    return [make(frames=frames) for make in ANIMATIONS.values()]
