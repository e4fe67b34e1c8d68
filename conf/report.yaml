# `python -m pipeline.report table=table2` (or any ablation's name: table1, steps, ...; any other sweep: experiment=<name>).
defaults:
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - override hydra/help: obsguide
  - _self_
table: null              # a table's name (table1, table2, an ablation's); null: table2, or with experiment=<name> that sweep's table
experiment: null         # MLflow experiment to read (default: the one conf/ablation/<table>.yaml writes to); when given, also the output files' name
tracking:
  uri: null
paths:
  outputs: ${repo_root:}/outputs
  tables: ${paths.outputs}/tables
# What the tables show. The paper's numbers (SAM 3D on GSO-30, LPIPS) are printed beside ours only
# to show the row structure: they are not comparable with the embedded backbone's.
tables:
  table2:
    rows:   # ablation_row param -> label (Markdown, LaTeX) and the paper's CD / LPIPS
      - {id: 1_baseline, md: "Baseline (λg=1, λf=1, steps=50)", tex: 'Baseline ($\lambda_g=1, \lambda_f=1$, steps=50)', paper_cd: 15.1, paper_lpips: 0.341}
      - {id: 2_lambda_g4, md: "(+) λg = 4", tex: '(+) $\lambda_g = 4$', paper_cd: 4.01, paper_lpips: 0.287}
      - {id: 3_lambda_f2, md: "(+) λf = 2", tex: '(+) $\lambda_f = 2$', paper_cd: 3.54, paper_lpips: 0.275}
      - {id: 4_steps200, md: "(+) Increase steps to 200", tex: "(+) Increase steps to 200", paper_cd: 0.98, paper_lpips: 0.228}
      - {id: 5_cooldown, md: "(+) Guidance weight cooldown", tex: "(+) Guidance weight cooldown", paper_cd: 1.45, paper_lpips: 0.220}
  table2_subvoxel: ${tables.table2}   # the same rows under the default likelihood (+ablation=table2_subvoxel)
  validation:
    rows:   # docs/guidance.md: the cumulative path to the defaults, then three alternatives
      - {id: 1_previous_default, md: "previous default (voxel, margin 1, through network, λg 64, λf 2, CFG 1)", tex: "previous default"}
      - {id: 2_jacobian_free, md: "(+) Jacobian-free, λg 2048, λf 1", tex: "(+) Jacobian-free"}
      - {id: 3_subvoxel, md: "(+) sub-voxel likelihood (band 1)", tex: "(+) sub-voxel likelihood"}
      - {id: 4_background, md: "(+) background rays, band 1.25", tex: "(+) background rays"}
      - {id: 5_cfg2, md: "(+) CFG 2", tex: "(+) CFG 2"}
      - {id: 6_final_projection, md: "(+) 20 final projection steps = default", tex: "(+) final projection (default)"}
      - {id: 7_through_network, md: "default, through the network (λg 1024)", tex: "default through the network"}
      - {id: 8_inner_steps4, md: "default, 4 inner steps", tex: "default, 4 inner steps"}
      - {id: 9_lambda_g512, md: "default, λg 512", tex: "default, lambda_g 512"}
  table1:
    methods:   # method name -> row label, in the paper's order
      - {name: prior, label: "Prior (SAM 3D role)"}
      - {name: matching_cond, label: "+ matching 3D cond."}
      - {name: mv, label: "MV-SAM3D"}
      - {name: mv_matching_cond, label: "+ matching 3D cond."}
      - {name: spacecontrol, label: "SpaceControl"}
      - {name: tto, label: "Test-time optimisation"}
      - {name: ours, label: "Ours"}
      - {name: ours_mv, label: "Ours + MV"}
    single_view_only_at: low   # the prior's single-view row is shown at this level only (as the paper)
caption: >-
  CD: squared Chamfer distance (sum of both directions) x 1e3; SD: mean unsquared ground-truth-to-prediction
  distance x 1e3; both after independent [-1, 1] normalisation and ICP, {num_points} surface samples.
  IoU: voxel IoU at the backbone's grid in the canonical frame. Perceptual: {perceptual} over {novel_views} novel views
  >= {novel_min_angle} degrees from every source view. Embedded backbone and benchmark unless stated.
hydra:
  run:
    dir: .                # nothing is written for the run itself: only the tables under paths.tables
  output_subdir: null
  job:
    chdir: false
