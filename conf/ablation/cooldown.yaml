# @package _global_
# Guidance-weight schedules: constant, and cooldowns starting at different times.
tracking:
  experiment: ablation_cooldown
  sweep_name: cooldown
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      guidance.schedule: constant,cooldown
      guidance.cooldown_start: 0.5,0.7,0.9
