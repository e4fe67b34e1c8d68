"""`python -m pipeline.report table=...`: tables regenerated from the tracked MLflow runs.

Reads the finished child runs of an experiment and keeps, per row, the latest finished run
of each benchmark seed (`seed`: views, noise and scoring samples). A row run with one seed
shows its values; a row run with several (`seed=0,1,2 -m` added to any sweep) shows the mean
and the sample standard deviation over its seeds. Writes Markdown, LaTeX (booktabs, best mean
in bold) and CSV under outputs/tables/, plus a PNG plot, and prints the Markdown. Rows
without a finished run say so.
"""
from __future__ import annotations

import csv
import io
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import hydra
from omegaconf import DictConfig, OmegaConf

from pipeline.cache import atomic_write_text
from pipeline.config import CONF_DIR
from pipeline.validate import bad_input_exits

if TYPE_CHECKING:
    import pandas

LOWER_IS_BETTER = {"cd": True, "sd": True, "perceptual": True, "iou": False}
CAPTION_PARAMS = ("score.num_points", "render.novel_views", "render.novel_min_angle")
SEED = "params.seed"
ENSEMBLE = "params.sampler.ensemble"


def levels() -> list[str]:
    """Observability levels in increasing number of views (the observability group's options)."""
    options = [OmegaConf.load(p) for p in sorted((CONF_DIR / "observability").glob("*.yaml"))]
    return [o.name for o in sorted(options, key=lambda o: o.num_views)]


NOT_SHOWN = "—"
"""A cell the table leaves out by design (the single-view prior at several views)."""


@dataclass
class Cell:
    """One metric: its mean over the row's seeds (None when the run is missing, or when ``shown``
    is false: left out by design), the sample standard deviation when ``seeds`` > 1."""

    value: float | None
    shown: bool = True
    spread: float | None = None
    seeds: int = 1

    def fmt(self) -> str:
        """Three significant digits (then ' ± ' and the spread's two), '—' for a cell left out
        by design, or 'missing'."""
        if not self.shown:
            return NOT_SHOWN
        if self.value is None or not math.isfinite(self.value):
            return "missing"
        text = f"{self.value:.3g}" if abs(self.value) < 1000 else f"{self.value:.0f}"
        return text if self.spread is None else f"{text} ± {self.spread:.2g}"


def latest_runs(uri: str, experiment: str) -> pandas.DataFrame:
    """Finished job runs of an experiment, newest first."""
    from pipeline.tracking import find_runs

    frame = find_runs(uri, experiment, finished_only=True)
    if frame.empty:
        return frame
    kind = frame.get("tags.obsguide.kind")
    if kind is not None:
        frame = frame[kind == "job"]
    return frame.sort_values("start_time", ascending=False)


def perceptual_column(frame: pandas.DataFrame) -> str:
    """Real LPIPS when any run has it, else the shipped ST-LPIPS."""
    for name in ("metrics.lpips", "metrics.stlpips_vgg", "metrics.stlpips_alex"):
        if name in frame.columns and frame[name].notna().any():
            return name
    return "metrics.lpips"


def latest_per_seed(frame: pandas.DataFrame) -> list[dict]:
    """The newest run of each seed in ``frame`` (ordered newest first), newest first; frames
    without a seed column count as one seed."""
    if SEED not in frame.columns:
        return [frame.iloc[0].to_dict()] if not frame.empty else []
    return [run.to_dict() for _, run in frame.drop_duplicates(SEED, keep="first").iterrows()]


def _pick(frame, **params) -> list[dict]:
    """The runs of one row (``params`` all equal), the newest of each seed."""
    sel = frame
    for k, v in params.items():
        col = f"params.{k}"
        if col not in sel.columns:
            return []
        sel = sel[sel[col] == str(v)]
    return latest_per_seed(sel)


