"""Procedural scenes for tests, benchmarks and the demo, and the bundled default scene."""
from __future__ import annotations

import pathlib

import numpy as np

from .mesh import Mesh

DATA_DIR = pathlib.Path(__file__).parent / "data"
DEFAULT_SCENE = DATA_DIR / "default_scene.ply"


def icosphere(subdivisions: int = 4, radius: float = 1.0) -> Mesh:
    """Closed sphere of 20 * 4**subdivisions triangles (icosphere(8): 1.31M)."""
    import trimesh
    return Mesh.from_trimesh(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius))


def random_soup(n: int, seed: int = 0, size: float = 0.05) -> Mesh:
    """n random triangles in the unit cube, each within `size` of its first corner."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (n, 1, 3))
    tri = a + rng.uniform(-size, size, (n, 3, 3)) * np.array([0, 1, 1])[:, None]
    return Mesh.from_triangles(tri)


def grid(nx: int = 32, ny: int = 32, z: float = 0.0) -> Mesh:
    """Flat (zero-thickness) square grid in the plane z, 2 * nx * ny triangles."""
    xs, ys = np.meshgrid(np.linspace(0, 1, nx + 1), np.linspace(0, 1, ny + 1), indexing="ij")
    v = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], axis=1)
    i = np.arange(nx)[:, None] * (ny + 1) + np.arange(ny)[None, :]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + ny + 1, i + 1], 1), np.stack([i + 1, i + ny + 1, i + ny + 2], 1)])
    return Mesh(v, f)


def identical(n: int = 1000) -> Mesh:
    """n copies of one triangle (identical centroids and boxes)."""
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5]], np.float32)
    return Mesh.from_triangles(np.broadcast_to(tri, (n, 3, 3)))


def offset(mesh: Mesh, by: float = 1e6) -> Mesh:
    """The mesh moved far from the origin (precision stress)."""
    return Mesh(mesh.vertices.astype(np.float64) + by, mesh.faces)


def default_scene() -> Mesh:
    """The bundled demo scene (made by make_default_scene, shipped as package data)."""
    return Mesh.load(DEFAULT_SCENE)


def make_default_scene() -> Mesh:
    """A small room with objects of mixed sizes: a floor and back wall, spheres, a box
    pile, a torus-like ring and a thin slab: ~20k triangles, closed and open parts."""
    import trimesh
    from trimesh import creation
    parts = [
        creation.box(extents=(8, 0.1, 8), transform=_t(0, -0.05, 0)),
        creation.box(extents=(8, 4, 0.1), transform=_t(0, 2, -4)),
        creation.icosphere(5, radius=1.0).apply_translation((-1.5, 1.0, 0)),
        creation.icosphere(3, radius=0.35).apply_translation((1.2, 0.35, 1.3)),
        creation.cylinder(radius=0.5, height=1.6, sections=96).apply_translation((1.5, 0.8, -1.0)),
        creation.annulus(r_min=0.4, r_max=0.6, height=0.2, sections=96).apply_translation((0, 1.5, 1.5)),
        creation.box(extents=(2.5, 0.02, 0.6), transform=_t(0.2, 2.0, -2.5)),
    ]
    for k in range(6):
        parts.append(creation.box(extents=(0.4, 0.4, 0.4), transform=_t(2.6 + 0.05 * k, 0.2 + 0.4 * k, 2.0)))
    tm = trimesh.util.concatenate(parts)
    return Mesh.from_trimesh(tm)


def _t(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m
