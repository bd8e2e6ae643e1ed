"""Evaluation on real collected data against plain per-example loops; metrics.json; report."""

import copy
import json
import math

import cv2
import pytest
import torch

from dataset.format import DatasetError, normalize_action, open_dataset
from sim.config import ConfigError
from training.checkpoint import load_ensemble
from training.evaluate import (
    EvaluateConfig,
    check_planner_flags,
    evaluate_run,
    position_metrics,
    ranking_metrics,
)
from training.report import aggregate, figure, markdown, report
from training.train import TrainConfig, train

SMALL = {"latent_dim": 8, "hidden_dim": 32, "head_hidden": 16}


@pytest.fixture(scope="module")
def data(train_set, ranking_set):
    return {"train": train_set, "ranking_zero_shot": ranking_set}


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    train(TrainConfig(data=str(data["train"]), out=str(out), ensemble=2, epochs=2,
                      batch_size=16, heads_epochs=2, model=SMALL, progress=False,
                      val_fraction=0.2))
    return out


def test_position_rmse_equals_a_plain_episode_loop(run, data):
    ens, _ = load_ensemble(run)
    frames = open_dataset(data["train"]).load_frames()
    got = position_metrics(ens, frames, chunk=5, kinds=["cube"] * 6)
    starts = torch.nonzero(frames.step == 0).view(-1).tolist()
    ends = torch.nonzero(frames.done).view(-1).tolist()
    for m in range(2):
        model = ens.member(m).eval()
        with torch.no_grad():
            z_all = model.encode(frames.observations(torch.arange(len(frames))))
            err0 = model.decode_position(z_all) - frames.positions  # (F, K, 3)
            hand0 = (model.in_hand_logits(z_all) > 0) == frames.in_hand
            errs, by_t = [], {}
            for s, e in zip(starts, ends, strict=True):
                z = z_all[s : s + 1]
                for t in range(1, e - s + 1):
                    a = normalize_action(frames.action[s + t - 1 : s + t])
                    z = model.transition(z, a)
                    err = model.decode_position(z)[0] - frames.positions[s + t]  # (K, 3)
                    errs.append(err)
                    by_t.setdefault(t, []).append(err)
        row, traj = got[m], torch.stack(errs)
        # per coordinate: the root of the mean over objects and x, y, z; Euclidean: √3 × that
        assert row["rmse_per_coord_t0_cm"] == pytest.approx(
            100 * math.sqrt(err0.pow(2).mean()), rel=1e-4)
        assert row["rmse_euclid_t0_cm"] == pytest.approx(
            100 * math.sqrt(err0.pow(2).sum(-1).mean()), rel=1e-4)
        assert row["rmse_per_coord_traj_cm"] == pytest.approx(
            100 * math.sqrt(traj.pow(2).mean()), rel=1e-4)
        assert row["rmse_euclid_traj_cm"] == pytest.approx(
            100 * math.sqrt(traj.pow(2).sum(-1).mean()), rel=1e-4)
        for t, e in by_t.items():
            assert row["rmse_per_coord_by_t_cm"][t] == pytest.approx(
                100 * math.sqrt(torch.stack(e).pow(2).mean()), rel=1e-4)
        assert row["by_kind"]["cube"]["rmse_per_coord_traj_cm"] == row["rmse_per_coord_traj_cm"]
        assert row["stats"]["episodes"] == len(starts) >= 2
        assert row["in_hand_accuracy_t0"] == pytest.approx(float(hand0.double().mean()))
        assert 0 <= row["in_hand_balanced_accuracy_traj"] <= 1


def test_rmse_by_object_kind_pools_the_slots_of_each_kind(run, data):
    ens, _ = load_ensemble(run)
    frames = open_dataset(data["train"]).load_frames()
    row = position_metrics(ens, frames, kinds=["a", "b", "a", "b", "b", "b"])[0]
    one = [position_metrics(ens, frames, kinds=[f"s{i}" for i in range(6)])[0]["by_kind"][
        f"s{i}"]["rmse_per_coord_t0_cm"] for i in range(6)]
    assert row["by_kind"]["a"]["rmse_per_coord_t0_cm"] == pytest.approx(
        math.sqrt((one[0] ** 2 + one[2] ** 2) / 2))
    assert row["by_kind"]["b"]["rmse_euclid_t0_cm"] == pytest.approx(
        math.sqrt(3 * sum(v ** 2 for v in one[1:2] + one[3:]) / 4))


