"""bvhcl: bounding volume hierarchies over triangle meshes, built and traversed by
OpenCL kernels (PoCL on CPUs, or any OpenCL 1.2 device)."""
from .analysis import analyze
from .builders import methods
from .bvh import BVH, InvalidBVH, build, load
from .cost import CostModel
from .device import Device, devices, get_device
from .dynamic import DynamicBVH
from .finalize import NODE_DTYPE
from .mesh import Mesh
from .traverse import Hits
from .wide import WideBVH, wide_dtype

__all__ = ["analyze", "BVH", "CostModel", "Device", "DynamicBVH", "Hits", "InvalidBVH", "Mesh", "NODE_DTYPE", "build",
           "devices", "get_device", "load", "methods", "WideBVH", "wide_dtype"]
__version__ = "0.1.0"
