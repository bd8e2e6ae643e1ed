"""Planning tables from ``fwm plan`` output directories, next to the paper's numbers.

``fwm plan-report DIR... --out REPORT`` writes ``REPORT/planning.md`` and
``REPORT/planning.json``:

* **Table 3 layout**: one row per (model, agent, number of models) — FWM-H is the paper's
  heuristic (``--heuristic fwm``), FWM-L² Algorithm 3 — with the mean success over the tasks of
  each (env, split) column (Cubes/Shapes × train/zero-shot) and the half-width of its Wilson
  95 % interval, the paper's value of the same row below it. Rows of the paper that no run has
  are listed with the paper's numbers only.
* **Table 1 breakdown**: per task success of every run, the paper's FWM-H (20 models) value
  beside it.

The paper's Table 1 shows task pictures, not names (the pictures are missing from the source);
its columns are assumed to follow our registry order (Cubes: stack4 | wall, stairs,
wall_on_ground, stairs_on_ground; Shapes: :data:`sim.tasks.SHAPES_TRAIN` |
:data:`sim.tasks.SHAPES_ZERO_SHOT`). Its Cubes zero-shot cells (70 % each) disagree with
Table 3's 75 % for the same agent; both are quoted as printed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dataset.fileio import atomic_write_text
from sim.config import option, require
from sim.tasks import SHAPES_TRAIN, SHAPES_ZERO_SHOT

COLUMNS = (("cubes", "train"), ("cubes", "zero_shot"), ("shapes", "train"),
           ("shapes", "zero_shot"))
"""Table 3's columns."""

PAPER_TABLE3: dict[tuple[str, int], tuple[tuple[float, float], ...]] = {
    ("FWM-H", 20): ((95.0, 0.0), (75.0, 22.6), (70.0, 9.4), (67.5, 21.5)),
    ("FWM-H", 10): ((90.0, 0.0), (80.0, 7.9), (67.5, 9.0), (62.5, 19.7)),
    ("FWM-H", 1): ((35.0, 0.0), (23.8, 16.3), (23.1, 16.2), (17.5, 17.1)),
    ("FWM-L2", 20): ((30.0, 0.0), (1.2, 2.2), (27.5, 26.7), (25.0, 22.5)),
}
"""Table 3 of the paper: success % ± 95 % interval per column of :data:`COLUMNS`."""

PAPER_TABLE1: dict[str, dict[str, float]] = {
    "cubes": dict(zip(("stack4", "wall", "stairs", "wall_on_ground", "stairs_on_ground"),
                      (95.0, 70.0, 70.0, 70.0, 70.0), strict=True)),
    "shapes": dict(zip(SHAPES_TRAIN + SHAPES_ZERO_SHOT,
                       (85.0, 70.0, 70.0, 80.0, 55.0, 60.0, 75.0, 60.0,
                        100.0, 60.0, 90.0, 60.0, 30.0, 50.0, 65.0, 85.0), strict=True)),
}
"""Table 1 of the paper (FWM-H, 20 models): success % per task (column order assumed)."""


@dataclass
class PlanReportConfig:
    """One ``fwm plan-report`` run."""

    plans: tuple[str, ...] = option((), help="fwm plan output directories")
    out: str = option("runs/plan_report", help="directory for planning.md and planning.json")


def agent(summary: dict) -> tuple[str, int]:
    """(agent name, number of models) of a plan run."""
    return ("FWM-H" if summary["heuristic"] == "fwm" else "FWM-L2"), int(summary["member_count"])


def load_summaries(plans: tuple[str, ...]) -> list[dict]:
    """The ``summary.json`` of every plan directory (ConfigError if one is missing)."""
    out = []
    for p in plans:
        path = Path(p) / "summary.json"
        require(path.is_file(), f"{p!r} is not a plan run (no summary.json)")
        out.append(json.loads(path.read_text()) | {"dir": str(p)})
    return out


def _label(summary: dict) -> str:
    return "oracle" if summary["model"] == "oracle" else Path(summary["model"]).name


