# @package _global_
# The default with 4 inner gradient steps per sampling step (same total weight).
ablation_row: 8_inner_steps4
guidance: {likelihood: subvoxel, through_network: false, lambda_g: 2048.0, lambda_f: 1.0, final_steps: 20, background_rays: true, inner_steps: 4}
sampler: {cfg_strength: 2.0}
