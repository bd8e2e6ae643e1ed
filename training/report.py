"""``fwm report RUN...``: the paper's Table 2 and the Hits@1-vs-eps figure from evaluated runs.

Each RUN is a training run evaluated by ``fwm evaluate`` (its ``metrics.json``; a path to a
metrics file works too). Runs are grouped by environment and configuration label (the
``--ablation`` of the run, named as in the paper). Every *member* of a run is one independently
seeded model, so the seeds of a row are all members of all its runs (e.g. four runs of one
member, or one run of four members); each cell is the mean and the 95 % Student-t confidence
interval half-width over those seeds.

**Table 2's RMSE is the per-coordinate RMSE of positions predicted along trajectories (t > 0)**:
the paper defines it as the root mean squared error of a decoder regressing each object's
``(x, y, z)``, i.e. the root of that decoder's mean squared error over objects and coordinates
(:mod:`training.metrics`); the per-object 3-D Euclidean RMSE (√3 × larger) is in the details.

Outputs in ``out``: ``table.md`` — per environment the paper's layout (Method | Training RMSE |
Training Hits@1 | Zero-Shot RMSE | Zero-Shot Hits@1), then the details (both RMSEs at t = 0 and
t > 0, in-hand accuracy and balanced accuracy; Hits@1, MRR, area under Hits@1-vs-eps, the
ensemble's Hits@1), Hits@1 per eps, per task, and the RMSE per object kind; ``table.json``
(the same numbers); ``hits_at_1_vs_eps.png`` — one row per environment, training tasks left,
zero-shot tasks right, mean with a shaded 95 % band per configuration, drawn with OpenCV.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sim.config import option, require
from training.metrics import mean_ci95

SPLITS = (("train", "Training"), ("zero_shot", "Zero-Shot"))
ROW_ORDER = ("fwm_ae", "fwm", "no_edge_actions", "one_gnn_layer", "no_rgb", "no_coordinates",
             "no_factorization")
"""Row order of Table 2 (baselines, ours, ablations)."""
COLORS = ((40, 40, 200), (200, 90, 30), (40, 150, 40), (150, 40, 150), (0, 140, 220),
          (120, 120, 120), (160, 160, 0))
"""BGR line colours, one per configuration in :data:`ROW_ORDER`."""


def load_metrics(paths: list[str | Path]) -> list[dict[str, Any]]:
    """``metrics.json`` of every run (a run directory or a metrics file), each once."""
    seen, out = set(), []
    for p in paths:
        p = Path(p)
        f = p / "metrics.json" if p.is_dir() else p
        require(f.is_file(), f"{str(p)!r} has no metrics.json; run fwm evaluate first")
        m = json.loads(f.read_text())
        if m["run"] not in seen:
            seen.add(m["run"])
            out.append(m)
    return out


SCALARS = ("rmse_per_coord_t0_cm", "rmse_per_coord_traj_cm", "rmse_euclid_t0_cm",
           "rmse_euclid_traj_cm", "in_hand_accuracy_t0", "in_hand_accuracy_traj",
           "in_hand_balanced_accuracy_t0", "in_hand_balanced_accuracy_traj", "hits_at_1", "mrr",
           "hits_at_1_auc", "ensemble_hits_at_1")
"""Per-member summary entries of ``metrics.json`` pooled into one cell each."""
BREAKDOWNS = (("hits_at_1_by_eps", "by_eps"), ("hits_at_1_by_task", "by_task"))
"""Summary entries ``{key: per-member values}`` and their names in the aggregate."""


def aggregate(metrics: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``{env: {ablation: {"label", "runs", "seeds", split: {metric: (mean, ci, n)}}}}``; a
    split also has ``by_eps``, ``by_task`` (Hits@1) and ``by_kind`` (``{kind: {rmse: stat}}``)."""
    pooled: dict[str, dict[str, dict[str, Any]]] = {}
    for m in metrics:
        row = pooled.setdefault(m["env"], {}).setdefault(
            m["ablation"], {"label": m["label"], "runs": [], "seeds": 0, "values": {}})
        row["runs"].append(m["run"])
        row["seeds"] += m["members"]
        for split, s in m["summary"].items():
            vals = row["values"].setdefault(split, {})
            for key in SCALARS:
                vals.setdefault(key, []).extend(s.get(key, []))
            for key, name in BREAKDOWNS:
                for k, v in s.get(key, {}).items():
                    vals.setdefault(name, {}).setdefault(k, []).extend(v)
            for kind, per in s.get("rmse_by_kind", {}).items():
                for k, v in per.items():
                    vals.setdefault("by_kind", {}).setdefault(kind, {}).setdefault(k, []).extend(v)
    out: dict[str, dict[str, Any]] = {}
    for env, rows in pooled.items():
        out[env] = {}
        for abl, row in rows.items():
            entry: dict[str, Any] = {"label": row["label"], "runs": row["runs"],
                                     "seeds": row["seeds"]}
            for split, vals in row["values"].items():
                cell = {k: _stat(vals[k]) for k in SCALARS}
                cell["by_eps"] = {e: _stat(v) for e, v in
                                  sorted(vals.get("by_eps", {}).items(), key=lambda x: float(x[0]))}
                cell["by_task"] = {t: _stat(v) for t, v in sorted(vals.get("by_task", {}).items())}
                cell["by_kind"] = {kind: {k: _stat(v) for k, v in per.items()}
                                   for kind, per in vals.get("by_kind", {}).items()}
                entry[split] = cell
            out[env][abl] = entry
    return out


