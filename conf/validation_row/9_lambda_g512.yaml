# @package _global_
# The default with a quarter of the weight.
ablation_row: 9_lambda_g512
guidance: {likelihood: subvoxel, through_network: false, lambda_g: 512.0, lambda_f: 1.0, final_steps: 20, background_rays: true}
sampler: {cfg_strength: 2.0}
