# `python -m pipeline.make_meshes out=DIR`: the unseen meshes as a mesh folder.
defaults:
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - override hydra/help: obsguide
  - _self_
out: ${repo_root:}/outputs/unseen_meshes
hydra:
  run:
    dir: .                # nothing is written for the run itself: only the meshes under out
  output_subdir: null
  job:
    chdir: false
