"""odgpu: metric monocular depth for orchards and vineyards, on any Vulkan GPU.

The engine is odgpu's Rust crate (the same code as the ``odgpu`` command line), called with
NumPy arrays:

    import cv2, odgpu
    model = odgpu.Model("depth_anything_v2_metric.safetensors")
    frame = cv2.imread("frame.png")                      # BGR, uint8
    depth = model.infer(frame[..., ::-1], focal=721.5)   # HxW float32, metres

Errors of the engine raise ``odgpu.OdgpuError`` with the CLI's message; bad arguments raise
``ValueError`` or ``TypeError``. GPU work runs with the GIL released.
"""

from ._odgpu import (
    Model,
    OdgpuError,
    __version__,
    adapters,
    metrics,
    project,
    read_depth,
    read_image,
    stereo,
)

__all__ = [
    "Model",
    "OdgpuError",
    "__version__",
    "adapters",
    "metrics",
    "project",
    "read_depth",
    "read_image",
    "stereo",
]
