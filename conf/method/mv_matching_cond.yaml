# MV-SAM3D with every view's partial observation as its pointmap conditioning.
name: mv_matching_cond
guided: false
pointmap: true
multiview: true
init: noise
alpha: 30.0
min_weight: 0.001
