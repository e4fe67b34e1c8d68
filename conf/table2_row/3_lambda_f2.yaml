# @package _global_
# Table 2, row 3: (+) lambda_f = 2.
ablation_row: 3_lambda_f2
guidance: {free_margin: '${table2.free_margin}', lambda_g: '${mul:${table2.lambda_scale},4.0}', lambda_f: 2.0, schedule: constant}
sampler: {steps: '${table2.short_steps}'}
