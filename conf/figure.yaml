# `python -m pipeline.figure`: the README's picture (ground truth | prior | method) from the pipeline's entries.
defaults:
  - config
  - _self_
figure:
  objects: 4                         # the first N objects of the dataset
  size: 160                          # pixels per rendered cell
  out: ${paths.outputs}/figures/overview.png   # the README's picture: figure.out=docs/figures/overview.png (from the repository)
tracking:
  enabled: false
hydra:
  run:
    dir: ${paths.outputs}/hydra/figure/${now:%Y-%m-%d_%H-%M-%S}
