# `python -m pipeline.capture_bench`: reconstructions of simulated RGB-D captures (bench.capture.views each) of the unseen
# meshes (stages/datasets/unseen.py) scored against their ground truth (a benchmark, not a test). It is the
# main config with dataset=captures, so method=..., guidance.*, sampler.steps=... apply as in any run.
defaults:
  - config
  - override dataset: captures
  - override observability: low
  - _self_
bench:
  meshes: [torus, trefoil_knot, spring, star, blob, dumbbell, rocket, stairs, mushroom, goblet]
  seed: 100               # capture i is simulated with seed + i (seeds 0-3 chose the capture guidance below: held out)
  captures: ${paths.outputs}/capture_bench/captures   # simulated capture folders (kept while settings and seeds hold)
  capture:                # simulator settings over its defaults (conf/simulate_capture.yaml lists them; add others with +)
    views: 1              # cameras per capture (> 1: views/ with cam_to_world each, results in the world frame)
  num_points: 20000       # surface samples per mesh for the Chamfer distance
  targets:
    residual_fraction: 0.01   # median |depth residual| <= this fraction of the GT's bounding-box diagonal
    silhouette_iou: 0.9       # >= this
    chamfer_ratio: 0.5        # CD ours / CD prior (same frame estimate, camera frame, no alignment) <= this
dataset:
  root: ${bench.captures}
  objects: ${bench.meshes}
  num_objects: null
summary:
  prior_baseline: true    # the benchmark compares with the prior's branch
tracking:
  enabled: false
hydra:
  run:
    dir: ${paths.outputs}/hydra/capture_bench/${now:%Y-%m-%d_%H-%M-%S}
