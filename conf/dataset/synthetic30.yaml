# The embedded benchmark: 30 procedural household objects (seeded, regenerated in seconds).
_target_: stages.datasets.loaders.Synthetic30
name: synthetic30
root: null            # unused: objects are generated
num_objects: null     # first N of the 30 (null: all, or all of dataset.objects)
base_seed: 0          # seed stream: 0 the evaluation objects, 1 the validation objects (never overlaps training seeds)
mesh_resolution: 96   # marching-cubes resolution of the ground-truth meshes
extent: 0.9           # largest bounding-box side in the canonical cube [-0.5, 0.5]^3
objects: null         # optional list of object ids to keep
up: auto              # generated z up (only auto or +z)
