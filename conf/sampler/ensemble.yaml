# `sampler=ensemble`: four samples per object from independent noises at 50 steps each, decoded as their
# mean occupancy probability: the default's sampling cost (4 x 50 = 200 steps), better on the validation
# objects at every level (dataset.base_seed=1, seed=1; docs/guidance.md, ensembles). Every method and the
# prior's branch sample this way, so their comparison stays paired.
defaults:
  - default
  - _self_
steps: 50
ensemble: 4
