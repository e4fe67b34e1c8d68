# Guidance for captures of several views (`guidance=capture_multiview`): the capture guidance with a
# narrower free-space band around the observed points (0.5 voxels instead of 1.25), chosen on three-view
# simulated captures of four unseen meshes, seeds 0-3 (median CD ratio ours / prior 0.436 -> 0.361,
# residual 2.0 % -> 0.95 % of the diagonal, silhouette IoU 0.906 -> 0.934; docs/capture.md). With one
# view the narrower band is worse there (0.411 -> 0.512), so single-view captures keep `capture`.
defaults:
  - capture
  - _self_
likelihoods:
  subvoxel:
    free_band: 0.5
