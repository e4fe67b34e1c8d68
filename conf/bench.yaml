# `python -m pipeline.bench`: guidance cost side by side (a benchmark, not a test).
defaults:
  - config
  - _self_
bench:
  batches: [1, 8, 30]
  repeats: 7            # rounds in which each step measurement is timed once, in turns (median reported; this 2-core host drifts between minutes)
  objects: 8            # evaluation objects used for the method and scoring timings
  method_steps: 50      # sampling steps for the per-method timings
  methods: [prior, spacecontrol, mv, tto, ours, ours_mv]
  table2:
    enabled: false      # true: also time `python -m pipeline +ablation=table2 -m` from an empty cache (renders
                        # included), then fully cached, in a fresh temporary store (about 13 minutes on 2 cores)
    overrides: []       # extra overrides of that sweep (the tests pass debug sizes)
  default_run:
    enabled: false      # true: also run `python -m pipeline` once in a fresh temporary store (renders included) and
                        # report its wall seconds and peak resident memory (about 4 minutes on 2 cores)
    overrides: []       # extra overrides of that run (the tests pass debug sizes)
tracking:
  enabled: false
hydra:
  run:
    dir: ${paths.outputs}/hydra/bench/${now:%Y-%m-%d_%H-%M-%S}
