# @package _global_
# Tiny runs for tests: 2 objects, few steps, small scoring, throwaway tracking store.
dataset:
  num_objects: 2
  mesh_resolution: 48
sampler:
  steps: 4
score:
  num_points: 3000
  icp:
    rotation_starts: 1
    iterations: 10
  figures: false
render:
  size: 128
  focal: 140.0
  novel_views: 2
