# MV-SAM3D with every view's partial observation as its pointmap conditioning.
_target_: stages.methods.mv_sam3d.MVMatchingCond
name: mv_matching_cond
alpha: 30.0
min_weight: 0.001
