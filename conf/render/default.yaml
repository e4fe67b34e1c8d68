# How observations are simulated from ground-truth meshes (SyncDreamer-like cameras).
size: 256
focal: 280.0
distance: 1.6
ring_views: 16             # fixed ring of azimuths at ring_elevation
ring_elevation: 30.0
random_views: 8            # plus seeded random views
elevation_min: 5.0
elevation_max: 60.0
max_views: 5               # views rendered per object (the high level; lower levels are nested subsets)
depth_noise: 0.0           # std of multiplicative depth noise
pixel_stride: 1            # keep every k-th pixel of the depth maps
novel_views: 8
novel_min_angle: 30.0
