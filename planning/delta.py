"""The goal threshold δ of a training run, by grid search on closed-loop planning (paper §4.4).

The paper chose δ = 0.175 by a grid search on stack4 in its own latent scale; ours differs per
trained model, so :func:`search_delta` repeats the search for a run: it plans ``episodes``
episodes of ``task`` at every δ of ``deltas`` (one plan run each, under ``out/delta_<δ>``,
resumable), keeps the best (:func:`best`) and stores it in ``RUN/planning.json``, which ``fwm
plan`` then uses when ``--delta`` is not given (:func:`planning.evaluate.resolved_delta`).
``fwm pipeline`` runs it as its ``delta`` step when the preset's ``[delta]`` names δ values.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from dataset.fileio import atomic_write_text
from planning.evaluate import PLANNING_FILE, PlanConfig, run_plan
from sim.config import check_min, option, require
from sim.tasks import tasks_for

SUMMARY = "summary.json"
"""The search's results in its ``out`` directory: every δ's row and the best."""
SEARCH_SETS = ("tasks", "episodes", "worlds", "delta", "gifs", "resume", "overwrite")
"""Settings of the planner's :class:`PlanConfig` that the search sets itself."""


@dataclass
class DeltaConfig:
    """A δ grid search; the planner's other settings come from a :class:`PlanConfig`."""

    deltas: tuple[float, ...] = option((), help="δ values to try (none: no search)")
    task: str = option("stack4", help="the training task planned at every δ (the paper's)")
    episodes: int = option(20, help="episodes per δ (as many worlds, simulated in lockstep)")
    out: str = option("runs/delta", help="directory of the per-δ plan runs and summary.json",
                      cli=False)


def validate(cfg: DeltaConfig, env: str) -> None:
    """Check ``cfg`` for ``env`` (ConfigError naming the setting). The task must be a training
    task, so that the zero-shot tasks stay unseen, as in the paper."""
    require(len(cfg.deltas) > 0, "delta.deltas names no δ to try")
    require(all(d > 0 for d in cfg.deltas), f"delta.deltas must be > 0, got {list(cfg.deltas)}")
    check_min("delta.episodes", cfg.episodes, 1)
    train = [t.name for t in tasks_for(env, "train")]
    require(cfg.task in train, f"delta.task must be a {env} training task ({', '.join(train)}), "
            f"got {cfg.task!r}")


def best(rows: list[dict]) -> dict:
    """Highest success; ties: fewer actions per success, then the smaller δ."""
    return min(rows, key=lambda r: (-(r["success"] or 0.0), r["actions_per_success"] or 1e9,
                                    r["delta"]))


def delta_plan(plan: PlanConfig, cfg: DeltaConfig, delta: float, resume: bool) -> PlanConfig:
    """The plan run that tries ``delta``: ``plan``'s planner on ``cfg``'s task and episodes."""
    out = Path(cfg.out) / f"delta_{delta:g}"
    return replace(plan, tasks=(cfg.task,), episodes=cfg.episodes, worlds=cfg.episodes,
                   delta=delta, out=str(out), gifs=0,
                   resume=resume and (out / "config.json").is_file(),
                   overwrite=not (resume and (out / "config.json").is_file()))


def search_delta(plan: PlanConfig, cfg: DeltaConfig, write: bool, resume: bool = False,
                 ) -> dict:
    """Plan ``cfg.task`` at every δ (resuming finished plan runs when ``resume``), write
    ``out/summary.json`` after each, and with ``write`` the best δ to the run's
    ``planning.json``. Returns the summary (``interrupted`` when a plan run was)."""
    validate(cfg, plan.env)
    require(not write or plan.model != "oracle", "the δ search writes a training run's "
            f"{PLANNING_FILE}; the oracle has none")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = dict(config=dict(search=asdict(cfg), plan=asdict(plan)), rows=[],
                   best=None, interrupted=False)
    for delta in cfg.deltas:
        result = run_plan(delta_plan(plan, cfg, delta, resume))
        if result["interrupted"]:  # its finished episodes stay for a resumed search
            summary["interrupted"] = True
            break
        t = result["tasks"][cfg.task]
        summary["rows"].append(dict(delta=delta, success=t["success"], episodes=t["episodes"],
                                    interval=t["interval"], reasons=t["reasons"],
                                    actions_per_success=t["actions_per_success"]))
        atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2))
    if not summary["interrupted"]:
        summary["best"] = best(summary["rows"])["delta"]
        if write:
            atomic_write_text(Path(plan.model) / PLANNING_FILE, json.dumps(
                dict(delta=summary["best"], task=cfg.task, search=str(out / SUMMARY)),
                indent=2))
    atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2))
    return summary


__all__ = ["SEARCH_SETS", "SUMMARY", "DeltaConfig", "best", "delta_plan", "search_delta",
           "validate"]
