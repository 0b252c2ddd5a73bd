"""bvhcl: bounding volume hierarchies over triangle meshes, built and traversed by
OpenCL kernels (PoCL on CPUs, or any OpenCL 1.2 device)."""
from .builders import methods
from .bvh import BVH, InvalidBVH, build, load
from .cost import CostModel
from .device import Device, devices, get_device
from .finalize import NODE_DTYPE
from .mesh import Mesh
from .traverse import Hits

__all__ = ["BVH", "CostModel", "Device", "Hits", "InvalidBVH", "Mesh", "NODE_DTYPE", "build",
           "devices", "get_device", "load", "methods"]
__version__ = "0.1.0"
