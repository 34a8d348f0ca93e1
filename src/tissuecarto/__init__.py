"""tissuecarto: tissue cartography for time-lapse 3D microscopy."""

__version__ = "0.1.0"

from .errors import ConfigError, MeshFormatError, TissuecartoError, VolumeFormatError
from .io import read_mesh, write_mesh
from .mesh import Mesh

__all__ = [
    "__version__",
    "ConfigError",
    "Mesh",
    "MeshFormatError",
    "TissuecartoError",
    "VolumeFormatError",
    "read_mesh",
    "write_mesh",
]