def test_ranking_equals_a_plain_candidate_loop(run, data):
    ens, _ = load_ensemble(run)
    ds = open_dataset(data["ranking_zero_shot"])
    ranking = ds.load_ranking()
    got = ranking_metrics(ens, ranking, ds.tasks, chunk=1)
    e, c, t, _ = ranking.actions.shape
    dists = torch.zeros(2, e, c)
    for m in range(2):
        model = ens.member(m).eval()
        with torch.no_grad():
            for i in range(e):
                goal = model.encode(ranking.goal_obs[i : i + 1])
                for j in range(c):
                    z = model.encode(ranking.start_obs[i : i + 1])
                    for k in range(t):
                        if torch.isnan(ranking.actions[i, j, k]).any():  # padding
                            break
                        z = model.transition(z, ranking.actions[i, j, k][None])
                    dists[m, i, j] = (z - goal).pow(2).sum()

    def scores(d):
        ranks = [1 + sum(float(d[i, j]) <= float(d[i, 0]) for j in range(1, c))
                 for i in range(e)]
        return (sum(r == 1 for r in ranks) / e, sum(1 / r for r in ranks) / e)

    for m in range(2):
        assert (got["members"][m]["hits_at_1"], got["members"][m]["mrr"]) == \
            pytest.approx(scores(dists[m]))
    assert (got["ensemble"]["hits_at_1"], got["ensemble"]["mrr"]) == \
        pytest.approx(scores(dists.mean(0)))
    assert got["candidates"] == c and got["steps"] == t
    assert [b["eps"] for b in got["members"][0]["by_eps"]] == pytest.approx([0.03, 0.06])
    assert set(got["members"][0]["by_task"]) == {"wall"}


def test_ranking_refuses_candidates_with_executed_flags(run, data):
    """The old protocol stored the primitive the simulator ran for each copy: a copy whose
    perturbed pick missed then shows a pick where the plan places. Such a set is refused."""
    ens, _ = load_ensemble(run)
    ds = open_dataset(data["ranking_zero_shot"])
    ranking = ds.load_ranking()
    check_planner_flags(ranking)  # the shared set carries the plan's flags only
    leaky = copy.copy(ranking)
    leaky.actions = ranking.actions.clone()
    leaky.actions[0, 1, 1, 2] = 0.0  # "the pick before missed, so this was a pick again"
    with pytest.raises(DatasetError, match="different pick/place flags"):
        ranking_metrics(ens, leaky, ds.tasks, where=str(ds.path))


def test_evaluate_run_writes_metrics_per_split(run, data):
    cfg = EvaluateConfig(run=str(run), data=[str(p) for p in data.values()], progress=False)
    metrics = evaluate_run(cfg)
    on_disk = json.loads((run / "metrics.json").read_text())
    assert on_disk["summary"] == json.loads(json.dumps(metrics["summary"]))
    assert metrics["latent_dim"] == 8 and metrics["members"] == 2 and metrics["env"] == "cubes"
    assert "mean over members" in metrics["distance"]
    assert set(metrics["summary"]) == {"train", "zero_shot"}
    train_split, zero_shot = metrics["summary"]["train"], metrics["summary"]["zero_shot"]
    rmse = [train_split[f"rmse_{c}_{w}_cm"] for c in ("per_coord", "euclid")
            for w in ("t0", "traj")]
    assert all(len(v) == 2 and min(v) > 0 for v in rmse)
    assert rmse[2] == pytest.approx([math.sqrt(3) * v for v in rmse[0]])
    assert train_split["rmse_by_kind"]["cube"]["rmse_per_coord_traj_cm"] == rmse[1]
    assert len(train_split["in_hand_balanced_accuracy_t0"]) == 2
    assert len(zero_shot["hits_at_1"]) == 2 and len(zero_shot["ensemble_hits_at_1"]) == 1
    assert set(zero_shot["hits_at_1_by_eps"]) == {"0.03", "0.06"}
    assert set(zero_shot["hits_at_1_by_task"]) == {"wall"} and len(zero_shot["hits_at_1_auc"]) == 2
    assert all(0 <= h <= 1 for h in zero_shot["hits_at_1"] + zero_shot["mrr"])
    with pytest.raises(ConfigError, match="--overwrite"):
        evaluate_run(cfg)


