# @package _global_
# One-knob sweep of the free-space weight.
tracking:
  experiment: ablation_lambda_f
  sweep_name: lambda_f
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      guidance.lambda_f: 0.5,1,2,4
