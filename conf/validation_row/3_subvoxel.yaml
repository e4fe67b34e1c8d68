# @package _global_
# (+) the sub-voxel likelihood (band 1 voxel), no background rays.
ablation_row: 3_subvoxel
guidance: {likelihood: subvoxel, through_network: false, lambda_g: 2048.0, lambda_f: 1.0, final_steps: 0, background_rays: false,
           likelihoods: {subvoxel: {free_band: 1.0}}}
sampler: {cfg_strength: 1.0}
