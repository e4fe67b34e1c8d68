"""`python -m pipeline.report table=...`: tables regenerated from the tracked MLflow runs.

Reads the finished child runs of an experiment, keeps the latest finished run per row,
and writes Markdown, LaTeX (booktabs, best in bold) and CSV under outputs/tables/, plus a
PNG plot, and prints the Markdown. Rows without a finished run say so.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from pipeline.cache import atomic_write_text
from pipeline.config import CONF_DIR

LOWER_IS_BETTER = {"cd": True, "sd": True, "perceptual": True, "iou": False}
CAPTION_PARAMS = ("score.num_points", "render.novel_views", "render.novel_min_angle")


def levels() -> list[str]:
    """Observability levels in increasing number of views (the observability group's options)."""
    options = [OmegaConf.load(p) for p in sorted((CONF_DIR / "observability").glob("*.yaml"))]
    return [o.name for o in sorted(options, key=lambda o: o.num_views)]


NOT_SHOWN = "—"
"""A cell the table leaves out by design (the single-view prior at several views)."""


@dataclass
class Cell:
    """One metric value (None when the run is missing, or when ``shown`` is false: left out by
    design)."""

    value: float | None
    shown: bool = True

    def fmt(self) -> str:
        """Three significant digits, '—' for a cell left out by design, or 'missing'."""
        if not self.shown:
            return NOT_SHOWN
        if self.value is None or not math.isfinite(self.value):
            return "missing"
        return f"{self.value:.3g}" if abs(self.value) < 1000 else f"{self.value:.0f}"


def latest_runs(uri: str, experiment: str):
    """Finished job runs of an experiment, newest first."""
    from pipeline.tracking import find_runs

    frame = find_runs(uri, experiment, finished_only=True)
    if frame.empty:
        return frame
    kind = frame.get("tags.obsguide.kind")
    if kind is not None:
        frame = frame[kind == "job"]
    return frame.sort_values("start_time", ascending=False)


def perceptual_column(frame) -> str:
    """Real LPIPS when any run has it, else the shipped ST-LPIPS."""
    for name in ("metrics.lpips", "metrics.stlpips_vgg", "metrics.stlpips_alex"):
        if name in frame.columns and frame[name].notna().any():
            return name
    return "metrics.lpips"


def _pick(frame, **params) -> dict | None:
    sel = frame
    for k, v in params.items():
        col = f"params.{k}"
        if col not in sel.columns:
            return None
        sel = sel[sel[col] == str(v)]
    return None if sel.empty else sel.iloc[0].to_dict()


def _values(run: dict | None, perceptual: str) -> dict[str, Cell]:
    cols = {"cd": "metrics.cd", "sd": "metrics.sd", "perceptual": perceptual, "iou": "metrics.iou"}
    return {k: Cell(None if run is None or c not in run or run[c] is None else float(run[c])) for k, c in cols.items()}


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
    return f"\\textbf{{{text}}}" if best is not None and cell.value == best else text


def rows_table(frame, perceptual: str, spec: DictConfig) -> dict:
    """A table of named rows (``spec.rows``: id = the runs' ablation_row param, md / tex labels,
    and the paper's CD / LPIPS alongside when the spec gives them)."""
    rows = []
    for row in spec.rows:
        run = _pick(frame, ablation_row=row.id)
        entry = {"label": row.md, "tex": row.tex, "cells": _values(run, perceptual), "found": run is not None}
        if "paper_cd" in row:
            entry["paper"] = {"cd": row.paper_cd, "lpips": row.paper_lpips}
        rows.append(entry)
    return {"rows": rows, "metrics": ["cd", "sd", "perceptual", "iou"]}


def table1(frame, perceptual: str, spec: DictConfig) -> dict:
    """Methods x observability levels; the single-view prior at one level only (as the paper)."""
    rows, level_names = [], levels()
    for method in spec.methods:
        cells = {}
        for level in level_names:
            if method.name == "prior" and level != spec.single_view_only_at:
                cells.update({f"{level}.{k}": Cell(None, shown=False) for k in _values(None, perceptual)})
                continue
            run = _pick(frame, **{"method.name": method.name, "observability.name": level})
            for k, c in _values(run, perceptual).items():
                cells[f"{level}.{k}"] = c
        rows.append({"label": method.label, "tex": method.label, "cells": cells, "found": True})
    return {"rows": rows, "metrics": [f"{lv}.{k}" for lv in level_names for k in ("cd", "sd", "perceptual")]}


def sweep_table(frame, perceptual: str, spec: DictConfig | None = None) -> dict:
    """Any sweep: one row per distinct combination of the swept knobs (latest run each)."""
    param_cols = [c for c in frame.columns if c.startswith("params.") and not c.startswith("params.sweep.")
                  and frame[c].nunique(dropna=True) > 1]
    rows, seen = [], set()
    for _, run in frame.iterrows():
        ident = tuple(str(run[c]) for c in param_cols)
        if ident in seen:
            continue
        seen.add(ident)
        label = ", ".join(f"{c[7:]}={v}" for c, v in zip(param_cols, ident)) or run.get("tags.mlflow.runName", "run")
        rows.append({"label": label, "tex": label.replace("_", "\\_"), "cells": _values(run.to_dict(), perceptual), "found": True,
                     "sort": ident})
    rows.sort(key=lambda r: tuple(_num(v) for v in r["sort"]))
    return {"rows": rows, "metrics": ["cd", "sd", "perceptual", "iou"], "knobs": [c[7:] for c in param_cols]}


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
    caption = table.get("caption", "").replace("_", "\\_").replace(">=", "$\\geq$")
    return "\n".join(["\\begin{table}[t]", "\\centering", f"\\caption{{{name}: {caption}}}",
                      f"\\begin{{tabular}}{{l{'c' * len(metrics)}}}", "\\toprule", f"Row & {head} \\\\", "\\midrule",
                      *body, "\\bottomrule", "\\end{tabular}", "\\end{table}"]) + "\n"


def to_csv(table: dict) -> str:
    """CSV with one column per metric (empty when missing)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["row"] + table["metrics"])
    for r in table["rows"]:
        w.writerow([r["label"]] + ["" if r["cells"][m].value is None else r["cells"][m].value for m in table["metrics"]])
    return buf.getvalue()


def plot(table: dict, perceptual_name: str, path: Path) -> None:
    """CD and the perceptual metric per row (against the knob for one-knob sweeps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [r["label"] for r in table["rows"]]
    key_cd = "cd" if "cd" in table["metrics"] else "high.cd"
    key_p = "perceptual" if "perceptual" in table["metrics"] else "high.perceptual"
    cd = [r["cells"][key_cd].value or float("nan") for r in table["rows"]]
    pe = [r["cells"][key_p].value or float("nan") for r in table["rows"]]
    fig, ax = plt.subplots(figsize=(max(6, len(labels) * 1.3), 4))
    x = range(len(labels))
    ax.plot(x, cd, "o-", color="tab:blue", label="CD x1e3")
    ax.set_ylabel("CD x1e3", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(x, pe, "s--", color="tab:red", label=perceptual_name)
    ax2.set_ylabel(perceptual_name, color="tab:red")
    ax.set_xticks(list(x))
    ax.set_xticklabels(labels, rotation=20, ha="right", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def caption(template: str, frame, perceptual_name: str) -> str:
    """The caption filled with the runs' own settings ("mixed" where runs differ)."""
    values = {}
    for key in CAPTION_PARAMS:
        column = frame.get(f"params.{key}")
        found = sorted(set(column.dropna())) if column is not None else []
        values[key.split(".")[-1]] = found[0] if len(found) == 1 else ("mixed" if found else "unrecorded")
    return template.format(perceptual=perceptual_name, **values)


def build(table_name: str, uri: str, experiment: str, cfg: DictConfig) -> tuple[dict, str]:
    """The table structure (with its caption) and the perceptual metric's display name."""
    frame = latest_runs(uri, experiment)
    if frame.empty:
        raise SystemExit(f"no finished runs in MLflow experiment '{experiment}' at {uri}; run the sweep first "
                         f"(python -m pipeline +ablation={table_name} -m)")
    col = perceptual_column(frame)
    name = col.split(".", 1)[1]
    spec = cfg.tables.get(table_name)
    builder = table1 if table_name == "table1" else rows_table if spec is not None and "rows" in spec else sweep_table
    table = builder(frame, col, spec)
    table["caption"] = caption(cfg.caption, frame, name)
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
    """Regenerate one table from MLflow and print it."""
    from pipeline.tracking import resolve_tracking_uri

    uri = resolve_tracking_uri(cfg.tracking.uri, cfg.paths.outputs)
    experiment = cfg.experiment or (cfg.table if cfg.table in cfg.tables else f"ablation_{cfg.table}")
    table, perceptual = build(cfg.table, uri, experiment, cfg)
    stem = cfg.experiment or cfg.table
    md = write_all(cfg.table, table, perceptual, Path(cfg.paths.tables), stem)
    print(md)
    print(f"written to {cfg.paths.tables}/{stem}.{{md,tex,csv,png}}")


if __name__ == "__main__":
    main()
