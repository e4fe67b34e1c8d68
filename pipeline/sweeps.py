"""What a sweep varies, and how its runs are named and compared in the MLflow UI.

A sweep's swept keys are the overrides with several values (``guidance.lambda_g=64,2048`` on
the command line) and the keys of ``hydra.sweeper.params`` (ablation files). The parent run is
named after the sweep (``tracking.sweep_name``, else the swept keys joined by " x "), its
description lists the grid and the command line, and each child is named by its own values of
the swept keys only (``lambda_g=64, through_network=false``): never by paths, tracking or
debug settings. The parent's comparison: one row per child with its swept values and main
metrics (CSV, Markdown, an MLflow table) and a plot of CD against each swept key. A sweep over
``seed`` (benchmark seeds: views, noise and scoring samples, not a setting) also gets one row per
setting, each metric's mean and sample standard deviation over its finished seeds, and the plot
shows those means with the spread as error bars.
"""
from __future__ import annotations

import csv
import io
import math
import statistics
from pathlib import Path
from typing import Any, Iterable

from omegaconf import DictConfig, OmegaConf

IGNORED_ROOTS = ("paths", "tracking", "hydra", "debug")
MAIN_METRICS = ("cd", "sd", "iou", "lpips", "stlpips_alex", "stlpips_vgg", "prior_cd")


def _parse(overrides: Iterable[str]):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create().parse_overrides(list(overrides))


def _root(key: str) -> str:
    return key.lstrip("+~").split(".")[0].split("/")[0]


def swept_keys(config: DictConfig) -> list[str]:
    """The keys a multirun varies, in order (command-line sweeps, then hydra.sweeper.params)."""
    task = OmegaConf.select(config, "hydra.overrides.task", default=[]) or []
    keys = [o.get_key_element() for o in _parse(task) if o.is_sweep_override()]
    params = OmegaConf.select(config, "hydra.sweeper.params", default=None) or {}
    keys += [k for k in params if k not in keys]
    return [k for k in keys if _root(k) not in IGNORED_ROOTS]


def sweep_jobs(config: DictConfig) -> list[list[str]]:
    """Every job's overrides, in launch order, as Hydra's basic sweeper expands them: the keys of
    ``hydra.sweeper.params`` and then the command line's overrides, sweeps as a grid."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

    params = OmegaConf.select(config, "hydra.sweeper.params", default=None) or {}
    task = OmegaConf.select(config, "hydra.overrides.task", default=[]) or []
    lines = [f"{key}={value}" for key, value in params.items()] + list(task)
    return [list(job) for batch in BasicSweeper.split_arguments(_parse(lines), None) for job in batch]


def sweep_grid(config: DictConfig) -> dict[str, str]:
    """Each swept key with the values it takes, as written."""
    task = OmegaConf.select(config, "hydra.overrides.task", default=[]) or []
    grid = {o.get_key_element(): o.input_line.split("=", 1)[1] for o in _parse(task) if o.is_sweep_override()}
    params = OmegaConf.select(config, "hydra.sweeper.params", default=None) or {}
    grid.update({k: str(v) for k, v in params.items() if k not in grid})
    return {k: v for k, v in grid.items() if _root(k) not in IGNORED_ROOTS}


def sweep_name(config: DictConfig) -> str:
    """``tracking.sweep_name``, else the swept keys joined by " x "."""
    return OmegaConf.select(config, "tracking.sweep_name", default=None) or " x ".join(swept_keys(config)) or "sweep"


def sweep_description(config: DictConfig) -> str:
    """Markdown for the parent run's description: the grid and the command line."""
    task = OmegaConf.select(config, "hydra.overrides.task", default=[]) or []
    lines = [f"Sweep **{sweep_name(config)}**", "", "| key | values |", "|---|---|"]
    lines += [f"| `{k}` | {v} |" for k, v in sweep_grid(config).items()]
    lines += ["", f"Command: `python -m pipeline {' '.join(task)} -m`"]
    return "\n".join(lines)


def param_key(key: str) -> str:
    """The MLflow param under which a child records its value of a swept key."""
    return "sweep." + key.lstrip("+~").replace("/", ".")


def _short_names(keys: list[str]) -> dict[str, str]:
    """Each key by its last component, unless two keys share it."""
    short = {k: k.lstrip("+~").split(".")[-1] for k in keys}
    clashes = {s for s in short.values() if list(short.values()).count(s) > 1}
    return {k: (k.lstrip("+~") if s in clashes else s) for k, s in short.items()}


def job_values(task_overrides: Iterable[str], keys: list[str]) -> dict[str, str]:
    """A job's own values of the swept keys (from its overrides; booleans as YAML writes them)."""
    values = {o.get_key_element(): o.input_line.split("=", 1)[1] for o in _parse(task_overrides)}
    return {k: {"True": "true", "False": "false"}.get(values[k], values[k]) for k in keys if k in values}


