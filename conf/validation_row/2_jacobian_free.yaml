# @package _global_
# (+) skip the network's Jacobian, weights on that scale (lambda_g 2048, lambda_f 1).
ablation_row: 2_jacobian_free
guidance: {likelihood: voxel, free_margin: 1.0, through_network: false, lambda_g: 2048.0, lambda_f: 1.0, final_steps: 0, background_rays: false}
sampler: {cfg_strength: 1.0}
