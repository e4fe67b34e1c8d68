# Guidance for captures of several views (`guidance=capture_multiview`): the capture guidance with a
# narrower free-space band around the observed points, 0.5 voxels, chosen on three-view simulated captures
# of four unseen meshes, seeds 0-3 (median CD ratio ours / prior 0.458 with capture's 1.5, 0.436 with 1.25,
# 0.361 with 0.5; residual 2.2 % / 2.0 % / 0.95 % of the diagonal; silhouette IoU 0.897 / 0.906 / 0.934;
# docs/capture.md). With one view the narrow band is worse there (CD ratio 0.512 against 0.375 at 1.5),
# so single-view captures keep `capture`.
defaults:
  - capture
  - _self_
likelihoods:
  subvoxel:
    free_band: 0.5
