"""`nodes` of a tree whose newest copy may be on the device.

A refit (full or partial, binary or wide) updates the boxes where traversal reads them,
in the tree's device node buffer, and only marks the host array stale; the first read of
`tree.nodes` copies the buffer back into it (icosphere(8): 28 MB, ~4 ms a frame that an
animation loop which only traces never pays). An array taken from `nodes` before a refit
is brought up to date by that read, not by the refit. Everything that drops or replaces
the device buffers reads `nodes` first, so no update is lost."""
from __future__ import annotations

import numpy as np
import pyopencl as cl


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

    def _nodes_updated_on_device(self):
        """The device node buffer now holds newer boxes than the host array."""
        self._nodes_stale = True
