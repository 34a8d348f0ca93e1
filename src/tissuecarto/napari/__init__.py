"""The tissuecarto napari plugin (npe2): dock widgets, readers and writers.

Installed with the ``napari`` extra (``pip install "tissuecarto[napari]"``); napari discovers
it through the ``napari.manifest`` entry point (``napari.yaml`` in this folder).

- *Open movie run* (:class:`MovieRunWidget`): the output folder of ``tissuecarto movie run``
  as layers sharing one frame axis: volumes, the wrapped surface following the frame slider
  (coloured by UV u, UV v, a UV checkerboard, area distortion or fidelity), projections.
- *Run a step* (:class:`StepWidget`): register, wrap (method, direction) or project (grid,
  offsets) on the layers at hand, in a thread worker; results are added as layers.
- Readers for meshes (.obj, .ply, ...; UV kept as features), projection TIFFs with their
  calibration, ``movie.tif`` and run folders; writers for surfaces and image layers.

The functions that turn meshes and run folders into layer data need neither napari nor Qt;
the widgets are imported lazily.
"""

from ._io import get_reader, movie_run_layers, surface_layer_data, write_image, write_surface
from ._layers import FIELDS, checkerboard_texture, layer_to_meshes, meshes_to_surface, vertex_field
from ._runfolder import MovieRun, RunFolderError, read_movie_run, read_projection_tiff

__all__ = [
    "FIELDS",
    "MovieRun",
    "MovieRunWidget",
    "RunFolderError",
    "StepWidget",
    "checkerboard_texture",
    "get_reader",
    "layer_to_meshes",
    "meshes_to_surface",
    "movie_run_layers",
    "read_movie_run",
    "read_projection_tiff",
    "surface_layer_data",
    "vertex_field",
    "write_image",
    "write_surface",
]


def __getattr__(name):  # lazy: the widgets import magicgui and Qt
    if name in ("MovieRunWidget", "StepWidget"):
        from . import _widgets

        return getattr(_widgets, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
