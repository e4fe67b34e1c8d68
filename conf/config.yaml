# obsguide: the default experiment (`python -m pipeline`): guided sampling ("ours") on the
# embedded benchmark at high observability with the embedded backbone.
defaults:
  - observability: high
  - observations: rendered
  - backbone: tiny
  - method: ours
  - sampler: default
  - guidance: default
  - dataset: synthetic30  # after guidance: a dataset may select its guidance (dataset=captures does)
  - render: default
  - decode: default
  - score: default
  - tracking: default
  - summary: default
  - _self_
  - debug: null
  - override hydra/help: obsguide

seed: 0
threads: ${usable_cpus:}   # torch's CPU threads: every CPU this process may use (its affinity, a container's quota)
perceptual_reference_mb: 3000  # memory for the ground truth's perceptual features of views that a later run of this
                               # process scores again (a sweep's rows; ~86 MB per object); 0 keeps none. Results do not change
paths:
  outputs: ${repo_root:}/outputs
  cache: ${paths.outputs}/cache

hydra:
  run:
    dir: ${paths.outputs}/hydra/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.outputs}/hydra/sweeps/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    validate:   # every job of a sweep validated before the first runs
      _target_: pipeline.callbacks.ValidateSweepCallback
    mlflow:
      _target_: pipeline.callbacks.MlflowSweepCallback
