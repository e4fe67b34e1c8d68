# @package _global_
# The paper's Table 2: five cumulative rows on high observability, single view.
defaults:
  - override /observability: high
  - override /method: ours
table2:
  short_steps: 50          # rows 1-3 (the paper's 50)
  long_steps: 200          # rows 4-5 (the paper's 200)
  free_margin: 0.0         # 0 = the paper's likelihood; 1 = the measured default band (README)
tracking:
  experiment: table2
  sweep_name: table2
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +table2_row: 1_baseline,2_lambda_g4,3_lambda_f2,4_steps200,5_cooldown
