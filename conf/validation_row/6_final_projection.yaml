# @package _global_
# (+) 20 final projection steps: the default.
ablation_row: 6_final_projection
guidance: {likelihood: subvoxel, through_network: false, lambda_g: 2048.0, lambda_f: 1.0, final_steps: 20, background_rays: true}
sampler: {cfg_strength: 2.0}
