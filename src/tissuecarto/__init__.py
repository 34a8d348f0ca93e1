"""tissuecarto: tissue cartography for time-lapse 3D microscopy."""

__version__ = "0.1.0"

from .config import MovieConfig, load_config
from .errors import ConfigError, MeshFormatError, TissuecartoError, VolumeFormatError
from .io import read_mesh, write_mesh
from .io.outputs import write_projection
from .io.volumes import Volume, normalize_quantiles, read_volume, subsample
from .mesh import Mesh
from .metrics import Fidelity, area_distortion, fidelity, triangle_min_angles
from .moebius import moebius_step, wrap_moebius, wrap_via_cylinder, wrap_via_disk, wrap_via_sphere
from .movie import MovieRun, run_movie
from .parametrize import (
    ParametrizationWarning,
    map_to_annulus,
    map_to_disk,
    map_to_sphere,
    stereographic_to_plane,
    stereographic_to_sphere,
)
from .projection import (
    FlippedUVWarning,
    Projection,
    image_to_vertex_field,
    project,
    rasterize_uv,
    vertex_field_to_image,
)
from .propagation import METHODS, PropagationResult, propagate
from .registration import (
    RegistrationError,
    RegistrationWarning,
    align_by_inertia,
    icp,
    procrustes,
    register,
)
from .remesh import (
    insert_vertices,
    isotropic_remesh,
    make_delaunay,
    split_edges,
    subdivide,
    subdivide_adaptive,
)
from .segmentation import (
    Segmentation,
    SegmentationError,
    TopologyWarning,
    mesh_from_segmentation,
    movie_frames,
    movie_limits,
    normalize_movie,
    segment_frame,
    segment_movie,
)
from .smoothing import smooth_laplacian, smooth_taubin, smooth_vertex_field
from .synthetic import SyntheticMovie, correspondence_error, synthetic_movie, uv_drift
from .uv import (
    cylindrical_uv,
    flipped_triangles,
    make_uv,
    planar_uv,
    repair_uv,
    spherical_uv,
    uv_islands,
    uv_mask,
)
from .wrapping import (
    FlippedNormalsWarning,
    cover,
    fit_surface,
    flipped_faces,
    shrinkwrap,
    shrinkwrap_step,
    smooth_on_surface,
    untangle,
)

__all__ = [
    "METHODS",
    "ConfigError",
    "Fidelity",
    "FlippedNormalsWarning",
    "FlippedUVWarning",
    "Mesh",
    "MeshFormatError",
    "MovieConfig",
    "MovieRun",
    "ParametrizationWarning",
    "Projection",
    "PropagationResult",
    "RegistrationError",
    "RegistrationWarning",
    "Segmentation",
    "SegmentationError",
    "SyntheticMovie",
    "TissuecartoError",
    "TopologyWarning",
    "Volume",
    "VolumeFormatError",
    "__version__",
    "align_by_inertia",
    "area_distortion",
    "correspondence_error",
    "cover",
    "cylindrical_uv",
    "fidelity",
    "fit_surface",
    "flipped_faces",
    "flipped_triangles",
    "icp",
    "image_to_vertex_field",
    "insert_vertices",
    "isotropic_remesh",
    "load_config",
    "make_delaunay",
    "make_uv",
    "map_to_annulus",
    "map_to_disk",
    "map_to_sphere",
    "mesh_from_segmentation",
    "moebius_step",
    "movie_frames",
    "movie_limits",
    "normalize_movie",
    "normalize_quantiles",
    "planar_uv",
    "procrustes",
    "project",
    "propagate",
    "rasterize_uv",
    "read_mesh",
    "read_volume",
    "register",
    "repair_uv",
    "run_movie",
    "segment_frame",
    "segment_movie",
    "shrinkwrap",
    "shrinkwrap_step",
    "smooth_laplacian",
    "smooth_on_surface",
    "smooth_taubin",
    "smooth_vertex_field",
    "spherical_uv",
    "split_edges",
    "stereographic_to_plane",
    "stereographic_to_sphere",
    "subdivide",
    "subdivide_adaptive",
    "subsample",
    "synthetic_movie",
    "triangle_min_angles",
    "untangle",
    "uv_drift",
    "uv_islands",
    "uv_mask",
    "vertex_field_to_image",
    "wrap_moebius",
    "wrap_via_cylinder",
    "wrap_via_disk",
    "wrap_via_sphere",
    "write_mesh",
    "write_projection",
]
