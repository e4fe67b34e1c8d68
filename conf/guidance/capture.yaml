# Guidance for RGB-D captures (dataset=captures selects it): the defaults with a stronger final
# projection onto the observations, chosen on captures of four unseen meshes, seeds 0-3 (median
# silhouette IoU 0.67 -> 0.82 against 20 steps at lr 100; docs/capture.md). The capture benchmark
# runs on seeds 100-109.
defaults:
  - default
  - _self_
final_steps: 100
final_lr: 300.0
