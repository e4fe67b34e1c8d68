"""`python -m pipeline.simulate_capture mesh=FILE out=DIR`: a simulated RGB-D capture of any mesh.

Writes the capture folder read by `stages.capture.io.read_capture` (rgb.png, mask.png,
depth.npy or depth.png, camera.json) plus ground_truth.json and ground_truth.ply, atomically;
settings under `capture` (conf/simulate_capture.yaml, docs/capture.md). A non-empty DIR is
refused unless overwrite=true and it is an earlier simulated capture. Unusable input exits with
code 2 and a one-line error.
"""
from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config  # noqa: F401
from pipeline.validate import check_number, check_switch
from stages.capture.simulate import settings_from_config, simulate_capture


@hydra.main(config_path="../conf", config_name="simulate_capture", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Simulate one capture and print where it went."""
    missing = [key for key in ("mesh", "out") if OmegaConf.is_missing(cfg, key)]
    if missing:
        print(f"error: give {' and '.join(f'{key}=...' for key in missing)} (mesh=FILE out=DIR)", file=sys.stderr)
        raise SystemExit(2)
    try:
        check_number("seed", cfg.seed, 0, integer=True)
        check_switch("overwrite", cfg.overwrite)
        settings = settings_from_config(OmegaConf.to_container(cfg.capture, resolve=True))
        out = simulate_capture(cfg.mesh, cfg.out, settings, seed=int(cfg.seed), overwrite=cfg.overwrite,
                               up=str(cfg.up))
    except (ValueError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"capture written to {out}")


if __name__ == "__main__":
    main()
