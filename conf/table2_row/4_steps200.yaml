# @package _global_
# Table 2, row 4: (+) 200 steps.
ablation_row: 4_steps200
guidance: {free_margin: '${table2.free_margin}', lambda_g: '${mul:${table2.lambda_scale},4.0}', lambda_f: 2.0, schedule: constant}
sampler: {steps: '${table2.long_steps}'}
