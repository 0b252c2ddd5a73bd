"""Ray sets for tests and benchmarks: camera (coherent), random (incoherent), shadow."""
from __future__ import annotations

import numpy as np

from .mesh import Mesh


def bounds(mesh: Mesh):
    used = mesh.vertices[np.unique(mesh.faces)] if mesh.n_faces else np.zeros((1, 3), np.float32)
    return used.min(axis=0).astype(np.float64), used.max(axis=0).astype(np.float64)


def camera_rays(mesh: Mesh, width: int = 256, height: int = 256, fov_deg: float = 50.0,
                view=(0.6, 0.45, 1.0)):
    """Pinhole camera rays (origins, unit directions) looking at the scene's centre from
    direction `view`, framing its bounding sphere."""
    lo, hi = bounds(mesh)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * np.linalg.norm(hi - lo), 1e-30)
    fwd = -np.asarray(view, np.float64) / np.linalg.norm(view)
    dist = radius / np.tan(np.radians(fov_deg) / 2) * 1.1
    eye = centre - fwd * dist
    up = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.99 else np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    s = np.tan(np.radians(fov_deg) / 2)
    px = (np.arange(width) + 0.5) / width * 2 - 1
    py = 1 - (np.arange(height) + 0.5) / height * 2
    X, Y = np.meshgrid(px * s * width / height, py * s)
    d = fwd[None] + X.reshape(-1, 1) * right[None] + Y.reshape(-1, 1) * up[None]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(eye, d.shape)
    return np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32)


def random_rays(mesh: Mesh, n: int = 100_000, seed: int = 0):
    """Incoherent rays: origins uniform in the scene box (grown 10%; axes thinner than a
    tenth of the largest are widened to that), random directions."""
    rng = np.random.default_rng(seed)
    lo, hi = bounds(mesh)
    ext = np.maximum(hi - lo, 0.1 * (hi - lo).max())     # flat scenes: a box, not a sheet
    ext = np.maximum(ext, 1e-6 * max(1.0, np.abs(lo).max()))
    o = rng.uniform(lo - 0.05 * ext, hi + 0.05 * ext, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def shadow_rays(mesh: Mesh, hits_t, origins, directions, light=None):
    """Rays from the primary hit points towards a light above the scene: direction =
    light - point, so the segment is t in [eps, 1). Returns (origins, directions, tmin,
    tmax) for the rays whose primary ray hit."""
    lo, hi = bounds(mesh)
    if light is None:
        light = 0.5 * (lo + hi) + np.array([0.3, 1.5, 0.2]) * (hi - lo).max()
    hit = np.isfinite(hits_t)
    p = origins[hit].astype(np.float64) + hits_t[hit, None] * directions[hit]
    d = light[None] - p
    return p.astype(np.float32), d.astype(np.float32), 1e-4, 1.0


def inward_rays(mesh: Mesh, n: int = 100_000, seed: int = 0):
    """Incoherent rays that start outside the scene: origins on a sphere of twice the
    bounding radius, aimed at random points of the scene box. Unlike random_rays, no
    origin can fall (within float precision) on the surface."""
    rng = np.random.default_rng(seed)
    lo, hi = bounds(mesh)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * np.linalg.norm(hi - lo), 1e-30)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = centre + 2.0 * radius * u
    target = rng.uniform(lo, hi, (n, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)
