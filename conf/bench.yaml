# `python -m pipeline.bench`: guidance cost side by side (a benchmark, not a test).
defaults:
  - config
  - _self_
bench:
  batches: [1, 8, 30]
  repeats: 3            # timed repetitions of each step measurement (median reported)
  objects: 8            # evaluation objects used for the method and scoring timings
  method_steps: 50      # sampling steps for the per-method timings
tracking:
  enabled: false
hydra:
  run:
    dir: ${paths.outputs}/hydra/bench/${now:%Y-%m-%d_%H-%M-%S}
