# Euler sampler in SAM 3D's convention (t = 0 noise, t = 1 data) on its rescaled time grid.
steps: 200
rescale_t: 3.0
cfg_strength: 1.0
cfg_interval: [0.0, 0.5]   # CFG active for t in this interval (SAM 3D: [0, 500] in t x 1000)
