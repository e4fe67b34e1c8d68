# @package _global_
# (+) CFG strength 2 (also the prior's).
ablation_row: 5_cfg2
guidance: {likelihood: subvoxel, through_network: false, lambda_g: 2048.0, lambda_f: 1.0, final_steps: 0, background_rays: true}
sampler: {cfg_strength: 2.0}
