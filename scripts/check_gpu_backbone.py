"""GPU check of the SAM 3D and TRELLIS adapters with real checkpoints (docs/gpu.md).

For each backbone given a checkpoint folder, runs the prior and ``ours`` on one object of the
embedded benchmark (synthetic30) at 25 steps through the pipeline's own experiment, and prints
each method's per-step time (the whole step: velocity with CFG, and for ``ours`` the decoder
and the guidance gradient), its peak GPU memory, and both Chamfer distances. Anything missing
(CUDA, the upstream package, a checkpoint file) fails with the config key or file named.

    python scripts/check_gpu_backbone.py --sam3d /path/to/sam-3d-objects/checkpoints/hf \
        --trellis /path/to/TRELLIS-image-large [--dtype float16] [--steps 25] [--outputs DIR]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

import stages.methods.base as method_base  # noqa: E402
from stages.methods.sampler import euler_sample  # noqa: E402

BACKBONES = ("sam3d", "trellis")


class StepTimer:
    """Times every Euler step and the peak GPU memory of every sampling run, by method."""

    def __init__(self) -> None:
        self.steps: dict[str, list[float]] = {}
        self.peak_gib: dict[str, float] = {}

    def sample(self, velocity_fn, x, grid, start_index=0, progress=True, desc="sampling"):
        """``euler_sample`` with each step's velocity timed (CUDA synchronised)."""
        def timed(x, t, step):
            torch.cuda.synchronize()
            start = time.perf_counter()
            out = velocity_fn(x, t, step)
            torch.cuda.synchronize()
            self.steps.setdefault(desc, []).append(time.perf_counter() - start)
            return out

        torch.cuda.reset_peak_memory_stats()
        out = euler_sample(timed, x, grid, start_index, progress, desc=desc)
        self.peak_gib[desc] = max(self.peak_gib.get(desc, 0.0), torch.cuda.max_memory_allocated() / 2 ** 30)
        return out


def compose(backbone: str, folder: str, args: argparse.Namespace, outputs: Path):
    """The experiment's config: one synthetic30 object, ``ours`` and its prior, no tracking."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from pipeline.config import CONF_DIR

    overrides = [f"backbone={backbone}", f"backbone.weights={folder}", "backbone.device=cuda",
                 f"backbone.dtype={args.dtype}", "dataset=synthetic30", "dataset.num_objects=1", "method=ours",
                 f"sampler.steps={args.steps}", "tracking.enabled=false", f"paths.outputs={outputs / backbone}"]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return hydra_compose("config", overrides=overrides)


def check(backbone: str, folder: str, args: argparse.Namespace, outputs: Path) -> list[str]:
    """Run one backbone; the report lines."""
    from pipeline.experiment import Experiment

    timer = StepTimer()
    method_base.euler_sample = timer.sample
    experiment = Experiment(compose(backbone, folder, args, outputs), progress=False)
    outcome = experiment.run()
    lines = [f"{backbone}: {torch.cuda.get_device_name(0)}, dtype {args.dtype}, {args.steps} steps, "
             f"object {outcome.rows[0]['object']}"]
    for name, cd in (("prior", outcome.prior_rows[0]["cd"]), ("ours", outcome.rows[0]["cd"])):
        steps = timer.steps[name]
        lines.append(f"  {name:6s} CD x1e3 {cd:.3f}  step median {statistics.median(steps):.3f} s, first "
                     f"{steps[0]:.3f} s, total {sum(steps):.1f} s  peak GPU memory {timer.peak_gib[name]:.2f} GiB")
        lines.append("         per step (s): " + " ".join(f"{s:.3f}" for s in steps))
    return lines


def parse(argv: list[str]) -> argparse.Namespace:
    """Command-line arguments (at least one checkpoint folder)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name in BACKBONES:
        parser.add_argument(f"--{name}", metavar="DIR", help=f"the {name} checkpoint folder (docs/gpu.md)")
    parser.add_argument("--dtype", default="float16", choices=("float16", "bfloat16", "float32"))
    parser.add_argument("--steps", type=int, default=25)
    parser.add_argument("--outputs", type=Path, help="where the runs write (default: a new temporary folder)")
    args = parser.parse_args(argv)
    if not any(getattr(args, name) for name in BACKBONES):
        parser.error("give at least one checkpoint folder: --sam3d DIR and/or --trellis DIR")
    return args


def main(argv: list[str] | None = None) -> int:
    """Check every given backbone; 0 when all ran, 1 when any could not."""
    args = parse(sys.argv[1:] if argv is None else argv)
    outputs = args.outputs or Path(tempfile.mkdtemp(prefix="obsguide-gpu-check-"))
    failed = False
    for backbone in BACKBONES:
        folder = getattr(args, backbone)
        if not folder:
            continue
        try:
            print("\n".join(check(backbone, folder, args, outputs)), flush=True)
        except (ValueError, FileNotFoundError, RuntimeError, ImportError) as exc:
            print(f"{backbone}: cannot run: {exc}", file=sys.stderr)
            failed = True
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