def _stat(values: list[float]) -> list[float]:
    mean, ci = mean_ci95(values)
    return [mean, ci, sum(1 for v in values if v == v)]


def _ordered(rows: dict[str, Any]) -> list[str]:
    return [a for a in ROW_ORDER if a in rows] + sorted(a for a in rows if a not in ROW_ORDER)


def _cell(stat: list[float] | None, scale: float = 1.0, digits: int = 2) -> str:
    """``mean ± interval``; one seed has no interval, so it shows ``mean (n = 1)``."""
    if not stat or stat[2] == 0:
        return "–"
    if stat[2] == 1:
        return f"{stat[0] * scale:.{digits}f} (n = 1)"
    return f"{stat[0] * scale:.{digits}f} ± {stat[1] * scale:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |",
            "| --- | --- | " + " | ".join("---:" for _ in header[2:]) + " |",
            *("| " + " | ".join(r) + " |" for r in rows), ""]


def _split_rows(rows: dict[str, Any], cells) -> list[list[str]]:
    """``[label, split, *cells(split summary)]`` for every configuration and split present."""
    return [[rows[abl]["label"], name, *cells(rows[abl][split])]
            for abl in _ordered(rows) for split, name in SPLITS if rows[abl].get(split)]


def _breakdown(rows: dict[str, Any], part: str, scale: float, digits: int,
               key=lambda k: k) -> tuple[list[str], list[list[str]]]:
    """Columns (sorted by ``key``) and rows of one ``by_eps`` / ``by_task`` breakdown."""
    cols = sorted({c for r in rows.values() for split, _ in SPLITS
                   for c in r.get(split, {}).get(part, {})}, key=key)
    return cols, _split_rows(rows, lambda s: [_cell(s.get(part, {}).get(c), scale, digits)
                                              for c in cols])


POSITION_COLUMNS = (
    ("RMSE/coord t=0 (cm)", "rmse_per_coord_t0_cm", 1), ("RMSE/coord t>0 (cm)",
                                                         "rmse_per_coord_traj_cm", 1),
    ("RMSE 3-D t=0 (cm)", "rmse_euclid_t0_cm", 1), ("RMSE 3-D t>0 (cm)", "rmse_euclid_traj_cm", 1),
    ("In-hand acc. t=0 (%)", "in_hand_accuracy_t0", 100),
    ("In-hand acc. t>0 (%)", "in_hand_accuracy_traj", 100),
    ("In-hand bal. acc. t=0 (%)", "in_hand_balanced_accuracy_t0", 100),
    ("In-hand bal. acc. t>0 (%)", "in_hand_balanced_accuracy_traj", 100))
