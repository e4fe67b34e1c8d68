# Ours + MV: MV-SAM3D fusion plus ray-consistent guidance.
name: ours_mv
guided: true
pointmap: false
multiview: true
init: noise
alpha: 30.0
min_weight: 0.001