def _cell(values: list[float]) -> Cell:
    """Mean and, over several seeds, sample standard deviation of one metric's finite values."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return Cell(None)
    if len(finite) == 1:
        return Cell(finite[0])
    return Cell(statistics.mean(finite), spread=statistics.stdev(finite), seeds=len(finite))


def _values(runs: list[dict], perceptual: str) -> dict[str, Cell]:
    """The row's cells: each metric over its runs (one per seed)."""
    cols = {"cd": "metrics.cd", "sd": "metrics.sd", "perceptual": perceptual, "iou": "metrics.iou"}
    return {k: _cell([float(r[c]) for r in runs if r.get(c) is not None]) for k, c in cols.items()}


def _best(table: dict, metric: str) -> float | None:
    """Best value of one column (direction from the metric's base name)."""
    vals = [r["cells"][metric].value for r in table["rows"]]
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return None
    return min(vals) if LOWER_IS_BETTER[metric.split(".")[-1]] else max(vals)


def _tex_cell(cell: Cell, best: float | None) -> str:
    text = cell.fmt()
    if text in ("missing", NOT_SHOWN):
        return "--"
    text = text.replace(" ± ", " $\\pm$ ")
    return f"\\textbf{{{text}}}" if best is not None and cell.value == best else text


def rows_table(frame: pandas.DataFrame, perceptual: str, spec: DictConfig) -> dict:
    """A table of named rows (``spec.rows``: id = the runs' ablation_row param, md / tex labels,
    and the paper's CD / LPIPS alongside when the spec gives them)."""
    rows, used = [], []
    for row in spec.rows:
        runs = _pick(frame, ablation_row=row.id)
        used += runs
        entry = {"label": row.md, "tex": row.tex, "cells": _values(runs, perceptual), "found": bool(runs)}
        if "paper_cd" in row:
            entry["paper"] = {"cd": row.paper_cd, "lpips": row.paper_lpips}
        rows.append(entry)
    return {"rows": rows, "metrics": ["cd", "sd", "perceptual", "iou"], "runs": used}


def table1(frame: pandas.DataFrame, perceptual: str, spec: DictConfig) -> dict:
    """Methods x observability levels; the single-view prior at one level only (as the paper)."""
    rows, used, level_names = [], [], levels()
    for method in spec.methods:
        cells = {}
        for level in level_names:
            if method.name == "prior" and level != spec.single_view_only_at:
                cells.update({f"{level}.{k}": Cell(None, shown=False) for k in _values([], perceptual)})
                continue
            runs = _pick(frame, **{"method.name": method.name, "observability.name": level})
            used += runs
            for k, c in _values(runs, perceptual).items():
                cells[f"{level}.{k}"] = c
        rows.append({"label": method.label, "tex": method.label, "cells": cells, "found": True})
    return {"rows": rows, "metrics": [f"{lv}.{k}" for lv in level_names for k in ("cd", "sd", "perceptual")],
            "runs": used}


def _unswept_label(runs: list[dict]) -> str:
    """The label of a sweep's only row: its seeds when it has several, else its run's name."""
    if len(runs) > 1:
        return "seeds " + ", ".join(sorted((str(r[SEED]) for r in runs), key=_num))
    return runs[0].get("tags.mlflow.runName", "run")


def sweep_table(frame: pandas.DataFrame, perceptual: str, spec: DictConfig | None = None) -> dict:
    """Any sweep: one row per distinct combination of the swept knobs other than the seed (the
    newest run of each seed)."""
    param_cols = [c for c in frame.columns if c.startswith("params.") and not c.startswith("params.sweep.")
                  and c != SEED and frame[c].nunique(dropna=True) > 1]
    idents = [tuple(str(v) for v in values) for values in frame[param_cols].itertuples(index=False)]
    rows, used = [], []
    for ident in dict.fromkeys(idents):
        runs = latest_per_seed(frame[[i == ident for i in idents]])
        used += runs
        label = ", ".join(f"{c[7:]}={v}" for c, v in zip(param_cols, ident)) or _unswept_label(runs)
        rows.append({"label": label, "tex": label.replace("_", "\\_"), "cells": _values(runs, perceptual),
                     "found": True, "sort": ident})
    rows.sort(key=lambda r: tuple(_num(v) for v in r["sort"]))
    return {"rows": rows, "metrics": ["cd", "sd", "perceptual", "iou"], "knobs": [c[7:] for c in param_cols],
            "runs": used}


