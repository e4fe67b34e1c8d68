# The paper's protocol: normalise both to [-1, 1], ICP, 30k surface samples, metrics x 1e3.
num_points: 30000
icp:
  rotation_starts: 24
  max_correspondence: 0.1
  iterations: 50
  coarse_points: 1500       # points per cloud for ranking the rotation starts
  refine_points: 8000       # points per cloud for the final refinement (CD and SD still use all num_points)
chamfer:
  squared: true            # CD uses squared distances (paper)
  reduction: sum           # sum | mean of the two directions (paper leaves it open)
  sd_squared: false        # SD: mean unsquared GT->prediction distance (paper leaves it open)
  fscore_thresholds: [0.01, 0.05]
perceptual:
  net: vgg                 # LPIPS backbone (paper: VGG); used when its ImageNet weights are in the torch hub cache
  fallback_net: alex       # ST-LPIPS backbone (shipped weights; alex is ~4x faster than vgg on CPU)
figures: true
