"""Issue 11's recipe sweep: training recipes side by side on one pipeline's data and sets.

Trains one ``fwm train`` run per recipe on a pipeline run's training data (``--pipeline``,
e.g. ``fwm pipeline --preset cubes-paper``'s directory), each with the same ``--common`` flags
and its own, ``--parallel`` at a time on the same device (subprocesses sharing the GPU: their
speeds are not comparable, their metrics are), then evaluates each with ``fwm evaluate`` on the
pipeline's evaluation and ranking sets once the pipeline has made them, and tabulates every
run beside the pipeline's own model (the baseline): Table 2's cells (per-coordinate RMSE t > 0,
Hits@1; mean ± 95 % t-interval over members), Hits@1 at ε = 1 and 2 cm, the ensemble's Hits@1
and the training time. A run cut short resumes (``fwm train --resume``); a finished step is
skipped, so the command can be repeated. ``--table-only`` re-makes the table from what exists.

    python benchmarks/recipe_sweep.py --pipeline /tmp/fwm-q/run --out /tmp/fwm-q/sweep \
        --recipes lr2e-3 epochs40 --parallel 2 --device cuda --common "--ensemble 5 --epochs 20 \
        --lr 1e-3 --lr-schedule cosine --warmup-steps 500 --precision bf16-autocast --compile \
        --device cuda"
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from dataset.fileio import atomic_write_text
from pipeline.config import DATA, MODEL
from pipeline.stages import load_status
from training.metrics import mean_ci95
from training.report import report
from training.train import ABLATIONS

RECIPES = {
    "lr2e-3": "--lr 2e-3",
    "epochs40": "--epochs 40",
    "margin64": "--margin 64",
    "batch1024": "--batch-size 1024 --lr 2e-3",
    "latent16": "--latent-dim 16",
    "constant_5e-4": "--lr 5e-4 --lr-schedule constant --warmup-steps 0",
} | {name: f"--ablation {name}" for name in ABLATIONS if name != "fwm"}
"""Named recipes (flags on top of ``--common``, by default the presets' recipe: 20 epochs, cosine
from 1e-3 after 500 warm-up steps), one change each, in the order of the sweep, then Table 2's
ablations (named as ``--ablation``); ``NAME=FLAGS`` on the command line adds one. The first
sweep's (2026-12-22, on a constant 5e-4 for 20 epochs): ``--lr 1e-3 --lr-schedule cosine
--warmup-steps 500`` (adopted), ``--lr 5e-4 --lr-schedule cosine --epochs 40``, ``--latent-dim
64``, ``--margin 64``, ``--batch-size 1024 --lr 2e-3``."""
EVAL_SETS = ("eval_train", "eval_zero_shot", "ranking_train", "ranking_zero_shot")
"""The pipeline's evaluation steps (and directories under its ``data/``)."""


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pipeline", required=True, help="fwm pipeline run directory")
    p.add_argument("--out", required=True, help="directory of the sweep's runs and table")
    p.add_argument("--recipes", nargs="+", default=list(RECIPES),
                   help=f"names of {list(RECIPES)} or NAME=FLAGS")
    p.add_argument("--common", default="", help="fwm train flags of every recipe")
    p.add_argument("--parallel", type=int, default=1, help="trainings at once")
    p.add_argument("--device", default="cpu", help="fwm evaluate's device")
    p.add_argument("--table-only", action="store_true")
    return p.parse_args()


def recipe_flags(spec: str) -> tuple[str, str]:
    """``(name, flags)`` of a recipe name or ``NAME=FLAGS``."""
    name, sep, flags = spec.partition("=")
    if sep:
        return name, flags
    if name not in RECIPES:
        raise SystemExit(f"recipe_sweep: unknown recipe {name!r} (known: {', '.join(RECIPES)})")
    return name, RECIPES[name]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def wait_for(pipeline: Path, steps: tuple[str, ...]) -> None:
    """Block until every step of ``steps`` is done (the pipeline runs beside the sweep)."""
    while not all(load_status(pipeline).get(s, {}).get("done") for s in steps):
        time.sleep(10)


def run(cmd: list[str], log_path: Path) -> int:
    """Run ``cmd`` with its output appended to ``log_path``; its exit status."""
    with open(log_path, "a") as f:
        f.write(f"$ {shlex.join(cmd)}\n")
        f.flush()
        return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode


def train_and_evaluate(name: str, flags: str, args: argparse.Namespace) -> None:
    """One recipe: train (or resume, or skip when finished), then evaluate once the pipeline's
    sets exist."""
    pipeline, out = Path(args.pipeline), Path(args.out) / name
    logf = Path(args.out) / f"{name}.log"
    if not (out / "summary.json").exists():
        resume = ["--resume"] if (out / "config.json").exists() else []
        cmd = [sys.executable, "-m", "fwm", "train", "--data", str(pipeline / DATA / "train"),
               "--out", str(out), *shlex.split(args.common), *shlex.split(flags), *resume]
        t0 = time.time()
        log(f"{name}: training ({flags})")
        rc = run(cmd, logf)
        log(f"{name}: training exit {rc} after {time.time() - t0:.0f} s")
        if rc:
            return
    if not (out / "metrics.json").exists():
        wait_for(pipeline, EVAL_SETS)
        rc = run([sys.executable, "-m", "fwm", "evaluate", str(out), "--device", args.device,
                  "--data", *(str(pipeline / DATA / s) for s in EVAL_SETS)], logf)
        log(f"{name}: evaluate exit {rc}")


def _cell(values: list[float] | None, scale: float, digits: int) -> str:
    if not values:
        return "–"
    mean, ci = mean_ci95([v * scale for v in values])
    return f"{mean:.{digits}f}" + (f" ± {ci:.{digits}f}" if len(values) > 1 else "")


def row(name: str, flags: str, run_dir: Path) -> dict[str, Any] | None:
    """The table's numbers of one evaluated run (None if it has no metrics yet)."""
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    out: dict[str, Any] = dict(recipe=name, flags=flags, run=str(run_dir),
                               ablation=metrics["ablation"], members=metrics["members"],
                               train_s=summary.get("wall_s"))
    for split in ("train", "zero_shot"):
        s = metrics["summary"].get(split, {})
        by_eps = s.get("hits_at_1_by_eps", {})
        out[split] = dict(rmse_cm=s.get("rmse_per_coord_traj_cm"), hits=s.get("hits_at_1"),
                          hits_1cm=by_eps.get("0.01"), hits_2cm=by_eps.get("0.02"),
                          ensemble_hits=s.get("ensemble_hits_at_1"))
    return out


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one line per recipe, train then zero-shot cells."""
    head = ("| recipe | flags | train s | split | RMSE t > 0 (cm) | Hits@1 (%) | Hits@1 ε 1 cm |"
            " Hits@1 ε 2 cm | ensemble Hits@1 |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        for split in ("train", "zero_shot"):
            c = r[split]
            lines.append(
                f"| {r['recipe']} | `{r['flags']}` | {r['train_s'] or 0:.0f} | {split} | "
                f"{_cell(c['rmse_cm'], 1, 2)} | {_cell(c['hits'], 100, 1)} | "
                f"{_cell(c['hits_1cm'], 100, 1)} | {_cell(c['hits_2cm'], 100, 1)} | "
                f"{_cell(c['ensemble_hits'], 100, 1)} |")
    return "\n".join(lines) + "\n"


def write_table(args: argparse.Namespace, recipes: list[tuple[str, str]]) -> None:
    """``OUT/sweep.md`` and ``OUT/sweep.json`` over the baseline and the evaluated recipes, and
    where ablations were evaluated, Table 2 of them beside the baseline (``OUT/table2``)."""
    out = Path(args.out)
    runs = [("baseline", "(the pipeline's model)", Path(args.pipeline) / MODEL)]
    runs += [(n, f, out / n) for n, f in recipes]
    rows = [r for r in (row(*x) for x in runs) if r is not None]
    atomic_write_text(out / "sweep.json", json.dumps(dict(common=args.common, rows=rows),
                                                      indent=2))
    atomic_write_text(out / "sweep.md", f"common flags: `{args.common}`\n\n{table(rows)}")
    print(table(rows))
    ablations = [Path(r["run"]) for r in rows[1:] if r["ablation"] != "fwm"]
    if ablations and rows[0]["recipe"] == "baseline":
        report([Path(rows[0]["run"]), *ablations], out / "table2", overwrite=True)
        print(f"Table 2 of the baseline and {len(ablations)} ablation(s) -> {out / 'table2'}")


def main() -> None:
    args = parse_args()
    recipes = [recipe_flags(s) for s in args.recipes]
    Path(args.out).mkdir(parents=True, exist_ok=True)
    if not args.table_only:
        wait_for(Path(args.pipeline), ("collect",))
        with ThreadPoolExecutor(max(1, args.parallel)) as pool:
            list(pool.map(lambda r: train_and_evaluate(*r, args), recipes))
    write_table(args, recipes)


if __name__ == "__main__":
    main()