def _num(v: str):
    try:
        return (0, float(v))
    except ValueError:
        return (1, v)


def _header(metric: str, perceptual_name: str) -> str:
    """Column title with the metric's direction (CD/SD x 1e3, lower is better)."""
    level, _, base = metric.rpartition(".")
    names = {"cd": "CD x1e3 ↓", "sd": "SD x1e3 ↓", "perceptual": f"{perceptual_name} ↓", "iou": "IoU ↑"}
    return f"{level} {names[base]}".strip()


def to_markdown(name: str, table: dict, perceptual_name: str) -> str:
    """A Markdown table; Table 2 also shows the paper's CD and LPIPS (SAM 3D, GSO-30)."""
    metrics = table["metrics"]
    paper = any("paper" in r for r in table["rows"])
    head = ["row"] + [_header(m, perceptual_name) for m in metrics]
    if paper:
        head += ["paper CD", "paper LPIPS"]
    lines = [f"**{name}**", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table["rows"]:
        cells = [r["cells"][m].fmt() for m in metrics]
        if paper:
            cells += [str(r["paper"]["cd"]), str(r["paper"]["lpips"])]
        lines.append("| " + " | ".join([r["label"]] + cells) + " |")
    lines += ["", table.get("caption", "")]
    return "\n".join(lines) + "\n"


def to_latex(name: str, table: dict, perceptual_name: str) -> str:
    """booktabs LaTeX with the best value of each column in bold."""
    metrics = table["metrics"]
    best = {m: _best(table, m) for m in metrics}
    head = " & ".join(_header(m, perceptual_name).replace("_", "\\_").replace("↓", "$\\downarrow$").replace("↑", "$\\uparrow$")
                      for m in metrics)
    body = [" & ".join([r["tex"]] + [_tex_cell(r["cells"][m], best[m]) for m in metrics]) + " \\\\" for r in table["rows"]]
    caption = table.get("caption", "").replace("_", "\\_").replace(">=", "$\\geq$").replace("±", "$\\pm$")
    return "\n".join(["\\begin{table}[t]", "\\centering", f"\\caption{{{name}: {caption}}}",
                      f"\\begin{{tabular}}{{l{'c' * len(metrics)}}}", "\\toprule", f"Row & {head} \\\\", "\\midrule",
                      *body, "\\bottomrule", "\\end{tabular}", "\\end{table}"]) + "\n"


def _seed_counts(table: dict) -> list[int]:
    """Per row, how many seeds its cells average (1 for a row of one run or none)."""
    return [max((c.seeds for c in r["cells"].values()), default=1) for r in table["rows"]]


def to_csv(table: dict) -> str:
    """CSV with one column per metric (the mean; empty when missing); when a row averages
    several seeds, also each metric's sample standard deviation (``<metric>_std``) and ``seeds``."""
    metrics, counts = table["metrics"], _seed_counts(table)
    spread = max(counts, default=1) > 1
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["row"] + metrics + ([f"{m}_std" for m in metrics] + ["seeds"] if spread else []))
    for r, n in zip(table["rows"], counts):
        cells = [r["cells"][m] for m in metrics]
        line = [r["label"]] + ["" if c.value is None else c.value for c in cells]
        if spread:
            line += ["" if c.spread is None else c.spread for c in cells] + [n]
        w.writerow(line)
    return buf.getvalue()


