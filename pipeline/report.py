"""The pipeline's report: ``RUN/report/index.html``, a static page that opens from disk.

Everything it shows is a file next to it (no server, no network, no script it needs):

* ``table2/`` — :func:`training.report.report` of the run (Table 2 layout, details, Hits@1 by
  eps, ``hits_at_1_vs_eps.png``), the paper's rows (:data:`training.report.PAPER_TABLE2`)
  under each environment's table;
* ``table3/`` — :func:`planning.report.report` of the plan run (Table 3 layout with the
  paper's rows, the Table 1 breakdown);
* ``training_curves.png`` (TensorBoard scalars), ``camera_views.png`` (stored camera frames
  with crop boxes and object crops), ``positions.png`` (decoded against true block positions),
  ``episode_success.gif`` / ``episode_failure.gif`` (where the plan run has them),
  ``final_states.png`` and ``heatmap.png`` of the plan run;
* a table of the numbers that show whether the model learnt anything, against what a model
  that learnt nothing would score, and the time of every step.

The page's one script only counts the images that loaded (``data-images-loaded`` on ``<html>``,
read by ``benchmarks/report_browser_check.py`` in headless Chromium).
"""

from __future__ import annotations

import html
import json
import re
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from pipeline import figures
from training.report import PAPER_LABEL
from training.report import report as table2_report

INDEX, CONFIG = "index.html", "config.json"


# ------------------------------------------------------------------------------ markdown


def _inline(text: str) -> str:
    """Escaped text with markdown ``**bold**`` and ```code``` spans."""
    text = html.escape(text)
    text = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", text)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", text)


def markdown_blocks(md: str) -> list[tuple[str, Any]]:
    """The blocks of the markdown the table writers produce: ``("h", (level, text))``,
    ``("table", [row cells...])`` (header first, the ``---`` rule dropped) and ``("p", text)``."""
    blocks: list[tuple[str, Any]] = []
    for chunk in re.split(r"\n\s*\n", md.strip()):
        lines = chunk.splitlines()
        while lines and lines[0].startswith("#"):
            level = len(lines[0]) - len(lines[0].lstrip("#"))
            blocks.append(("h", (level, lines.pop(0).lstrip("#").strip())))
        if lines and all(line.startswith("|") for line in lines):
            rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines]
            blocks.append(("table", [r for r in rows if not all(set(c) <= set("-: ")
                                                                for c in r)]))
        elif lines:
            blocks.append(("p", " ".join(lines)))
    return blocks


