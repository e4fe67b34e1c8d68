# @package _global_
# The previous default: voxel likelihood (free margin 1), gradient through the network, lambda_g 64, lambda_f 2, CFG 1.
ablation_row: 1_previous_default
guidance: {likelihood: voxel, free_margin: 1.0, through_network: true, lambda_g: 64.0, lambda_f: 2.0, final_steps: 0, background_rays: false}
sampler: {cfg_strength: 1.0}
