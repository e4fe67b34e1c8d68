# @package _global_
# One-knob sweep of the guidance weight (override the list: 'guidance.lambda_g=1,2,4').
tracking:
  experiment: ablation_lambda_g
  sweep_name: lambda_g
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      guidance.lambda_g: 1,4,16,32,64,128
