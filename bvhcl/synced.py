"""`nodes` of a tree whose newest copy may be on the device.

A build leaves the nodes where finalize wrote them, and a refit (full or partial, binary
or wide) updates the boxes where traversal reads them, in the tree's device node buffer;
both only mark the host array stale, and the first read of `tree.nodes` copies the
buffer back into it (icosphere(8): 28 MB, 4-7 ms that a build-and-trace, or an animation
loop which only traces, never pays). An array taken from `nodes` before a refit
is brought up to date by that read, not by the refit. Everything that drops or replaces
the device buffers reads `nodes` first, so no update is lost (but for a tree about to be
discarded: BVH._release_device_buffers(keep_nodes=False))."""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from .device import PendingTimings, get_device
from .geometry import count_too_small, tri_blocks, warn_lost_faces, warn_too_small


class DeviceSyncedNodes:
    """Mixin for BVH and WideBVH (which keep `_device` and `_buffers`, nodes first)."""

    @property
    def nodes(self) -> np.ndarray:
        if self._nodes_stale:
            host = self._nodes
            if not (host.flags.writeable and host.flags.c_contiguous):
                host = np.empty(host.shape, host.dtype)
            cl.enqueue_copy(self._device.queue, host, self._buffers[0])
            self._nodes, self._nodes_stale = host, False
        return self._nodes

    @nodes.setter
    def nodes(self, value):
        self._nodes, self._nodes_stale = value, False

    @property
    def timings(self) -> dict:
        """Per-stage device seconds of the build (compile excluded), read from its
        profiling events on first access (device.PendingTimings)."""
        if isinstance(self._timings, PendingTimings):
            self._timings = self._timings.resolve()
        return self._timings

    @timings.setter
    def timings(self, value):
        self._timings = value if isinstance(value, PendingTimings) else dict(value or {})

    @property
    def n_nodes(self) -> int:
        """len(nodes), without reading them back."""
        return len(self._nodes)

    def _root_node(self) -> np.ndarray:
        """nodes[:1] without reading the others back."""
        if not self._nodes_stale:
            return self._nodes[:1]
        root = np.empty(1, self._nodes.dtype)
        cl.enqueue_copy(self._device.queue, root, self._buffers[0])
        return root

    def _device_buffers(self, device=None):
        """(device, (nodes, triangle blocks, prim_ids) buffers) on `device` (default: the
        tree's, else bvhcl's default), uploaded from the host arrays where missing or on
        another device, in the tree's triangle units."""
        dev = get_device(device) if device is not None else (self._device or get_device())
        if self._buffers is None or dev is not self._device:
            self._buffers = (dev.to_device(self.nodes),
                             dev.to_device(tri_blocks(self._leaf_triangles(), self.tri_scale,
                                                        dev.has_fp64)),
                             dev.to_device(self.prim_ids))
            self._device = dev
        self._follow_tri_scale(dev)
        return dev, self._buffers

    def _leaf_triangles(self) -> np.ndarray:
        """The mesh's triangles in leaf order, (n, 3, 3) float32: what the device's
        triangle blocks hold (geometry.tri_blocks)."""
        if len(self.prim_ids) == 0:
            return np.zeros((0, 3, 3), np.float32)
        return self.mesh.vertices[self.mesh.faces[self.prim_ids]]

    def _nodes_updated_on_device(self):
        """The device node buffer now holds newer boxes than the host array (and maybe a
        root box that asks for other triangle units)."""
        self._nodes_stale = True
        self._units_checked = False

    def _follow_tri_scale(self, dev):
        """After a refit: if the new root box asks for other triangle units
        (geometry.tri_scale; a refit writes the triangles in the old ones), the device
        triangles are rebuilt in the new units from the mesh, so a refitted tree traces as
        a fresh or a reloaded one does. Rare (a scene crossing 2^+-40 units) and on the
        host, where the float32 positions give them exactly. Faces too small to be hit in
        the tree's units after the refit are reported (RuntimeWarning), as build does."""
        if getattr(self, "_units_checked", True):
            return
        self._units_checked = True
        scale = self._root_tri_scale(self._root_node())
        if scale == self.tri_scale:
            # faces the refit shrank below what the test can hit; only in scaled units,
            # where detail beside a far triangle is at stake: the pass costs ~2.7 ms on
            # icosphere(8), a fifth of its refit (builds count unscaled ones for free)
            if scale != 1.0:
                count, first = count_too_small(dev, self._buffers[1], len(self.prim_ids), None)
                warn_too_small(count, int(self.prim_ids[first]) if count else -1,
                               len(self.prim_ids), scale, stacklevel=6)
            return
        warn_lost_faces(self.mesh, scale, stacklevel=5)
        nodes_buf, _, prims_buf = self._buffers
        tris = dev.to_device(tri_blocks(self._leaf_triangles(), scale, dev.has_fp64))
        self._buffers = (nodes_buf, tris, prims_buf)
        self.tri_scale = scale
        st = getattr(self, "_refit_state", None)
        if st is not None:
            st.tris_buf = tris                 # the refit writes into this one now
