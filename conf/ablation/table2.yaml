# @package _global_
# The paper's Table 2: five cumulative rows on high observability, single view, under the paper's
# likelihood (voxel, no free-space margin) and guidance (through the network, no final projection)
# with the paper's weights. `+ablation=table2_subvoxel` runs the same rows under the default likelihood.
defaults:
  - override /observability: high
  - override /method: ours
table2:
  short_steps: 50          # rows 1-3 (the paper's 50)
  long_steps: 200          # rows 4-5 (the paper's 200)
  free_margin: 0.0         # voxel likelihood: 0 = the paper's; 1 = the old default band
  likelihood: voxel        # voxel (the paper's) | subvoxel (the default)
  lambda_scale: 1.0        # multiplies the paper's lambda_g (1, then 4)
  through_network: true
  final_steps: 0
  fill_hidden: 0.0         # the paper decodes its sample as it is (no hidden-cavity filling)
summary:
  prior_baseline: false    # the rows are guided variants: no prior branch (summary.prior_baseline=true adds it)
guidance:
  likelihood: ${table2.likelihood}
  through_network: ${table2.through_network}
  final_steps: ${table2.final_steps}
  fill_hidden: ${table2.fill_hidden}
tracking:
  experiment: table2
  sweep_name: table2
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +table2_row: 1_baseline,2_lambda_g4,3_lambda_f2,4_steps200,5_cooldown
