# @package _global_
# The paper's Table 1: every method x observability (single-view prior cells at medium/high are
# left out of the table by the report, as in the paper).
tracking:
  experiment: table1
  sweep_name: table1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: prior,matching_cond,mv,mv_matching_cond,spacecontrol,tto,ours,ours_mv
      observability: low,medium,high
