name: napari-grain3d
display_name: napari-grain3d
visibility: public
categories: ["Image Processing"]
contributions:
  commands:
    - id: napari-grain3d.sample_grain_boundary
      python_name: napari_grain3d._sample_data:grain_boundary_sample
      title: Load the synthetic grain-boundary sample
  sample_data:
    - command: napari-grain3d.sample_grain_boundary
      key: grain_boundary
      display_name: Synthetic graphene grain boundary (60 kV MAADF)
