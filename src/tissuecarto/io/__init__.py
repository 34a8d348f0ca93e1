"""Reading and writing meshes, volumes and outputs."""

from .atomic import atomic_path, atomic_write_bytes, atomic_write_text
from .mesh_files import read_mesh, write_mesh

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "read_mesh", "write_mesh"]
