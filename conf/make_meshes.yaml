# `python -m pipeline.make_meshes out=DIR`: the unseen meshes as a mesh folder.
out: ${repo_root:}/outputs/unseen_meshes
hydra:
  run:
    dir: ${out}/.hydra_run
  output_subdir: null
  job:
    chdir: false
