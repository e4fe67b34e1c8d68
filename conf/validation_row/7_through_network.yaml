# @package _global_
# The default through the network instead (lambda_g 1024, the best through-network weight of the exploration).
ablation_row: 7_through_network
guidance: {likelihood: subvoxel, through_network: true, lambda_g: 1024.0, lambda_f: 1.0, final_steps: 20, background_rays: true}
sampler: {cfg_strength: 2.0}