"""(header, summary key, scale) of the block-position details table."""
PAPER_LABEL = "paper: "
"""Label prefix of the paper's rows in the Table 2 layout."""
PAPER_TABLE2: dict[str, list[tuple[str, tuple[tuple[float, float], ...]]]] = {
    "cubes": [
        ("RPIN", ((20.0, 0.0), (0.0, 0.0), (21.7, 0.0), (0.0, 0.0))),
        ("C-SWM", ((11.39, 0.02), (0.0, 0.0), (9.15, 0.04), (0.0, 0.0))),
        ("FWM-AE", ((2.33, 0.48), (49.2, 13.4), (3.16, 1.04), (38.0, 19.1))),
        ("FWM (ours)", ((1.27, 0.33), (99.4, 0.3), (1.05, 0.18), (99.4, 0.2))),
        ("- No Edge Actions", ((1.44, 0.52), (98.0, 0.4), (1.47, 0.34), (98.9, 0.7))),
        ("- 1 GNN Layer", ((1.78, 0.17), (95.5, 1.8), (1.80, 0.12), (96.6, 1.1))),
        ("- No RGB", ((1.27, 0.43), (96.5, 1.4), (1.20, 0.62), (98.8, 0.4))),
        ("- No Coordinates", ((11.64, 1.08), (0.0, 0.0), (9.82, 4.11), (0.0, 0.0))),
        ("- No Factorization", ((10.19, 1.14), (0.0, 0.0), (8.39, 1.10), (0.0, 0.0))),
    ],
    "shapes": [
        ("FWM-AE", ((0.52, 0.32), (86.6, 19.0), (0.65, 0.37), (82.9, 21.0))),
        ("FWM (ours)", ((0.51, 0.10), (93.2, 5.4), (0.68, 0.11), (93.1, 5.1))),
        ("- No Edge Actions", ((0.66, 0.09), (80.9, 7.0), (0.83, 0.08), (83.0, 3.6))),
        ("- 1 GNN Layer", ((1.05, 0.07), (72.0, 7.2), (1.28, 0.10), (73.6, 5.1))),
        ("- No RGB", ((0.50, 0.27), (85.8, 6.0), (0.64, 0.27), (87.9, 3.6))),
        ("- No Coordinates", ((9.56, 0.97), (0.0, 0.0), (9.81, 0.95), (0.0, 0.0))),
        ("- No Factorization", ((6.19, 0.81), (0.0, 0.0), (6.79, 0.82), (0.0, 0.0))),
    ],
}
"""Table 2 of the paper: (RMSE cm, Hits@1 %) of training and zero-shot tasks, mean ± 95 %
interval over 4 seeds, in the paper's row order."""

RANKING_COLUMNS = (("Hits@1 (%)", "hits_at_1"), ("MRR (%)", "mrr"),
                   ("Area under Hits@1-vs-eps (%)", "hits_at_1_auc"),
                   ("Ensemble Hits@1 (%)", "ensemble_hits_at_1"))
"""(header, summary key) of the ranking details table (all in %)."""