def _column(table: dict, metric: str) -> tuple[list[float], list[float]]:
    """One metric's means (NaN where missing) and spreads (0 where one seed) down the rows."""
    cells = [r["cells"][metric] for r in table["rows"]]
    return [c.value or float("nan") for c in cells], [c.spread or 0.0 for c in cells]


def plot(table: dict, perceptual_name: str, path: Path) -> None:
    """CD and the perceptual metric per row (against the knob for one-knob sweeps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [r["label"] for r in table["rows"]]
    key_cd = "cd" if "cd" in table["metrics"] else "high.cd"
    key_p = "perceptual" if "perceptual" in table["metrics"] else "high.perceptual"
    (cd, cd_err), (pe, pe_err) = _column(table, key_cd), _column(table, key_p)
    fig, ax = plt.subplots(figsize=(max(6, len(labels) * 1.3), 4))
    x = range(len(labels))
    ax.errorbar(x, cd, yerr=cd_err, fmt="o-", color="tab:blue", capsize=3, label="CD x1e3")
    ax.set_ylabel("CD x1e3", color="tab:blue")
    ax2 = ax.twinx()
    ax2.errorbar(x, pe, yerr=pe_err, fmt="s--", color="tab:red", capsize=3, label=perceptual_name)
    ax2.set_ylabel(perceptual_name, color="tab:red")
    if any(cd_err) or any(pe_err):
        ax.set_title("error bars: sample standard deviation over benchmark seeds", fontsize=9)
    ax.set_xticks(list(x))
    ax.set_xticklabels(labels, rotation=20, ha="right", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def caption(template: str, frame: pandas.DataFrame, perceptual_name: str) -> str:
    """The caption filled with the runs' own settings ("mixed" where runs differ)."""
    values = {}
    for key in CAPTION_PARAMS:
        column = frame.get(f"params.{key}")
        found = sorted(set(column.dropna())) if column is not None else []
        values[key.split(".")[-1]] = found[0] if len(found) == 1 else ("mixed" if found else "unrecorded")
    return template.format(perceptual=perceptual_name, **values)


def seeds_sentence(table: dict, frame: pandas.DataFrame) -> str:
    """How the cells aggregate seeds, when some row ran more than one (else nothing)."""
    counts = {n for n, r in zip(_seed_counts(table), table["rows"]) if r["found"]}
    if max(counts, default=1) < 2:
        return ""
    seeds = ", ".join(sorted(set(frame[SEED].dropna()), key=_num))
    over = f"{counts.pop()} benchmark seeds" if len(counts) == 1 else "each row's benchmark seeds (no spread: one seed)"
    return f" Mean ± sample standard deviation over {over} (seed = {seeds})."


def ensemble_sentence(runs: list[dict]) -> str:
    """What the table's runs' shapes are when some are ensembles (``sampler.ensemble`` > 1; runs
    that did not record it were single samples), and a warning when they mix sizes (else nothing)."""
    values = [run.get(ENSEMBLE) for run in runs]
    sizes = sorted({1 if value is None or value != value else int(value) for value in values} or {1})
    if sizes == [1]:
        return ""
    if len(sizes) == 1:
        return (f" Each shape is the mean occupancy of an ensemble of {sizes[0]} samples (sampler.ensemble), "
                "the prior's too.")
    return (f" The runs mix ensemble sizes ({', '.join(map(str, sizes))} samples; sampler.ensemble): "
            "their cells are not comparable.")


def ablations() -> list[str]:
    """The named sweeps (the ablation group's options, conf/ablation/)."""
    return sorted(p.stem for p in (CONF_DIR / "ablation").glob("*.yaml"))


def table_name(cfg: DictConfig) -> str:
    """The table to build: ``table`` when given; else, with ``experiment`` given, the table of
    that name (an own sweep's experiment: its runs grouped by what they vary; before, Table 2's
    rows were built from it, every cell missing); else Table 2."""
    if cfg.table:
        return str(cfg.table)
    return str(cfg.experiment) if cfg.experiment else "table2"