def _cell(pooled: dict | None) -> str:
    if not pooled or pooled.get("mean") is None:
        return "–"
    lo, hi = pooled["interval"]
    return f"{100 * pooled['mean']:.1f} ±{50 * (hi - lo):.1f} (n={pooled['episodes']})"


def table3(summaries: list[dict]) -> tuple[str, list[dict]]:
    """Markdown and rows of the Table 3 layout: runs of one model, agent and size share a row
    (e.g. a Cubes and a Shapes run), unless their cells overlap (e.g. two Cubes runs at
    different δ): then each has its own row, in the order given."""
    rows: list[tuple[tuple[str, str, int], dict]] = []
    for s in summaries:
        key, cells = (_label(s), *agent(s)), {(s["env"], sp): p for sp, p in s["splits"].items()}
        row = next((r for k, r in rows if k == key and not cells.keys() & r.keys()), None)
        if row is None:
            rows.append((key, row := {}))
        row.update(cells)
    lines = ["| Model | Agent | # Models | Cubes train | Cubes zero-shot | Shapes train | "
             "Shapes zero-shot |", "|---|---|---:|---:|---:|---:|---:|"]
    out = []
    for (label, name, n), row in sorted(rows, key=lambda kv: (kv[0][0], kv[0][1], -kv[0][2])):
        lines.append(f"| {label} | {name} | {n} | "
                     + " | ".join(_cell(row.get(c)) for c in COLUMNS) + " |")
        out.append(dict(model=label, agent=name, models=n,
                        cells={f"{e}/{sp}": row.get((e, sp)) for e, sp in COLUMNS}))
    for (name, n), paper in PAPER_TABLE3.items():
        lines.append(f"| paper | {name} | {n} | "
                     + " | ".join(f"{m:.1f} ±{h:.1f}" for m, h in paper) + " |")
    return "\n".join(lines), out


def table1(summaries: list[dict]) -> str:
    """Markdown of the per-task breakdown, one table per environment."""
    parts = []
    for env, paper in PAPER_TABLE1.items():
        runs = [s for s in summaries if s["env"] == env]
        if not runs:
            continue
        tasks = list(paper) + sorted({t for s in runs for t in s["tasks"]} - set(paper))
        head = "| Task | split | " + " | ".join(
            f"{_label(s)} {agent(s)[0]}×{agent(s)[1]}" for s in runs) + " | paper FWM-H×20 |"
        lines = [f"### {env}", "", head, "|---|---|" + "---:|" * (len(runs) + 1)]
        for task in tasks:
            cells, split = [], ""
            for s in runs:
                t = s["tasks"].get(task)
                split = split or (t["split"] if t else "")
                cells.append("–" if not t or t["success"] is None else
                             f"{100 * t['success']:.0f} ({t['successes']}/{t['episodes']})")
            if all(c == "–" for c in cells):
                continue
            ref = paper.get(task)
            lines.append(f"| {task} | {split} | " + " | ".join(cells)
                         + f" | {'–' if ref is None else f'{ref:.0f}'} |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def report(cfg: PlanReportConfig) -> list[Path]:
    """Write ``planning.md`` and ``planning.json`` for the plan runs of ``cfg``."""
    summaries = load_summaries(cfg.plans)
    md3, rows = table3(summaries)
    text = ("## Planning success (%) — Table 3 layout\n\n" + md3
            + "\n\nCells: mean over tasks ± half the Wilson 95 % interval of the pooled "
              "episodes (n planned episodes); paper rows: mean ± 95 % interval as printed.\n\n"
            + "## Per task — Table 1 breakdown\n\n" + table1(summaries) + "\n")
    out = Path(cfg.out)
    md, js = out / "planning.md", out / "planning.json"
    atomic_write_text(md, text)
    atomic_write_text(js, json.dumps(dict(table3=rows, runs=[
        {k: s[k] for k in ("dir", "env", "model", "heuristic", "member_count", "delta",
                           "tasks", "splits", "mean")} for s in summaries]), indent=2))
    return [md, js]


__all__ = ["COLUMNS", "PAPER_TABLE1", "PAPER_TABLE3", "PlanReportConfig", "agent",
           "load_summaries", "report", "table1", "table3"]
