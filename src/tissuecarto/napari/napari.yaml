name: tissuecarto
display_name: tissuecarto
visibility: public
categories: ["Visualization", "Transformations", "IO"]
contributions:
  commands:
    - id: tissuecarto.get_reader
      python_name: tissuecarto.napari._io:get_reader
      title: Open tissuecarto meshes, projections and movie runs
    - id: tissuecarto.write_surface
      python_name: tissuecarto.napari._io:write_surface
      title: Save a surface as a mesh (UV map kept)
    - id: tissuecarto.write_image
      python_name: tissuecarto.napari._io:write_image
      title: Save an image as a calibrated ImageJ TIFF
    - id: tissuecarto.movie_run_widget
      python_name: tissuecarto.napari._widgets:MovieRunWidget
      title: Open a movie run
    - id: tissuecarto.step_widget
      python_name: tissuecarto.napari._widgets:StepWidget
      title: Run a cartography step
  readers:
    - command: tissuecarto.get_reader
      accepts_directories: true
      filename_patterns: ["*.obj", "*.ply", "*.stl", "*.off", "*.vtk", "*.vtu", "*.tif", "*.tiff", "run.json"]
  writers:
    - command: tissuecarto.write_surface
      layer_types: ["surface"]
      filename_extensions: [".obj", ".ply", ".stl", ".off", ".vtk"]
    - command: tissuecarto.write_image
      layer_types: ["image"]
      filename_extensions: [".tif", ".tiff"]
  widgets:
    - command: tissuecarto.movie_run_widget
      display_name: Open movie run
    - command: tissuecarto.step_widget
      display_name: Run a step