def table_experiment(cfg: DictConfig) -> str:
    """The MLflow experiment a table reads: ``experiment`` when given, else the one the
    ablation of the table's name writes to (its ``tracking.experiment``), so that a report and
    the sweep that fills it cannot disagree. Any other name is refused, listing the choices."""
    if cfg.experiment:
        return cfg.experiment
    name = table_name(cfg)
    path = CONF_DIR / "ablation" / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown table {name!r}: choose one of {', '.join(ablations())} (the sweep "
                         "`python -m pipeline +ablation=<name> -m` fills it), or name any other sweep's MLflow "
                         "experiment with experiment=<name>")
    return OmegaConf.load(path).tracking.experiment


def no_runs_message(uri: str, experiment: str, ablation: str | None) -> str:
    """What to run (the ablation that fills the experiment, when known) and which experiments
    the store does hold, when an experiment has no finished run."""
    from pipeline.tracking import experiment_names

    held = experiment_names(uri)
    where = f"experiments with runs there: {', '.join(held)}" if held else "the store holds no runs"
    sweep = f"python -m pipeline +ablation={ablation} -m" if ablation else "its sweep"
    return f"no finished runs in MLflow experiment '{experiment}' at {uri}; run {sweep} first ({where})"


def finished_runs(uri: str, experiment: str, table_name: str, cfg: DictConfig) -> pandas.DataFrame:
    """The experiment's finished job runs, newest first; ValueError saying what to run when it has none."""
    frame = latest_runs(uri, experiment)
    if frame.empty:
        raise ValueError(no_runs_message(uri, experiment, None if cfg.experiment else table_name))
    return frame


def build(table_name: str, frame: pandas.DataFrame, cfg: DictConfig) -> tuple[dict, str]:
    """The table structure (with its caption) and the perceptual metric's display name."""
    col = perceptual_column(frame)
    name = col.split(".", 1)[1]
    spec = cfg.tables.get(table_name)
    builder = table1 if table_name == "table1" else rows_table if spec is not None and "rows" in spec else sweep_table
    table = builder(frame, col, spec)
    table["caption"] = caption(cfg.caption, frame, name) + seeds_sentence(table, frame) + ensemble_sentence(table["runs"])
    return table, name


def write_all(table_name: str, table: dict, perceptual_name: str, out_dir: Path, stem: str | None = None) -> str:
    """Write <stem>.{md,tex,csv,png} (stem: the table's name unless given); return the Markdown."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = stem or table_name
    md = to_markdown(table_name, table, perceptual_name)
    atomic_write_text(out_dir / f"{stem}.md", md)
    atomic_write_text(out_dir / f"{stem}.tex", to_latex(table_name, table, perceptual_name))
    atomic_write_text(out_dir / f"{stem}.csv", to_csv(table))
    plot(table, perceptual_name, out_dir / f"{stem}.png")
    return md


@hydra.main(config_path="../conf", config_name="report", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Regenerate one table from MLflow and print it; a table it cannot build (an unknown
    name, no store, no finished run) ends it with one `error:` line and exit 2."""
    from pipeline.tracking import check_store_exists, resolve_tracking_uri

    uri = resolve_tracking_uri(cfg.tracking.uri, cfg.paths.outputs, create=False)
    name = table_name(cfg)
    with bad_input_exits():
        experiment = table_experiment(cfg)
        check_store_exists(uri)
        frame = finished_runs(uri, experiment, name, cfg)
    table, perceptual = build(name, frame, cfg)
    stem = cfg.experiment or name
    md = write_all(name, table, perceptual, Path(cfg.paths.tables), stem)
    print(md)
    print(f"written to {cfg.paths.tables}/{stem}.{{md,tex,csv,png}}")


if __name__ == "__main__":
    main()
