# @package _global_
# One-knob sweep of the number of sampling steps (reuses the rendered observations).
tracking:
  experiment: ablation_steps
  sweep_name: steps
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      sampler.steps: 25,50,100,200
