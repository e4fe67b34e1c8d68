# Ours + MV: MV-SAM3D fusion plus ray-consistent guidance.
_target_: stages.methods.ours.OursMV
name: ours_mv
alpha: 30.0
min_weight: 0.001
