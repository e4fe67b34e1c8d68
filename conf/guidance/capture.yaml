# Guidance for RGB-D captures (dataset=captures selects it): the defaults with a stronger final
# projection onto the observations and a wider free-space band around the observed points, chosen on
# captures of four unseen meshes, seeds 0-3 (final projection: median silhouette IoU 0.67 -> 0.82
# against 20 steps at lr 100; band 1.25 -> 1.5 voxels: median CD ratio ours / prior 0.411 -> 0.375,
# residual 0.74 % -> 0.81 % of the diagonal; docs/capture.md). The capture benchmark runs on seeds
# 100-109. Several views: guidance=capture_multiview.
defaults:
  - default
  - _self_
final_steps: 100
final_lr: 300.0
likelihoods:
  subvoxel:
    free_band: 1.5
