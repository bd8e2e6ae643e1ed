"""Tiny datasets collected with the real simulator (:mod:`dataset.collect`) for the training tests.

Each is built once per test session under pytest's base temporary directory and reused by every
test module asking for it (``collected(base, name)``). ``tests/fwm/test_train_cli.py`` makes
the same datasets with ``fwm collect``.
"""

from __future__ import annotations

from pathlib import Path

from dataset.collect import CollectConfig, run_collection

SPECS: dict[str, dict] = {
    # 64 transitions of the Cubes data policy on the training task (stack4)
    "train": dict(env="cubes", split="train", policy="data", transitions=64, worlds=4),
    # an action-ranking set of a zero-shot task: one correct sequence of 2 actions (the last
    # pick and place of an optimal episode), per eps 2 perturbed copies
    "ranking_zero_shot": dict(env="cubes", split="zero_shot", kind="ranking", policy="optimal",
                              examples=2, worlds=2, eps=(0.03, 0.06), candidates=3,
                              ranking_steps=2, tasks=("wall",)),
}


def collected(base: Path, name: str) -> Path:
    """The dataset ``name`` of :data:`SPECS` under ``base``, collected on first use."""
    out = Path(base) / name
    # resume: a no-op for a complete dataset, finishes one whose collection was interrupted
    run_collection(CollectConfig(out=str(out), resume=out.exists(), **SPECS[name]),
                   progress=False)
    return out
