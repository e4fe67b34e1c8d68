# @package _global_
# (+) background rays (pixels that saw nothing are free space), band 1.25 voxels.
ablation_row: 4_background
guidance: {likelihood: subvoxel, through_network: false, lambda_g: 2048.0, lambda_f: 1.0, final_steps: 0, background_rays: true}
sampler: {cfg_strength: 1.0}
