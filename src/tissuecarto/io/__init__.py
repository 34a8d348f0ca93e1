"""Reading and writing meshes, volumes and outputs, and the run folder of a movie."""

from .atomic import atomic_dir, atomic_path, atomic_write_bytes, atomic_write_text
from .mesh_files import read_mesh, write_mesh
from .runfolder import RUN_SCHEMA_VERSION, RunFolder, RunFolderError

__all__ = ["RUN_SCHEMA_VERSION", "RunFolder", "RunFolderError", "atomic_dir", "atomic_path",
           "atomic_write_bytes", "atomic_write_text", "read_mesh", "write_mesh"]
