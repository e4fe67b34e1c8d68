# @package _global_
# Table 2, row 2: (+) lambda_g = 4.
ablation_row: 2_lambda_g4
guidance: {free_margin: '${table2.free_margin}', lambda_g: '${mul:${table2.lambda_scale},4.0}', lambda_f: 1.0, schedule: constant}
sampler: {steps: '${table2.short_steps}'}