def _metrics(run, ablation, label, env, train_hits, zs_rmse):
    return {"run": run, "ablation": ablation, "label": label, "env": env, "members": 2,
            "summary": {"train": {"hits_at_1": train_hits, "rmse_per_coord_traj_cm": [1.0, 3.0],
                                  "hits_at_1_by_eps": {"0.01": [1.0, 0.5], "0.04": [1.0, 1.0]},
                                  "hits_at_1_by_task": {"stack4": train_hits},
                                  "rmse_by_kind": {"cube": {"rmse_per_coord_traj_cm": [1.0, 3.0],
                                                            "rmse_per_coord_t0_cm": [0.5, 0.5]}}},
                        "zero_shot": {"rmse_per_coord_traj_cm": zs_rmse}}}


def test_report_pools_members_of_runs_as_seeds(tmp_path):
    ms = [_metrics("a", "fwm", "FWM (ours)", "cubes", [0.9, 1.0], [2.0, 2.0]),
          _metrics("b", "fwm", "FWM (ours)", "cubes", [0.8, 0.9], [4.0, 4.0]),
          _metrics("c", "no_rgb", "- No RGB", "cubes", [0.5, 0.5], [1.0, 1.0])]
    agg = aggregate(ms)
    fwm = agg["cubes"]["fwm"]
    assert fwm["seeds"] == 4 and fwm["runs"] == ["a", "b"]
    mean, ci, n = fwm["train"]["hits_at_1"]
    sd = math.sqrt(sum((v - 0.9) ** 2 for v in (0.9, 1.0, 0.8, 0.9)) / 3)
    assert (mean, n) == (pytest.approx(0.9), 4) and ci == pytest.approx(3.182 * sd / 2)
    assert agg["cubes"]["no_rgb"]["train"]["hits_at_1"][1] == 0.0
    one = markdown(aggregate([{**ms[2], "members": 1, "summary": {"train": {
        "hits_at_1": [0.5], "rmse_per_coord_traj_cm": [1.5]}}}]))
    assert "| - No RGB | 1.50 (n = 1) | 50.0 (n = 1) | – | – |" in one  # no interval from 1 seed
    table = markdown(agg)
    assert "| **FWM (ours)** | 2.00 ± " in table  # training RMSE t>0 of four seeds
    assert "| 90.0 ± " in table and "| 3.00 ± 1.84 |" in table  # Hits@1 % ; zero-shot RMSE
    assert table.index("FWM (ours)") < table.index("No RGB")
    assert "| FWM (ours) | Training | 90.0 ± " in table.split("by task")[1]  # Hits@1 by task
    assert "| FWM (ours) | Training | 2.00 ± 1.84 (0.50 ± 0.00) |" in table  # RMSE by kind
    assert "per-coordinate RMSE" in table and "Area under Hits@1-vs-eps" in table
    main = table.split("### Cubes")[0]  # the paper's rows below ours, in its order
    assert "| paper: FWM (ours) | 1.27 ± 0.33 | 99.4 ± 0.3 | 1.05 ± 0.18 | 99.4 ± 0.2 |" in main
    assert main.index("paper: RPIN") < main.index("paper: - No Factorization")
    img = figure(agg)
    assert img.shape == (400, 1120, 3) and (img < 250).any()
    for path in ("a", "b", "c"):
        (tmp_path / path).mkdir()
    for m in ms:
        (tmp_path / m["run"] / "metrics.json").write_text(json.dumps(m))
    report([tmp_path / "a", tmp_path / "b", tmp_path / "c", tmp_path / "a"], tmp_path / "out")
    png = cv2.imread(str(tmp_path / "out" / "hits_at_1_vs_eps.png"))
    assert png.shape == img.shape
    assert json.loads((tmp_path / "out" / "table.json").read_text())["cubes"]["fwm"]["seeds"] == 4
