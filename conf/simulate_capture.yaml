# `python -m pipeline.simulate_capture mesh=FILE out=DIR`: a simulated RGB-D capture folder of any mesh
# (format and sensor model: docs/capture.md). The defaults equal stages.capture.simulate's dataclass defaults.
defaults:
  - override hydra/help: obsguide
  - _self_
mesh: ???                 # mesh file (.obj .glb .gltf .ply .stl .off)
up: auto                  # its up axis, turned against gravity: auto (+y for .glb/.gltf, +z otherwise) or +x -x +y -y +z -z
out: ???                  # capture folder to write (atomically); refused when it exists and is not empty...
overwrite: false          # ...unless this is true and it is an earlier simulated capture (anything else is kept)
seed: 0                   # placement and sensor noise
capture:
  width: 320
  height: 240
  focal: 300.0            # fx = fy in px (a 56 degree horizontal field of view)
  principal_point: null   # [cx, cy] in px; null: the image centre
  extent: 0.9             # the canonical object's largest side (as dataset.extent)
  size_range: [0.05, 0.40]          # largest side of the object in metres
  distance_range: [0.4, 1.5]        # z of the object's centre in metres
  fill_range: [0.15, 0.75]          # projected largest side / smaller image side
  elevation_range_deg: [5.0, 45.0]  # camera above the object's horizon
  max_tilt_deg: 10.0      # object tilt away from gravity
  max_roll_deg: 10.0      # camera roll about its optical axis
  center_jitter: 0.1      # object centre shift, in half image sizes
  margin_px: 2            # every vertex this far inside the image
  min_pixels: 300         # least silhouette pixels
  max_tries: 20           # placements tried before giving up
  depth_format: npy       # npy (float32 metres) or png (uint16, metres = value * depth_scale)
  depth_scale: 0.001      # metres per depth.png unit
  background: [1.0, 1.0, 1.0]       # photo background RGB in [0, 1]
  views: 1                # cameras; > 1 writes views/view<k>/ with cam_to_world each (docs/capture.md)
  azimuth_spread_deg: 360.0         # view k turned about gravity by k x spread / views...
  azimuth_jitter_deg: 10.0          # ...plus up to this
  sensor:
    sigma_base: 0.001     # z noise std (m) = sigma_base + sigma_quadratic * z^2
    sigma_quadratic: 0.0015
    quantization: metric  # metric (depth_step), disparity (baseline, focal, subpixel) or none
    depth_step: 0.001
    disparity_baseline: 0.075
    disparity_focal: 580.0
    disparity_subpixel: 0.125
    max_incidence_deg: 75.0       # drop pixels seeing the surface more obliquely
    edge_jump_footprints: 5.0     # drop flying pixels: a neighbour jump above this many z / fx
    drop_silhouette: true         # also drop pixels next to no surface
    holes_mean: 1.0               # Poisson mean number of hole discs
    hole_radius_px: [2.0, 5.0]
    depth_range: [0.2, 4.0]       # working range in metres
paths:
  outputs: ${repo_root:}/outputs
hydra:
  run:
    dir: ${paths.outputs}/hydra/simulate_capture/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
