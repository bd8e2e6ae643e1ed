"""Evaluation on real collected data against plain per-example loops; metrics.json; report."""

import json
import math

import cv2
import pytest
import torch

from dataset.format import normalize_action, open_dataset
from sim.config import ConfigError
from training.checkpoint import load_ensemble
from training.evaluate import EvaluateConfig, evaluate_run, position_metrics, ranking_metrics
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
    got = position_metrics(ens, frames, chunk=5)
    starts = torch.nonzero(frames.step == 0).view(-1).tolist()
    ends = torch.nonzero(frames.done).view(-1).tolist()
    for m in range(2):
        model = ens.member(m).eval()
        with torch.no_grad():
            z_all = model.encode(frames.observations(torch.arange(len(frames))))
            sq0 = (model.decode_position(z_all) - frames.positions).pow(2).sum(-1)
            sq_traj, by_t = [], {}
            for s, e in zip(starts, ends, strict=True):
                z = z_all[s : s + 1]
                for t in range(1, e - s + 1):
                    a = normalize_action(frames.action[s + t - 1 : s + t])
                    z = model.transition(z, a)
                    err = (model.decode_position(z)[0] - frames.positions[s + t]).pow(2).sum(-1)
                    sq_traj.append(err)
                    by_t.setdefault(t, []).append(err)
        row = got[m]
        assert row["rmse_t0_cm"] == pytest.approx(100 * math.sqrt(sq0.mean()), rel=1e-4)
        assert row["rmse_traj_cm"] == pytest.approx(
            100 * math.sqrt(torch.cat(sq_traj).mean()), rel=1e-4)
        for t, errs in by_t.items():
            assert row["rmse_by_t_cm"][t] == pytest.approx(
                100 * math.sqrt(torch.cat(errs).mean()), rel=1e-4)
        assert row["stats"]["episodes"] == len(starts) >= 2
        assert 0 <= row["in_hand_accuracy_t0"] <= 1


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


def test_evaluate_run_writes_metrics_per_split(run, data):
    cfg = EvaluateConfig(run=str(run), data=[str(p) for p in data.values()], progress=False)
    metrics = evaluate_run(cfg)
    on_disk = json.loads((run / "metrics.json").read_text())
    assert on_disk["summary"] == json.loads(json.dumps(metrics["summary"]))
    assert metrics["latent_dim"] == 8 and metrics["members"] == 2 and metrics["env"] == "cubes"
    assert "mean over members" in metrics["distance"]
    assert set(metrics["summary"]) == {"train", "zero_shot"}
    train_split, zero_shot = metrics["summary"]["train"], metrics["summary"]["zero_shot"]
    assert len(train_split["rmse_t0_cm"]) == len(train_split["rmse_traj_cm"]) == 2
    assert all(v > 0 for v in train_split["rmse_t0_cm"] + train_split["rmse_traj_cm"])
    assert len(zero_shot["hits_at_1"]) == 2 and len(zero_shot["ensemble_hits_at_1"]) == 1
    assert set(zero_shot["hits_at_1_by_eps"]) == {"0.03", "0.06"}
    assert all(0 <= h <= 1 for h in zero_shot["hits_at_1"] + zero_shot["mrr"])
    with pytest.raises(ConfigError, match="--overwrite"):
        evaluate_run(cfg)


def _metrics(run, ablation, label, env, train_hits, zs_rmse):
    return {"run": run, "ablation": ablation, "label": label, "env": env, "members": 2,
            "summary": {"train": {"hits_at_1": train_hits, "rmse_traj_cm": [1.0, 3.0],
                                  "hits_at_1_by_eps": {"0.01": [1.0, 0.5], "0.04": [1.0, 1.0]}},
                        "zero_shot": {"rmse_traj_cm": zs_rmse}}}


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
    table = markdown(agg)
    assert "| **FWM (ours)** | 2.00 ± " in table  # training RMSE t>0 of four seeds
    assert "| 90.0 ± " in table and "| 3.00 ± 1.84 |" in table  # Hits@1 % ; zero-shot RMSE
    assert table.index("FWM (ours)") < table.index("No RGB")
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
