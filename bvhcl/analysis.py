"""Scene analysis before building (kernels/analysis.cl): one pass over the primitives on
the device, read back as a few numbers."""
from __future__ import annotations

import numpy as np

from .device import Timer, get_device
from .geometry import BOX_DTYPE, upload
from .mesh import as_mesh
from .prims import exclusive_scan

FLAT = 2.0 ** -21      # an axis this thin relative to the largest carries no split information


def analyze(mesh, device=None) -> dict:
    """prims, bounds and centroid bounds (lo, hi), per-axis extent, flat_axes (centroid
    extent <= FLAT x the largest), degenerate count (zero area or repeated index, as the
    traversal sees them: never hit), coincident (all centroids equal)."""
    mesh = as_mesh(mesh)
    n = mesh.n_faces
    if n == 0:
        return {"prims": 0, "bounds": None, "centroid_bounds": None, "extent": [0.0] * 3,
                "flat_axes": [0, 1, 2], "degenerate": 0, "coincident": True}
    dev = get_device(device)
    timer = Timer()
    geom = upload(dev, mesh, timer)
    box = dev.read(geom.bounds, BOX_DTYPE, 1)[0]
    cbox = dev.read(geom.centroid_bounds, BOX_DTYPE, 1)[0]
    flags = dev.empty(4 * n)
    dev.run(dev.kernels("analysis.cl")["degenerate_flags"], n, geom.vertices, geom.faces, n, flags,
            timer=timer, stage="analysis")
    degenerate = exclusive_scan(dev, flags, n, timer=timer, stage="analysis")
    cext = (cbox["hi"][:3] - cbox["lo"][:3]).astype(np.float64)
    largest = cext.max()
    return {
        "prims": n,
        "bounds": (box["lo"][:3].tolist(), box["hi"][:3].tolist()),
        "centroid_bounds": (cbox["lo"][:3].tolist(), cbox["hi"][:3].tolist()),
        "extent": (box["hi"][:3] - box["lo"][:3]).astype(float).tolist(),
        "flat_axes": [a for a in range(3) if cext[a] <= FLAT * largest],
        "degenerate": int(degenerate),
        "coincident": bool(largest == 0),
    }
