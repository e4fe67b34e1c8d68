"""`python -m pipeline.make_meshes out=DIR`: write the ten unseen meshes (stages/datasets/unseen.py)
as a mesh folder, `DIR/<name>/<name>.ply`, for `dataset=mesh_folder dataset.root=DIR`."""
from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from pipeline import config as _config  # noqa: F401  (registers ${repo_root:})
from pipeline.cache import atomic_write_bytes
from pipeline.validate import bad_input_exits
from stages.datasets.unseen import unseen_meshes


@hydra.main(config_path="../conf", config_name="make_meshes", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Write every mesh (each file atomically) and print where."""
    out = Path(cfg.out)
    with bad_input_exits():
        if out.exists() and not out.is_dir():
            raise ValueError(f"out={out} is a file; give a folder (it is created when missing)")
    for name, mesh in unseen_meshes().items():
        atomic_write_bytes(out / name / f"{name}.ply", mesh.export(file_type="ply"))
    print(f"wrote {len(list(out.glob('*/*.ply')))} meshes under {out}; run them with "
          f"`python -m pipeline dataset=mesh_folder dataset.root={out}`")


if __name__ == "__main__":
    main()