def _main_table(rows: dict[str, Any], env: str) -> list[str]:
    """The paper's Table 2 layout for one environment, the paper's rows of ``env`` below."""
    lines = ["| Method | Training RMSE (cm) | Training Hits@1 (%) | Zero-Shot RMSE (cm) "
             "| Zero-Shot Hits@1 (%) |", "| --- | ---: | ---: | ---: | ---: |"]
    for abl in _ordered(rows):
        r = rows[abl]
        label = f"**{r['label']}**" if abl == "fwm" else r["label"]
        cells = []
        for split, _ in SPLITS:
            s = r.get(split, {})
            cells += [_cell(s.get("rmse_per_coord_traj_cm")), _cell(s.get("hits_at_1"), 100, 1)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, cells in PAPER_TABLE2.get(env, []):
        lines.append(f"| {PAPER_LABEL}{label} | "
                     + " | ".join(f"{m:g} ± {c:g}" for m, c in cells) + " |")
    return [*lines, ""]


def _kind_cell(stats: dict[str, Any], kind: str) -> str:
    per = stats.get("by_kind", {}).get(kind, {})
    return f"{_cell(per.get('rmse_per_coord_traj_cm'))} ({_cell(per.get('rmse_per_coord_t0_cm'))})"


def _details(title: str, rows: dict[str, Any]) -> list[str]:
    """Block-position and ranking details, Hits@1 by eps and by task, RMSE by object kind."""
    seeds = ", ".join(f"{rows[a]['label']} {rows[a]['seeds']}" for a in _ordered(rows))
    lines = [f"### {title}: block positions (seeds: {seeds})", ""]
    lines += _table(["Method", "Split", *(h for h, _, _ in POSITION_COLUMNS)], _split_rows(
        rows, lambda s: [_cell(s.get(k), sc, 2 if sc == 1 else 1)
                         for _, k, sc in POSITION_COLUMNS]))
    lines += [f"### {title}: action-sequence ranking", ""]
    lines += _table(["Method", "Split", *(h for h, _ in RANKING_COLUMNS)], _split_rows(
        rows, lambda s: [_cell(s.get(k), 100, 1) for _, k in RANKING_COLUMNS]))
    for part, what, key in (("by_eps", "eps (cm)", float), ("by_task", "task", str)):
        cols, body = _breakdown(rows, part, 100, 1, key)
        if cols:
            names = [f"{float(c) * 100:g}" for c in cols] if part == "by_eps" else cols
            lines += [f"### {title}: Hits@1 (%) by {what}", "", *_table(
                ["Method", "Split", *names], body)]
    kinds = sorted({k for r in rows.values() for split, _ in SPLITS
                    for k in r.get(split, {}).get("by_kind", {})})
    if kinds:
        lines += [f"### {title}: RMSE per coordinate by object kind, t > 0 (t = 0), cm", "",
                  *_table(["Method", "Split", *kinds],
                          _split_rows(rows, lambda s: [_kind_cell(s, k) for k in kinds]))]
    return lines


def markdown(agg: dict[str, dict[str, Any]]) -> str:
    """The tables of :func:`aggregate` as markdown (see the module docstring)."""
    lines = ["# Offline evaluation (Table 2 layout)", "",
             "Means ± 95 % confidence intervals (Student t) over seeds (a single seed: "
             "\"(n = 1)\", no interval); every ensemble member is one seed. RMSE: "
             "per-coordinate RMSE (the root of the position decoder's mean "
             "squared error over x, y, z; the paper's definition) of block positions predicted "
             "along trajectories (t > 0) in cm; the per-object 3-D Euclidean RMSE (√3 × larger) "
             "is in the details. Hits@1 of action-sequence ranking in %.", ""]
    for env in sorted(agg):
        title = env.capitalize()
        lines += [f"## {title}", "", *_main_table(agg[env], env), *_details(title, agg[env])]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the figure

_FONT = cv2.FONT_HERSHEY_SIMPLEX
PANEL_W, PANEL_H = 560, 400
MARGIN_L, MARGIN_R, MARGIN_T, MARGIN_B = 70, 20, 56, 60


def _panel(title: str, series: list[tuple[str, tuple[int, int, int], list[tuple[float, float,
           float]]]], x_max: float) -> np.ndarray:
    """One Hits@1-vs-eps panel: ``series`` of (label, colour, [(eps_cm, mean, ci)])."""
    img = np.full((PANEL_H, PANEL_W, 3), 255, np.uint8)
    x0, x1 = MARGIN_L, PANEL_W - MARGIN_R
    y0, y1 = PANEL_H - MARGIN_B, MARGIN_T

    def px(eps: float, hits: float) -> tuple[int, int]:
        fx = eps / x_max if x_max > 0 else 0.0
        return (int(round(x0 + fx * (x1 - x0))),
                int(round(y0 - min(max(hits, 0.0), 1.0) * (y0 - y1))))

    for i in range(6):  # y grid and ticks: 0 … 100 %
        y = px(0, i / 5)[1]
        cv2.line(img, (x0, y), (x1, y), (225, 225, 225), 1, cv2.LINE_AA)
        cv2.putText(img, f"{i * 20}", (x0 - 38, y + 5), _FONT, 0.45, (60, 60, 60), 1,
                    cv2.LINE_AA)
    for i in range(6):
        x = px(x_max * i / 5, 0)[0]
        cv2.line(img, (x, y0), (x, y0 + 5), (60, 60, 60), 1, cv2.LINE_AA)
        cv2.putText(img, f"{x_max * i / 5:.2g}", (x - 12, y0 + 22), _FONT, 0.45, (60, 60, 60), 1,
                    cv2.LINE_AA)
    cv2.rectangle(img, (x0, y1), (x1, y0), (60, 60, 60), 1)
    cv2.putText(img, title, (x0 + 150, 24), _FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "eps (cm)", ((x0 + x1) // 2 - 30, PANEL_H - 18), _FONT, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(img, "Hits@1 (%)", (8, y1 - 14), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for _label, color, pts in series:
        if len(pts) > 1:
            upper = [px(e, m + c) for e, m, c in pts]
            lower = [px(e, m - c) for e, m, c in reversed(pts)]
            band = img.copy()
            cv2.fillPoly(band, [np.array(upper + lower, np.int32)], color)
            img = cv2.addWeighted(band, 0.18, img, 0.82, 0)
    for _label, color, pts in series:
        line = [px(e, m) for e, m, _ in pts]
        if len(line) > 1:
            cv2.polylines(img, [np.array(line, np.int32)], False, color, 2, cv2.LINE_AA)
        for p in line:
            cv2.circle(img, p, 3, color, -1, cv2.LINE_AA)
    for i, (label, color, _) in enumerate(series):  # legend, bottom left inside the axes
        y = y0 - 12 - 18 * (len(series) - 1 - i)
        cv2.line(img, (x0 + 10, y - 4), (x0 + 34, y - 4), color, 2, cv2.LINE_AA)
        cv2.putText(img, label.replace("- ", ""), (x0 + 40, y), _FONT, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return img


def figure(agg: dict[str, dict[str, Any]]) -> np.ndarray:
    """Hits@1 vs eps: one row of (training, zero-shot) panels per environment (BGR image)."""
    rows = []
    for env in sorted(agg):
        by_abl = agg[env]
        eps_all = [float(e) * 100 for r in by_abl.values() for s, _ in SPLITS
                   for e in r.get(s, {}).get("by_eps", {})]
        x_max = max(eps_all) if eps_all else 1.0
        panels = []
        for split, name in SPLITS:
            series = []
            for abl in _ordered(by_abl):
                by = by_abl[abl].get(split, {}).get("by_eps", {})
                pts = [(float(e) * 100, v[0], v[1]) for e, v in by.items() if v[2]]
                if pts:
                    color = COLORS[ROW_ORDER.index(abl) % len(COLORS)] if abl in ROW_ORDER \
                        else (0, 0, 0)
                    series.append((by_abl[abl]["label"], color, pts))
            panels.append(_panel(f"{env.capitalize()} - {name}", series, x_max))
        rows.append(np.concatenate(panels, axis=1))
    if not rows:
        rows = [np.full((PANEL_H, 2 * PANEL_W, 3), 255, np.uint8)]
    return np.concatenate(rows, axis=0)


@dataclass
class ReportConfig:
    """One ``fwm report``."""

    runs: tuple[str, ...] = option((), help="evaluated run directories (or metrics.json files)")
    out: str = option("runs/report", help="output directory (empty or new)")
    overwrite: bool = option(False, help="allow a non-empty --out")


def default_config(**overrides: Any) -> ReportConfig:
    """A report into ``runs/report``."""
    return ReportConfig(**overrides)


def report(runs: list[str | Path], out: str | Path, overwrite: bool = False,
           ) -> dict[str, dict[str, Any]]:
    """Write ``table.md``, ``table.json`` and ``hits_at_1_vs_eps.png`` into ``out`` (a
    non-empty ``out`` only with ``overwrite``)."""
    out = Path(out)
    require(overwrite or not out.exists() or (out.is_dir() and not any(out.iterdir())),
            f"output {str(out)!r} exists and is not empty; pass --overwrite or choose "
            "another --out")
    agg = aggregate(load_metrics(runs))
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(markdown(agg))
    (out / "table.json").write_text(json.dumps(agg, indent=2))
    if not cv2.imwrite(str(out / "hits_at_1_vs_eps.png"), figure(agg)):
        raise OSError(f"could not write {out / 'hits_at_1_vs_eps.png'}")
    return agg

