# @package _global_
# Table 2's five rows under the default likelihood and guidance (sub-voxel, Jacobian-free, final
# projection), the paper's weights mapped to this backbone's scale: lambda_g x 512, so that the
# paper's final lambda_g = 4 is the default 2048 chosen on validation objects (docs/guidance.md).
defaults:
  - override /observability: high
  - override /method: ours
table2:
  short_steps: 50
  long_steps: 200
  free_margin: 0.0
  likelihood: subvoxel
  lambda_scale: 512.0
  through_network: false
  final_steps: 20
  fill_hidden: 0.0         # the paper's rows: no hidden-cavity filling
summary:
  prior_baseline: false    # the rows are guided variants: no prior branch (summary.prior_baseline=true adds it)
guidance:
  likelihood: ${table2.likelihood}
  through_network: ${table2.through_network}
  final_steps: ${table2.final_steps}
  fill_hidden: ${table2.fill_hidden}
tracking:
  experiment: table2_subvoxel
  sweep_name: table2_subvoxel
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +table2_row: 1_baseline,2_lambda_g4,3_lambda_f2,4_steps200,5_cooldown
