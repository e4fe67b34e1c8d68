# `sampler=ensemble`: four samples per object from independent noises at 50 steps each, decoded as their
# mean occupancy probability: the default's 200 steps (the sample stage takes 1.2-1.3x the default's time:
# four final projections); higher IoU on the validation objects at every level, lower mean CD at one and
# five views (dataset.base_seed=1; docs/guidance.md, ensembles). Every method and the prior's branch
# sample this way, so their comparison stays paired.
defaults:
  - default
  - _self_
steps: 50
ensemble: 4
