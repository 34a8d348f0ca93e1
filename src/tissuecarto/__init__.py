"""tissuecarto: tissue cartography for time-lapse 3D microscopy."""

__version__ = "0.1.0"

from .config import MovieConfig, load_config
from .errors import ConfigError, MeshFormatError, TissuecartoError, VolumeFormatError
from .io import read_mesh, write_mesh
from .io.outputs import write_projection
from .io.volumes import Volume, normalize_quantiles, read_volume, subsample
from .mesh import Mesh
from .movie import MovieRun, run_movie
from .moebius import moebius_step, wrap_moebius, wrap_via_cylinder, wrap_via_disk, wrap_via_sphere
from .parametrize import (ParametrizationWarning, map_to_annulus, map_to_disk, map_to_sphere,
                          stereographic_to_plane, stereographic_to_sphere)
from .projection import (FlippedUVWarning, Projection, image_to_vertex_field, project,
                         rasterize_uv, vertex_field_to_image)
from .registration import (RegistrationError, RegistrationWarning, align_by_inertia, icp,
                           procrustes, register)
from .remesh import (insert_vertices, isotropic_remesh, make_delaunay, split_edges, subdivide,
                     subdivide_adaptive)
from .segmentation import (Segmentation, SegmentationError, TopologyWarning,
                           mesh_from_segmentation, movie_frames, movie_limits, normalize_movie,
                           segment_frame, segment_movie)
from .smoothing import smooth_laplacian, smooth_taubin, smooth_vertex_field
from .synthetic import SyntheticMovie, correspondence_error, synthetic_movie, uv_drift
from .uv import (cylindrical_uv, flipped_triangles, make_uv, planar_uv, repair_uv,
                 spherical_uv, uv_islands, uv_mask)
from .wrapping import (FlippedNormalsWarning, cover, fit_surface, flipped_faces, shrinkwrap,
                       shrinkwrap_step, smooth_on_surface, untangle)

__all__ = [
    "__version__",
    "MovieConfig",
    "MovieRun",
    "SyntheticMovie",
    "correspondence_error",
    "load_config",
    "run_movie",
    "synthetic_movie",
    "uv_drift",
    "ParametrizationWarning",
    "map_to_annulus",
    "map_to_disk",
    "map_to_sphere",
    "moebius_step",
    "stereographic_to_plane",
    "stereographic_to_sphere",
    "wrap_moebius",
    "wrap_via_cylinder",
    "wrap_via_disk",
    "wrap_via_sphere",
    "Segmentation",
    "SegmentationError",
    "TopologyWarning",
    "mesh_from_segmentation",
    "movie_frames",
    "movie_limits",
    "normalize_movie",
    "segment_frame",
    "segment_movie",
    "ConfigError",
    "Mesh",
    "MeshFormatError",
    "TissuecartoError",
    "VolumeFormatError",
    "read_mesh",
    "write_mesh",
    "cylindrical_uv",
    "flipped_triangles",
    "make_uv",
    "planar_uv",
    "repair_uv",
    "spherical_uv",
    "uv_islands",
    "uv_mask",
    "RegistrationError",
    "RegistrationWarning",
    "align_by_inertia",
    "icp",
    "procrustes",
    "register",
    "FlippedUVWarning",
    "Projection",
    "Volume",
    "image_to_vertex_field",
    "normalize_quantiles",
    "project",
    "rasterize_uv",
    "read_volume",
    "subsample",
    "vertex_field_to_image",
    "write_projection",
    "insert_vertices",
    "isotropic_remesh",
    "make_delaunay",
    "split_edges",
    "subdivide",
    "subdivide_adaptive",
    "smooth_laplacian",
    "smooth_taubin",
    "smooth_vertex_field",
    "FlippedNormalsWarning",
    "cover",
    "fit_surface",
    "flipped_faces",
    "shrinkwrap",
    "shrinkwrap_step",
    "smooth_on_surface",
    "untangle",
]
