# Ours: ray-consistent guidance of the single-view prior.
name: ours
guided: true
pointmap: false
multiview: false
init: noise
