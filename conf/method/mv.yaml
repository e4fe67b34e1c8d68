# MV-SAM3D: per-view velocities fused with per-token weights from the normalised entropy of each
# view's cross-attention over image tokens (weights from a one-step warm-up, then fixed).
_target_: stages.methods.mv_sam3d.MVSAM3D
name: mv
alpha: 30.0
min_weight: 0.001
