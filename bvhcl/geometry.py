"""Per-primitive bounds and centroids on the device (kernels/geometry.cl)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .device import Device, Timer
from .mesh import Mesh

BOX_DTYPE = np.dtype([("lo", "<f4", 4), ("hi", "<f4", 4)])
REDUCE_CHUNK = 1024


@dataclass
class Geometry:
    """What builders see: n primitives' boxes (Box[n]) and centroids (float4[n]),
    plus the uploaded mesh for finalize and traversal."""
    dev: Device
    n: int
    vertices: object
    faces: object
    boxes: object
    centroids: object


def upload(dev: Device, mesh: Mesh, timer: Timer) -> Geometry:
    n = mesh.n_faces
    vbuf = dev.to_device(mesh.vertices)
    fbuf = dev.to_device(mesh.faces)
    boxes = dev.empty(32 * n)
    centroids = dev.empty(16 * n)
    ks = dev.kernels("geometry.cl")
    dev.run(ks["prim_bounds"], n, vbuf, fbuf, n, boxes, centroids, timer=timer, stage="bounds")
    return Geometry(dev, n, vbuf, fbuf, boxes, centroids)


def reduce_bounds(dev: Device, buf, n: int, timer: Timer, points: bool = False):
    """Union of n boxes (or of n float4 points) into a device buffer holding one Box."""
    ks = dev.kernels("geometry.cl")
    kernel = ks["reduce_points" if points else "reduce_boxes"]
    while True:
        groups = max(1, (n + REDUCE_CHUNK - 1) // REDUCE_CHUNK)
        out = dev.empty(32 * groups)
        dev.run(kernel, groups, buf, n, REDUCE_CHUNK, out, timer=timer, stage="bounds")
        if groups == 1:
            return out
        buf, n, kernel = out, groups, ks["reduce_boxes"]


def gather_triangles(dev: Device, geom: Geometry, prim_order, timer: Timer):
    """Leaf-ordered triangles (three float4 per face), the layout traversal reads."""
    tris = dev.empty(48 * geom.n)
    ks = dev.kernels("geometry.cl")
    dev.run(ks["gather_triangles"], geom.n, geom.vertices, geom.faces, prim_order, geom.n, tris,
            timer=timer, stage="finalize")
    return tris
