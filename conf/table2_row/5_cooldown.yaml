# @package _global_
# Table 2, row 5: (+) guidance weight cooldown.
ablation_row: 5_cooldown
guidance: {free_margin: '${table2.free_margin}', lambda_g: '${mul:${table2.lambda_scale},4.0}', lambda_f: 2.0, schedule: cooldown}
sampler: {steps: '${table2.long_steps}'}
