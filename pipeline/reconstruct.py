"""`python -m pipeline.reconstruct capture=DIR`: one RGB-D capture in, a mesh matching its depth out.

The capture folder (docs/capture.md) runs as the one object of `dataset=captures` through the
capture graph (pipeline/capture_graph.py) as a job of `python -m pipeline` does: validated
before any work, cached stages (a second call recomputes nothing), an MLflow run. Then the
capture_result entry's files are published into `out` (default
`<paths.outputs>/reconstruct/<capture folder name>/`), all at once by a rename:

    mesh.glb, mesh.ply   the reconstruction in the camera frame (OpenCV axes, metres; with views/, the
                         world frame of their cam_to_world), coloured from the photos
    overlay.png          per view: the photo, the reconstruction's silhouette over it, the depth residual
    report.json          depth residual, silhouette IoU, coverage (pooled over the views, and per view),
                         object_to_camera, object_to_world, up and its source, the method and sampling
                         settings, the input's drop counts
    uncertain.ply        with an ensemble (sampler.ensemble > 1, e.g. sampler=ensemble): the centres of
                         the voxels its samples disagree on, in the mesh's frame

Bad input (a capture the reader refuses, a bad config value, an `out` that is a file or a folder
holding anything but an earlier reconstruction) prints one `error:` line naming the file or key
and exits with code 2, having written nothing.
"""
from __future__ import annotations

import os
import secrets
import shutil
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config  # noqa: F401  (registers ${repo_root:})
from pipeline.capture_graph import RESULT, capture_graph
from pipeline.validate import one_line
from stages.atomic import fsync_dir
from stages.capture_result import UNCERTAIN_FILE, WRITES, result_files

EXIT_BAD_INPUT = 2
RESULT_NAMES = frozenset((*WRITES, UNCERTAIN_FILE))
"""Every file a reconstruction may publish (an ensemble's adds uncertain.ply)."""


def output_folder(cfg: DictConfig, capture_name: str) -> Path:
    """Where the reconstruction of a capture is published."""
    return Path(cfg.out) if cfg.out else Path(cfg.paths.outputs) / "reconstruct" / capture_name


def check_output_folder(out: Path) -> None:
    """Refuse an ``out`` that publishing would destroy: publishing replaces the whole folder, so
    it must be missing, empty, or hold only the files of an earlier reconstruction."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"out={out} is a file; give a folder for the reconstruction (it is created when missing)")
    foreign = sorted(p.name for p in out.iterdir() if p.name not in RESULT_NAMES or not p.is_file())
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise ValueError(f"out={out} holds {shown}, which a reconstruction did not write; the reconstruction "
                         "replaces its folder, so give a new or empty folder (or an earlier reconstruction's)")


def publish(entry: Path, out: Path, names: tuple[str, ...]) -> None:
    """Copy the entry's files ``names`` into a hidden folder beside ``out``, then rename it into
    place (a previous ``out``, checked by check_output_folder, is moved aside first and removed after)."""
    check_output_folder(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    staged, aside = out.parent / f".{out.name}.tmp-{token}", out.parent / f".{out.name}.old-{token}"
    try:
        staged.mkdir()
        for name in names:
            shutil.copy2(entry / name, staged / name)
        if out.exists():
            os.rename(out, aside)
        try:
            os.rename(staged, out)
        except OSError:
            if aside.exists():
                os.rename(aside, out)
            raise
        fsync_dir(out.parent)
    finally:
        shutil.rmtree(staged, ignore_errors=True)
        shutil.rmtree(aside, ignore_errors=True)


def check_one_capture(folder: Path) -> None:
    """Refuse a folder of several captures: reconstruct publishes one result, so it computed every
    capture in it and published only the first."""
    from stages.datasets.captures import capture_folders, is_capture_folder

    if folder.is_dir() and not is_capture_folder(folder):
        names = [p.name for p in capture_folders(folder)]
        shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
        raise ValueError(f"capture={folder} is a folder of {len(names)} captures ({shown}), not one capture: give one "
                         f"(capture={folder / names[0]}), or run them all with python -m pipeline dataset=captures "
                         f"dataset.root={folder}")


def reconstruct(cfg: DictConfig) -> Path:
    """Run (or reuse) the capture's job and publish its result; returns the output folder."""
    from pipeline.__main__ import run_job
    from pipeline.experiment import Experiment

    check_one_capture(Path(cfg.capture))
    if cfg.out:
        check_output_folder(Path(cfg.out))
    run_job(cfg)
    experiment = Experiment(cfg, progress=False, graph=capture_graph(cfg))
    entry = experiment.executor.resolve()[RESULT].entries[0]
    out = output_folder(cfg, experiment.objects[0].object_id)
    publish(entry, out, result_files(cfg))
    return out


def run(cfg: DictConfig) -> int:
    """Reconstruct one capture and print where the files are; the exit code (2 for bad input,
    reported as one `error:` line on stderr)."""
    if OmegaConf.is_missing(cfg, "capture"):
        print("error: give the capture folder: python -m pipeline.reconstruct capture=DIR", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        out = reconstruct(cfg)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"reconstruction written to {out}: {', '.join(result_files(cfg))}")
    return 0


@hydra.main(config_path="../conf", config_name="reconstruct", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Hydra entry point."""
    code = run(cfg)
    if code:
        raise SystemExit(code)


if __name__ == "__main__":
    main()
