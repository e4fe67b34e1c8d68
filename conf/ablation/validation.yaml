# @package _global_
# How the defaults were chosen: rows on the validation objects (dataset.base_seed=1, never the
# evaluation objects), 10 objects, 50 steps, high observability (docs/guidance.md).
defaults:
  - override /observability: high
  - override /method: ours
dataset:
  base_seed: 1
  num_objects: 10
sampler:
  steps: 50
tracking:
  experiment: validation
  sweep_name: validation
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +validation_row: 1_previous_default,2_jacobian_free,3_subvoxel,4_background,5_cfg2,6_final_projection,7_through_network,8_inner_steps4,9_lambda_g512
