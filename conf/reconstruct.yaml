# `python -m pipeline.reconstruct capture=DIR`: one RGB-D capture (docs/capture.md) -> a camera-frame mesh,
# an overlay and a report in outputs/reconstruct/<capture name>/ (or out=DIR), an MLflow run and cached
# stages. It is the main config with dataset=captures, so any pipeline key can be overridden
# (method=..., guidance.lambda_g=..., backbone=..., captures.refine_rounds=...).
defaults:
  - config
  - override dataset: captures
  - override observability: low
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_
capture: ???              # the capture folder
out: null                 # the output folder; null: ${paths.outputs}/reconstruct/<capture folder name>
dataset:
  root: ${capture}
  num_objects: null       # the one capture (also under debug=default)
summary:
  prior_baseline: false   # true: also the baseline's reconstruction (prior_* metrics), placed by the same frame
hydra:
  run:
    dir: .                # nothing is written for the run itself: bad input leaves no trace
  output_subdir: null
