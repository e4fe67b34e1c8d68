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
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

import stages.methods.base as method_base  # noqa: E402
from stages.methods.sampler import euler_sample  # noqa: E402

if TYPE_CHECKING:
    from omegaconf import DictConfig

    from stages.backbones.base import Latent
    from stages.methods.sampler import StepHook, VelocityFn

BACKBONES = ("sam3d", "trellis")


class StepTimer:
    """Times every Euler step and, on CUDA, the peak GPU memory of every sampling run, by method."""

    def __init__(self, cuda: bool = True) -> None:
        """``cuda``: synchronise around each step and record peak GPU memory (off: CPU wall time only)."""
        self.cuda = cuda
        self.steps: dict[str, list[float]] = {}
        self.peak_gib: dict[str, float] = {}

    def _synchronise(self) -> None:
        """Wait for the GPU's queued work, so that a step's time is its own."""
        if self.cuda:
            torch.cuda.synchronize()

    def sample(self, velocity_fn: VelocityFn, x: Latent, grid: torch.Tensor, start_index: int = 0,
               progress: bool = True, desc: str = "sampling", after_step: StepHook | None = None) -> Latent:
        """``euler_sample`` (same signature) with each step's velocity timed."""
        def timed(x: Latent, t: torch.Tensor, step: int) -> Latent:
            self._synchronise()
            start = time.perf_counter()
            out = velocity_fn(x, t, step)
            self._synchronise()
            self.steps.setdefault(desc, []).append(time.perf_counter() - start)
            return out

        if self.cuda:
            torch.cuda.reset_peak_memory_stats()
        out = euler_sample(timed, x, grid, start_index, progress, desc=desc, after_step=after_step)
        if self.cuda:
            self.peak_gib[desc] = max(self.peak_gib.get(desc, 0.0), torch.cuda.max_memory_allocated() / 2 ** 30)
        return out


@contextmanager
def timing(timer: StepTimer) -> Iterator[StepTimer]:
    """The methods' sampler replaced by ``timer.sample`` while the block runs, restored after."""
    original = method_base.euler_sample
    method_base.euler_sample = timer.sample
    try:
        yield timer
    finally:
        method_base.euler_sample = original


def compose(backbone: str, folder: str, args: argparse.Namespace, outputs: Path, device: str = "cuda",
            extra: Sequence[str] = ()) -> DictConfig:
    """The experiment's config: one synthetic30 object, ``ours`` and its prior, no tracking
    (``extra`` overrides after these: the CPU test's tiny instances)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from pipeline.config import CONF_DIR

    overrides = [f"backbone={backbone}", f"backbone.weights={folder}", f"backbone.device={device}",
                 f"backbone.dtype={args.dtype}", "dataset=synthetic30", "dataset.num_objects=1", "method=ours",
                 f"sampler.steps={args.steps}", "tracking.enabled=false", f"paths.outputs={outputs / backbone}",
                 *extra]
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return hydra_compose("config", overrides=overrides)


def check(backbone: str, folder: str, args: argparse.Namespace, outputs: Path, device: str = "cuda",
          extra: Sequence[str] = ()) -> list[str]:
    """Run one backbone; the report lines (on a device other than CUDA, without GPU memory)."""
    from pipeline.experiment import Experiment

    cuda = device == "cuda"
    with timing(StepTimer(cuda)) as timer:
        experiment = Experiment(compose(backbone, folder, args, outputs, device, extra), progress=False)
        outcome = experiment.run()
    where = torch.cuda.get_device_name(0) if cuda else device
    lines = [f"{backbone}: {where}, dtype {args.dtype}, {args.steps} steps, object {outcome.rows[0]['object']}"]
    for name, cd in (("prior", outcome.prior_rows[0]["cd"]), ("ours", outcome.rows[0]["cd"])):
        steps = timer.steps[name]
        memory = f"  peak GPU memory {timer.peak_gib[name]:.2f} GiB" if cuda else ""
        lines.append(f"  {name:6s} CD x1e3 {cd:.3f}  step median {statistics.median(steps):.3f} s, first "
                     f"{steps[0]:.3f} s, total {sum(steps):.1f} s{memory}")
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
