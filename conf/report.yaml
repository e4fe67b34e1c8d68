# `python -m pipeline.report table=table2` (or table1, or any sweep's experiment name).
defaults:
  - _self_
table: table2
experiment: null         # MLflow experiment to read (default: the table's name; ablations use ablation_<knob>); when given, also the output files' name
tracking:
  uri: null
paths:
  outputs: ${repo_root:}/outputs
  tables: ${paths.outputs}/tables
hydra:
  run:
    dir: ${paths.outputs}/hydra/report/${now:%Y-%m-%d_%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
