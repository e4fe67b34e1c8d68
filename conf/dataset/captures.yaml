# @package _global_
# RGB-D captures in the camera frame (docs/capture.md): one object per capture folder, run through the
# capture graph (pipeline/capture_graph.py): frame estimate -> guided sampling -> frame re-fit ... ->
# camera-frame mesh, overlay and report. `python -m pipeline.reconstruct capture=DIR` runs one capture.
# It selects the capture guidance (conf/guidance/capture.yaml).
defaults:
  - override /guidance: capture
  - _self_
dataset:
  _target_: stages.datasets.captures.Captures
  name: captures
  graph: capture        # pipeline.graph runs the capture graph for this dataset
  root: ???             # required: a capture folder, or a folder of capture folders
  num_objects: null     # all captures
  base_seed: 0          # unused
  mesh_resolution: 0    # unused
  extent: 0.9           # the canonical object's largest side (the backbone's training normalisation)
  objects: null         # optional list of capture names to keep
captures:
  max_views: 8          # views of a capture the sampling reads (the first in name order conditions, each gives rays;
                        # fewer: all it has); the frame estimate and the report use every view
  refine_rounds: 1      # frame re-fits, each after a sampling round in the previous frame (0: the initial estimate only)
  refine_round: 0       # set per node by the capture graph; leave at 0
  depth_fit: 0.1        # the final mesh is scaled about the camera centre onto the measured depth, by at most this
                        # relative change (0: off)
  frame:
    default_up: [0.0, -1.0, 0.0]   # gravity up in OpenCV camera axes when camera.json has none: camera y axis up
    trim: 0.005                    # quantile trimmed off each side of the measured points' box
  view:                 # the backbone's training framing (orbit cameras): square size px, focal px, distance
    size: 256
    focal: 280.0
    distance: 1.6
  report:
    coverage_tolerance: 0.02       # a pixel is explained within this fraction of the measured box diagonal...
    coverage_min_m: 0.002          # ...or this many metres, whichever is larger
