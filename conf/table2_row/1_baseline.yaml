# @package _global_
# Table 2, row 1: lambda_g 1, lambda_f 1, 50 steps, constant weight.
ablation_row: 1_baseline
guidance: {free_margin: '${table2.free_margin}', lambda_g: '${mul:${table2.lambda_scale},1.0}', lambda_f: 1.0, schedule: constant}
sampler: {steps: '${table2.short_steps}'}