def job_name(task_overrides: Iterable[str], keys: list[str] | None) -> str:
    """A child's run name: its values of the swept keys; for a single run (``keys`` None), its
    overrides without paths, tracking, debug or Hydra settings; "default" when nothing is left."""
    overrides = list(task_overrides)
    if keys:
        names = _short_names(keys)
        return ", ".join(f"{names[k]}={v}" for k, v in job_values(overrides, keys).items()) or "default"
    kept = [o for o in overrides if _root(o.split("=", 1)[0]) not in IGNORED_ROOTS]
    return ", ".join(kept) or "default"


def comparison_rows(children: list[Any], keys: list[str]) -> list[dict]:
    """One row per child run: name, status, its swept values (params, see param_key) and main metrics."""
    rows = []
    for run in children:
        row = {"run": run.info.run_name, "status": run.info.status}
        row.update({k.lstrip("+~"): run.data.params.get(param_key(k), "") for k in keys})
        row.update({m: run.data.metrics[m] for m in MAIN_METRICS if m in run.data.metrics})
        rows.append(row)
    return rows


SEED_KEY = "seed"


def seed_means(rows: list[dict], keys: list[str]) -> list[dict]:
    """One row per setting (the swept values other than ``seed``), in first-seen order: ``seeds``,
    how many finished runs it has, and each main metric's mean and, over two or more of them,
    ``<metric>_std`` (sample standard deviation). Unfinished runs are left out."""
    settings = [k.lstrip("+~") for k in keys if k.lstrip("+~") != SEED_KEY]
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        if row.get("status") == "FINISHED":
            groups.setdefault(tuple(row.get(k, "") for k in settings), []).append(row)
    means = []
    for values, group in groups.items():
        row = {"setting": ", ".join(f"{k}={v}" for k, v in zip(settings, values)) or "all", **dict(zip(settings, values)),
               "seeds": len(group)}
        for metric in MAIN_METRICS:
            found = [r[metric] for r in group if isinstance(r.get(metric), float) and math.isfinite(r[metric])]
            if found:
                row[metric] = statistics.mean(found)
                if len(found) > 1:
                    row[f"{metric}_std"] = statistics.stdev(found)
        means.append(row)
    return means


def rows_csv(rows: list[dict]) -> str:
    """The comparison as CSV."""
    columns = list(dict.fromkeys(c for r in rows for c in r))
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def _cell(value: Any, spread: Any = None) -> str:
    text = f"{value:.4g}" if isinstance(value, float) else str(value)
    return f"{text} ± {spread:.2g}" if isinstance(spread, float) else text


def rows_markdown(rows: list[dict], title: str) -> str:
    """The comparison as a Markdown table, best CD in bold; a metric's ``<metric>_std`` (seed
    means) is shown in its cell as ``mean ± std``."""
    columns = [c for c in dict.fromkeys(c for r in rows for c in r) if not c.endswith("_std")]
    finite = [r["cd"] for r in rows if isinstance(r.get("cd"), float) and math.isfinite(r["cd"])]
    best = min(finite) if finite else None
    lines = [f"**{title}**", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = [_cell(r.get(c, ""), r.get(f"{c}_std")) for c in columns]
        if best is not None and r.get("cd") == best:
            cells[columns.index("cd")] = f"**{cells[columns.index('cd')]}**"
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _numeric(values: list[str]) -> list[float] | None:
    try:
        return [float(v) for v in values]
    except ValueError:
        return None


def comparison_plot(rows: list[dict], keys: list[str], out: Path, metric: str = "cd") -> Path | None:
    """``metric`` against each swept key (one panel a key; other keys' values as separate lines;
    error bars where rows carry ``<metric>_std``, seed means)."""
    rows = [r for r in rows if isinstance(r.get(metric), float)]
    if not rows or not keys:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
        others = [k for k in keys if k != key]
        groups: dict[str, list[dict]] = {}
        key, others = key.lstrip("+~"), [k.lstrip("+~") for k in others]
        for r in rows:
            groups.setdefault(", ".join(f"{k}={r[k]}" for k in others), []).append(r)
        for label, group in groups.items():
            xs = [r[key] for r in group]
            numeric = _numeric(xs)
            order = sorted(range(len(group)), key=lambda i: numeric[i] if numeric else xs[i])
            ax.errorbar([numeric[i] if numeric else xs[i] for i in order], [group[i][metric] for i in order],
                        yerr=[group[i].get(f"{metric}_std", 0.0) for i in order], fmt="o-", capsize=3,
                        label=label or None)
        if (numeric := _numeric([r[key] for r in rows])) and min(numeric) > 0 and max(numeric) / min(numeric) > 20:
            ax.set_xscale("log")
        ax.set_xlabel(key)
        ax.set_ylabel(f"{metric} (lower is better)" if metric != "iou" else metric)
        if any(f"{metric}_std" in r for r in rows):
            ax.set_title("mean over benchmark seeds; bars: sample standard deviation", fontsize=8)
        if len(groups) > 1:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