def table_html(rows: list[list[str]]) -> str:
    """A table of ``rows`` (header first); rows labelled ``paper: …`` (the paper's numbers,
    :data:`training.report.PAPER_TABLE2`) are drawn grey."""
    head = "".join(f"<th>{_inline(c)}</th>" for c in rows[0])
    body = "".join(('<tr class="paper">' if r and r[0].startswith(PAPER_LABEL) else "<tr>")
                   + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows[1:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def markdown_html(md: str) -> str:
    """``md`` as HTML inside a report section: its title (``#``) left out, ``##`` as ``<h3>``
    and so on."""
    out = []
    for kind, value in markdown_blocks(md):
        if kind == "h":
            level, heading = value
            if level > 1:
                out.append(f"<h{min(level + 1, 6)}>{_inline(heading)}</h{min(level + 1, 6)}>")
        elif kind == "table":
            out.append(table_html(value))
        else:
            out.append(f"<p>{_inline(value)}</p>")
    return "\n".join(out)


# ------------------------------------------------------------------------------ numbers


def _mean(values: list[float]) -> float | None:
    vals = [v for v in values if v == v]
    return sum(vals) / len(vals) if vals else None


def _label(key: str) -> str:
    """A metrics key as words: ``rmse_per_coord_t0_cm`` → ``RMSE per coord, t = 0``."""
    words = key.removesuffix("_cm").replace("rmse", "RMSE").replace("_traj", ", t > 0")
    return words.replace("_t0", ", t = 0").replace("_", " ")


def learning_rows(scalars: dict, metrics: dict, baseline_cm: dict[str, float],
                  plan: dict | None, candidates: dict[str, int], one_step_chance: float | None,
                  ) -> list[list[str]]:
    """Quantity | this run | what a model that learnt nothing gets: the evidence of learning.

    Position RMSEs (every ``rmse*_cm`` of the evaluation's summary) are set against
    ``baseline_cm[split]``, the 3-D Euclidean RMSE of predicting the training set's mean
    position (per coordinate: that over √3); balanced in-hand accuracies against 50 %;
    ranking Hits@1 against one in ``candidates``."""
    rows = [["Quantity", "This run", "Learnt nothing"]]

    def first_last(tag: str) -> tuple[float, float] | None:
        runs = [tags[tag][1] for tags in scalars.values() if tag in tags and tags[tag][1]]
        if not runs:
            return None
        return _mean([r[0] for r in runs]), _mean([r[-1] for r in runs])

    loss, hits = first_last("eval/loss"), first_last("eval/hits_at_1")
    if loss:
        rows.append(["held-out contrastive loss, first → last epoch (members' mean)",
                     f"{loss[0]:.3f} → {loss[1]:.3f}", "no decrease"])
    if hits:
        rows.append(["held-out one-step Hits@1, first → last epoch (true next state among "
                     "the held-out ones)", f"{100 * hits[0]:.1f} % → {100 * hits[1]:.1f} %",
                     "–" if one_step_chance is None else f"{100 * one_step_chance:.1f} %"])
    for split, s in metrics.get("summary", {}).items():
        base = baseline_cm.get(split)
        for key, vals in s.items():
            if key.startswith("rmse") and key.endswith("_cm") and isinstance(vals, list):
                ref = None if base is None else base / (3 ** 0.5 if "per_coord" in key else 1)
                rows.append([f"{split}: position {_label(key)}", f"{_mean(vals):.2f} cm",
                             "–" if ref is None else f"{ref:.2f} cm (every block at the "
                             "training set's mean position)"])
            elif "balanced_accuracy" in key and isinstance(vals, list):
                rows.append([f"{split}: {_label(key)}", f"{100 * _mean(vals):.1f} %",
                             "50 % (always 'not in hand')"])
        if "hits_at_1" in s:
            c = candidates.get(split)
            ens = _mean(s.get("ensemble_hits_at_1", []))
            rows.append([f"{split}: action-ranking Hits@1 (members' mean; ensemble)",
                         f"{100 * _mean(s['hits_at_1']):.1f} %"
                         + ("" if ens is None else f"; {100 * ens:.1f} %"),
                         "–" if not c else f"≤ {100 / c:.0f} % (1 of {c} candidates; ties "
                         "count against)"])
    if plan and plan["mean"]["mean"] is not None:
        m = plan["mean"]
        rows.append(["planning success (mean over tasks)",
                     f"{100 * m['mean']:.0f} % ({m['successes']}/{m['episodes']})", "0 %"])
    return rows


def one_step_chance(train_cfg: dict) -> float | None:
    """The held-out one-step Hits@1 of guessing: one over the candidates (the held-out
    transitions of an evaluation chunk, at most ``eval_batch``)."""
    from dataset.format import open_dataset
    from training.train import dataset_episode_of_transition, split_transitions

    ep = dataset_episode_of_transition(open_dataset(train_cfg["data"], verify=False))
    _, val = split_transitions(ep, train_cfg["val_fraction"], train_cfg["seed"])
    held_out = len(val) or len(ep)
    return 1.0 / min(held_out, train_cfg["eval_batch"], train_cfg["eval_max"])


# ------------------------------------------------------------------------------ the page

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1150px; color: #222; }
table { border-collapse: collapse; margin: 0.6em 0 1.2em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f2f2f2; }
tr.paper td { color: #888; background: #fafafa; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.3em 0; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; vertical-align: top; }
figcaption { font-size: 0.85em; color: #555; }
pre { background: #f6f6f6; padding: 0.8em; overflow-x: auto; font-size: 0.8em; }
.note { color: #555; font-size: 0.9em; }
"""
COUNT_IMAGES = """
window.addEventListener("load", function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }
  document.documentElement.setAttribute("data-images-loaded", ok + "/" + imgs.length);
});
"""


def _figure(src: str, caption: str) -> str:
    return (f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}">'
            f"<figcaption>{_inline(caption)}</figcaption></figure>")


def _png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write {path}")


def page(title: str, sections: list[tuple[str, str]]) -> str:
    """The whole HTML document: ``sections`` of (heading, HTML body)."""
    body = "\n".join(f'<section><h2>{_inline(h)}</h2>\n{b}\n</section>' for h, b in sections)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f"<title>{html.escape(title)}</title>\n<style>{CSS}</style>\n"
            f"<script>{COUNT_IMAGES}</script>\n</head>\n<body>\n<h1>{html.escape(title)}</h1>\n"
            f"{body}\n</body>\n</html>\n")


def referenced_files(index: Path) -> list[str]:
    """The local files ``index.html`` links to (images and links)."""
    text = index.read_text()
    return [s for s in re.findall(r'(?:src|href)="([^"#:]+)"', text)]


def report_state(cfg: Any) -> str:
    """Complete when ``index.html`` (written last), every file it references and the
    report's ``config.json``, equal to ``cfg`` but for its place, exist."""
    from pipeline.stages import COMPLETE, MISSING, compare

    index, saved = Path(cfg.out) / INDEX, Path(cfg.out) / CONFIG
    if not index.is_file() or not saved.is_file():
        return MISSING
    if not compare(json.loads(saved.read_text()), cfg, ())[0]:
        return MISSING
    ok = all((index.parent / f).is_file() for f in referenced_files(index))
    return COMPLETE if ok else MISSING


def run_report(cfg: Any, resume: bool, progress: bool) -> bool:
    """The report step of :mod:`pipeline.stages`."""
    write_report(cfg, progress)
    return True


def write_report(cfg: Any, progress: bool = True) -> Path:
    """Write ``cfg.out`` (``RUN/report``) from the run next to it; returns ``index.html``."""
    from planning.report import PlanReportConfig
    from planning.report import report as plan_report

    out = Path(cfg.out)
    root = out.parent
    resolved = json.loads((root / "pipeline.json").read_text())
    steps = resolved["steps"]
    env = steps["collect"]["env"]
    model, plan_dir = Path(steps["train"]["out"]), Path(steps["plan"]["out"])
    train_data = Path(steps["collect"]["out"])
    eval_sets = [Path(steps[n]["out"]) for n in steps if n.startswith("eval_")]
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / CONFIG).write_text(json.dumps(asdict(cfg), indent=2))
    sections: list[tuple[str, str]] = []
    bar = tqdm(total=7, desc="report", unit="part", disable=not progress)

    agg = table2_report([model], out / "table2", overwrite=True)
    has_eps = any(v.get("by_eps") for rows in agg.values() for r in rows.values()
                  for v in r.values() if isinstance(v, dict))
    t2 = markdown_html((out / "table2" / "table.md").read_text())
    if has_eps:
        t2 += _figure("table2/hits_at_1_vs_eps.png", "Hits@1 against the ranking sets' "
                      "perturbation bound eps (mean and 95 % band over members)")
    else:
        t2 += '<p class="note">No ranking set has per-eps Hits@1: no Hits@1-vs-eps figure.</p>'
    bar.update()

    plan_report(PlanReportConfig(plans=(str(plan_dir),), out=str(out / "table3")))
    t3 = markdown_html((out / "table3" / "planning.md").read_text())
    bar.update()

    scalars = figures.read_scalars(model)
    _png(out / "training_curves.png", figures.training_curves(scalars))
    bar.update()

    views = figures.camera_grid(train_data, cfg.views)
    if views is not None:
        _png(out / "camera_views.png", views)
    bar.update()

    pos_png, pos_rmse = figures.position_figure(model, eval_sets, cfg.positions)
    _png(out / "positions.png", pos_png)
    baselines = {json.loads((d / "config.json").read_text())["split"]:
                 figures.mean_position_rmse_cm(train_data, d) for d in eval_sets}
    bar.update()

    gifs = figures.episode_gifs(plan_dir, out)
    for name in ("final_states.png", "heatmap.png"):
        if (plan_dir / name).is_file():
            shutil.copy(plan_dir / name, out / name)
    bar.update()

    metrics = json.loads((model / "metrics.json").read_text())
    plan_summary = json.loads((plan_dir / "summary.json").read_text())
    candidates = {steps[n]["split"]: steps[n]["candidates"] for n in steps
                  if n.startswith("ranking_")}
    learn = learning_rows(scalars, metrics, baselines, plan_summary, candidates,
                          one_step_chance(steps["train"]))
    sections += [
        ("Does it learn?", table_html(learn) + '<p class="note">Against what a model that '
         "learnt nothing would score. Position errors in cm, per coordinate and 3-D "
         "Euclidean (√3 × larger); a cube is 3 cm."
         "</p>"),
        ("Table 2: offline evaluation", t2),
        ("Training curves", _figure("training_curves.png", "TensorBoard scalars of every "
                                    "member (RUN/model/tensorboard)")),
        ("What the model sees", (_figure("camera_views.png", "both side cameras of stored "
                                         "training frames, each object's crop box, and its "
                                         "18 × 18 crops in both views (thick border: in hand, "
                                         "cross: not visible)") if views is not None else
                                 '<p class="note">The training data stores no camera '
                                 "frames (collect.preview_frames = 0).</p>")),
        ("Decoded against true block positions",
         _figure("positions.png", "dots: true centres, rings: decoded by the ensemble (mean "
                 "of members' position decoders), one colour per object; "
                 + ", ".join(f"{k} {v:.1f} cm" for k, v in pos_rmse.items())
                 + " RMSE over the drawn frames")),
        ("Table 3: planning", t3 + _delta_html(steps, plan_summary)
         + _planning_pictures(gifs, out)),
        ("Time per step", _times_html(root)),
        ("Configuration", "<pre>" + html.escape(json.dumps(resolved, indent=2)) + "</pre>"),
    ]
    index = out / INDEX
    index.write_text(page(f"fwm pipeline — preset {resolved['preset']} "
                          f"(v{resolved['version']}), {env}", sections))
    bar.update()
    bar.close()
    return index


def _delta_html(steps: dict[str, Any], plan_summary: dict[str, Any]) -> str:
    """The δ the plan used: the ``delta`` step's search table, or where δ came from."""
    from planning.delta import SUMMARY

    used = f"The plan step used δ = {plan_summary['delta']:g}"
    if "delta" not in steps:
        return (f'<p class="note">{used} (plan.delta, else the training run\'s planning.json, '
                "else the paper's 0.175): this preset runs no δ search.</p>")
    search = json.loads((Path(steps["delta"]["search"]["out"]) / SUMMARY).read_text())
    task = steps["delta"]["search"]["task"]
    rows = [["δ", f"{task} success", "Wilson 95 % interval", "actions per success"]]
    for r in search["rows"]:
        mark = " (best)" if r["delta"] == search["best"] else ""
        aps = "–" if r["actions_per_success"] is None else f"{r['actions_per_success']:.1f}"
        rows.append([f"{r['delta']:g}{mark}", f"{r['success']:.0%} of {r['episodes']}",
                     f"{r['interval'][0]:.0%}–{r['interval'][1]:.0%}", aps])
    return (f"<h3>δ search</h3>{table_html(rows)}<p class=\"note\">Closed-loop {task} at every "
            f"δ (the paper's grid search; its 0.175 is in its own latent scale). {used}.</p>")


def _planning_pictures(gifs: dict[str, dict], out: Path) -> str:
    parts = []
    for name, g in gifs.items():
        e = g["episode"]
        parts.append(_figure(g["file"], f"{name}: task {e['task']}, {e['actions']} actions, "
                             f"ended: {e['reason']}"))
    if not gifs:
        parts.append('<p class="note">The plan run animated no episode (plan.gifs = 0).</p>')
    elif len(gifs) == 1:
        parts.append(f'<p class="note">Every animated episode was a '
                     f"{next(iter(gifs))}.</p>")
    for name, caption in (("final_states.png", "final side views per task (green: success)"),
                          ("heatmap.png", "the ensemble heuristic over the action grid for "
                           "one decision (blue low, red high; white: chosen)")):
        if (out / name).is_file():
            parts.append(_figure(name, caption))
    return "\n".join(parts)


def _times_html(root: Path) -> str:
    from pipeline.stages import load_status

    rows = [["Step", "Seconds (last run)", "Finished"]]
    for name, rec in load_status(root).items():
        rows.append([name, f"{rec['seconds']:.0f}" if "seconds" in rec else "–",
                     "yes" if rec.get("done") else "no"])
    return table_html(rows) + ('<p class="note">The report step itself is still running '
                               "when this table is written.</p>")


__all__ = ["INDEX", "learning_rows", "markdown_blocks", "markdown_html",
           "page", "referenced_files", "report_state", "run_report",
           "table_html", "write_report"]
