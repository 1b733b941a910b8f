name: napari-grain3d
display_name: napari-grain3d
visibility: public
categories: ["Image Processing"]
contributions:
  commands:
    - id: napari-grain3d.sample_grain_boundary
      python_name: napari_grain3d._sample_data:grain_boundary_sample
      title: Load the synthetic grain-boundary sample
    - id: napari-grain3d.sample_pair
      python_name: napari_grain3d._sample_data:grain_boundary_pair
      title: Load the synthetic two-view grain-boundary pair
    - id: napari-grain3d.views
      python_name: napari_grain3d._widgets:ViewsWidget
      title: "1. Views"
    - id: napari-grain3d.fit
      python_name: napari_grain3d._widgets:FitWidget
      title: "2. Fit atoms"
    - id: napari-grain3d.network
      python_name: napari_grain3d._widgets:NetworkWidget
      title: "3. Network"
    - id: napari-grain3d.reconstruct
      python_name: napari_grain3d._widgets:ReconstructWidget
      title: "4. Reconstruct 3D"
    - id: napari-grain3d.analyze
      python_name: napari_grain3d._widgets:AnalyzeWidget
      title: "5. Analyze"
    - id: napari-grain3d.all_stages
      python_name: napari_grain3d._widgets:AllStagesWidget
      title: "All stages"
    - id: napari-grain3d.get_reader
      python_name: napari_grain3d._reader:get_reader
      title: Open a napari-grain3d analysis folder or .extxyz model
    - id: napari-grain3d.write_points_csv
      python_name: napari_grain3d._writer:write_points_csv
      title: Save atoms as CSV (Å)
    - id: napari-grain3d.write_points_extxyz
      python_name: napari_grain3d._writer:write_points_extxyz
      title: Save 3D atoms as extended XYZ
  readers:
    - command: napari-grain3d.get_reader
      filename_patterns: ["*.extxyz", "*"]
      accepts_directories: true
  writers:
    - command: napari-grain3d.write_points_csv
      layer_types: ["points"]
      filename_extensions: [".csv"]
    - command: napari-grain3d.write_points_extxyz
      layer_types: ["points"]
      filename_extensions: [".extxyz"]
  widgets:
    - command: napari-grain3d.views
      display_name: "1. Views"
    - command: napari-grain3d.fit
      display_name: "2. Fit atoms"
    - command: napari-grain3d.network
      display_name: "3. Network"
    - command: napari-grain3d.reconstruct
      display_name: "4. Reconstruct 3D"
    - command: napari-grain3d.analyze
      display_name: "5. Analyze"
    - command: napari-grain3d.all_stages
      display_name: "All stages"
  sample_data:
    - command: napari-grain3d.sample_grain_boundary
      key: grain_boundary
      display_name: Synthetic graphene grain boundary (60 kV MAADF)
    - command: napari-grain3d.sample_pair
      key: grain_boundary_pair
      display_name: Synthetic two-view pair, kinked grain boundary (0° / 20°)
