# Ours: ray-consistent guidance of the single-view prior (settings: the guidance group).
_target_: stages.methods.ours.Ours
name: ours
