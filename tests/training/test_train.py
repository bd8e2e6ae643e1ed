"""The training loop on real collected data: vectorised = separate members, exact resume,
checkpoint identity, TensorBoard summaries, the frozen-model heads."""

import copy
import dataclasses
import itertools
import json
import time

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import training.train as train_module
from dataset.format import open_dataset
from sim.config import ConfigError
from training.checkpoint import (
    CheckpointError,
    group_checkpoint_path,
    load_checkpoint,
    load_ensemble,
)
from training.ensemble import VectorizedEnsemble
from training.evaluate import position_metrics
from training.optim import scheduled_lr
from training.train import (
    TrainConfig,
    dataset_episode_of_transition,
    eval_negatives,
    evaluate_transitions,
    member_seed,
    resolve_model_config,
    resume_config,
    run_identity,
    same_states,
    split_groups,
    split_transitions,
    train,
    train_group,
)

SMALL = {"latent_dim": 8, "hidden_dim": 32, "head_hidden": 16}
TIGHT64 = {"rtol": 1e-9, "atol": 1e-10}


def _cfg(data, out, **kw) -> TrainConfig:
    base = dict(data=str(data), out=str(out), ensemble=2, epochs=2, batch_size=16,
                heads_epochs=1, model=SMALL, log_every=2, progress=False,
                val_fraction=0.2)
    return TrainConfig(**{**base, **kw})


def _group_members(cfg: TrainConfig, group: int = 0) -> list:
    state = load_checkpoint(group_checkpoint_path(cfg.out, group))
    model_cfg = resolve_model_config(cfg, 6)
    ens = VectorizedEnsemble(model_cfg, state["seeds"]).to(getattr(torch, cfg.dtype))
    ens.load_state_dict(state["model"])
    return ens.members()


def _steps_per_epoch(data, cfg: TrainConfig) -> int:
    ep = dataset_episode_of_transition(open_dataset(data))
    return len(split_transitions(ep, cfg.val_fraction, cfg.seed)[0]) // cfg.batch_size


@pytest.fixture(scope="module")
def trained_run(train_set, tmp_path_factory):
    cfg = _cfg(train_set, tmp_path_factory.mktemp("run") / "run", heads_epochs=5)
    summary = train(cfg)
    return cfg, summary


def test_vectorised_group_equals_separately_trained_members(train_set, tmp_path):
    """Three members trained as one vectorised group end with the weights, Adam state,
    BatchNorm statistics, heads and held-out numbers of three separately trained ones."""
    cfg = _cfg(train_set, tmp_path / "group", ensemble=3, dtype="float64")
    group = train_group(cfg, 0, [0, 1, 2])
    assert group["seeds"] == [member_seed(0, m) for m in range(3)]
    vectorised = _group_members(cfg)
    for m in range(3):
        single_cfg = _cfg(train_set, tmp_path / f"single{m}", ensemble=3, dtype="float64")
        single = train_group(single_cfg, 0, [m])
        (ref,) = _group_members(single_cfg)
        got = vectorised[m].state_dict()
        for name, value in ref.state_dict().items():
            torch.testing.assert_close(got[name], value, msg=f"member {m}: {name}", **TIGHT64)
        for key, value in single["last_eval"][0].items():
            assert group["last_eval"][m][key] == pytest.approx(value, rel=1e-9), key
    # and the members really differ from each other (own seeds, own shuffles)
    assert not torch.equal(vectorised[0].state_dict()["encoder.cnn.conv1.weight"],
                           vectorised[1].state_dict()["encoder.cnn.conv1.weight"])


def test_interrupted_and_resumed_run_equals_uninterrupted(train_set, tmp_path, monkeypatch):
    full_cfg = _cfg(train_set, tmp_path / "full", epochs=3, batch_size=8)
    train(full_cfg)
    per_epoch = _steps_per_epoch(train_set, full_cfg)
    assert per_epoch >= 3 and full_cfg.log_every == 2
    real_step, calls = train_module.train_step, [0]

    def ctrl_c_mid_epoch_2(*args, **kwargs):  # after epoch 2 logged its first scalars
        calls[0] += 1
        if calls[0] == per_epoch + 3:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train_module, "train_step", ctrl_c_mid_epoch_2)
    part = train(_cfg(train_set, tmp_path / "part", epochs=3, batch_size=8))
    assert part["interrupted"]
    assert load_checkpoint(group_checkpoint_path(tmp_path / "part", 0))["epoch"] == 1
    monkeypatch.setattr(train_module, "train_step", real_step)
    # TensorBoard orders event files by their names, which start with the creation second:
    # a real resume starts later anyway, one in this process must wait for the next second.
    time.sleep(1.1)
    resumed = train(resume_config(tmp_path / "part", progress=False))
    assert not resumed["interrupted"]
    a = load_checkpoint(group_checkpoint_path(tmp_path / "full", 0))
    b = load_checkpoint(group_checkpoint_path(tmp_path / "part", 0))
    assert (a["epoch"], a["heads_epoch"], a["step"]) == (b["epoch"], b["heads_epoch"], b["step"])
    for name, value in a["model"].items():
        assert torch.equal(b["model"][name], value), name
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values(),
                      strict=True):
        assert torch.equal(sa["exp_avg_sq"], sb["exp_avg_sq"])
    assert a["history"] == b["history"]
    # TensorBoard: the resumed run's events replace the lost partial epoch, no step twice
    for m in range(2):
        steps = [e.step for e in _events(tmp_path / "part", m).Scalars("losses/total")]
        ref = [e.step for e in _events(tmp_path / "full", m).Scalars("losses/total")]
        assert steps == ref


def test_more_epochs_after_a_finished_run_equal_a_longer_run(train_set, tmp_path):
    """Resuming a finished run with more epochs retrains the heads afterwards from scratch."""
    train(_cfg(train_set, tmp_path / "long", epochs=2, ensemble=1))
    train(_cfg(train_set, tmp_path / "short", epochs=1, ensemble=1))
    train(resume_config(tmp_path / "short", epochs=2, progress=False))
    a = load_checkpoint(group_checkpoint_path(tmp_path / "long", 0))
    b = load_checkpoint(group_checkpoint_path(tmp_path / "short", 0))
    assert (b["epoch"], b["heads_epoch"]) == (2, 1)
    for name, value in a["model"].items():
        assert torch.equal(b["model"][name], value), name


def test_cosine_schedule_sets_every_contrastive_step_rate(train_set, tmp_path):
    """The logged learning rate of a cosine run with warm-up is the schedule's at every step:
    rising over the warm-up, then falling to a small fraction by the last contrastive step;
    the heads keep their own rate."""
    cfg = _cfg(train_set, tmp_path / "cos", ensemble=1, batch_size=8, log_every=1, lr=1e-3,
               lr_schedule="cosine", warmup_steps=2)
    train(cfg)
    total = cfg.epochs * _steps_per_epoch(train_set, cfg)
    logged = _events(tmp_path / "cos", 0).Scalars("charts/learning_rate")
    assert [e.step for e in logged] == list(range(1, total + 1)) and total >= 6
    values = [e.value for e in logged]  # logged after step e.step, 0-based index e.step - 1
    assert values == pytest.approx([scheduled_lr(1e-3, "cosine", s, total, 2)
                                    for s in range(total)])
    assert values[0] < values[1] == pytest.approx(1e-3) and values[-1] < 1e-4
    assert all(a > b for a, b in itertools.pairwise(values[2:]))  # warm-up ends at step 2
    state = load_checkpoint(group_checkpoint_path(tmp_path / "cos", 0))
    assert state["heads_optimizer"]["param_groups"][0]["lr"] == cfg.heads_lr


def test_a_run_resumes_with_its_own_model_after_a_default_changed(train_set, tmp_path):
    """A run written when C-SWM's margin 1 was the default (its ``model`` overrides lack the
    margin) resumes on its own model, not on today's default; a given override still counts."""
    cfg = _cfg(train_set, tmp_path / "old", ensemble=1, epochs=1, model={**SMALL, "margin": 1.0})
    train(cfg)
    config = json.loads((tmp_path / "old" / "config.json").read_text())
    config["train"]["model"] = SMALL  # as such a run stored it
    (tmp_path / "old" / "config.json").write_text(json.dumps(config))
    resumed = train(resume_config(tmp_path / "old", epochs=2, progress=False))
    assert not resumed["interrupted"]
    config = json.loads((tmp_path / "old" / "config.json").read_text())
    assert config["model_config"]["margin"] == 1.0
    assert load_checkpoint(group_checkpoint_path(tmp_path / "old", 0))["epoch"] == 2
    other = dataclasses.replace(resume_config(tmp_path / "old", progress=False),
                                model={"margin": 4.0})
    with pytest.raises(ConfigError, match="another configuration"):
        train(other)


def test_schedule_settings_enter_the_identity_only_off_their_default(trained_run):
    """A run with the paper's constant rate has the identity of runs written before the
    schedule existed, so those still resume; a cosine run's checkpoint is another one."""
    cfg, _ = trained_run
    path = group_checkpoint_path(cfg.out, 0)
    stored = json.loads(load_checkpoint(path)["identity"])
    assert not {"lr_schedule", "warmup_steps"} & set(stored)
    ds = open_dataset(cfg.data)
    model_cfg = resolve_model_config(cfg, ds.nobj)
    group = {"members": stored["members"], "seeds": stored["seeds"]}
    load_checkpoint(path, {**run_identity(cfg, model_cfg, ds.manifest), **group})
    cosine = dataclasses.replace(cfg, lr_schedule="cosine", warmup_steps=5)
    with pytest.raises(CheckpointError, match="lr_schedule.*warmup_steps"):
        load_checkpoint(path, {**run_identity(cosine, model_cfg, ds.manifest), **group})


def _events(run, member: int) -> EventAccumulator:
    acc = EventAccumulator(str(run / "tensorboard" / f"member_{member:03d}"),
                           size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def test_tensorboard_summaries_per_member(trained_run):
    cfg, _ = trained_run
    from pathlib import Path

    for m in range(cfg.ensemble):
        acc = _events(Path(cfg.out), m)
        tags = acc.Tags()
        for tag in ("losses/total", "losses/positive", "losses/negative", "losses/in_hand_bce",
                    "losses/position_mse_cm2", "eval/loss", "eval/hits_at_1", "eval/mrr",
                    "eval/position_rmse_cm", "eval/in_hand_accuracy", "charts/learning_rate",
                    "charts/samples_per_s"):
            assert tag in tags["scalars"], (m, tag)
        assert acc.Scalars("charts/learning_rate")[0].value == pytest.approx(cfg.lr)
        assert all(e.value > 0 for e in acc.Scalars("charts/samples_per_s"))
        images = acc.Images("data/object_crops")
        assert len(images) == cfg.epochs
        assert images[0].width == 6 * 18 * 4 and images[0].height == 2 * 18 * 4
        positions = acc.Images("eval/decoded_vs_true_positions")
        assert len(positions) == cfg.heads_epochs
        assert positions[0].width == 4 * 160 and positions[0].height == 160


def test_run_outputs_and_whole_ensemble_loading(trained_run):
    cfg, summary = trained_run
    from pathlib import Path

    run = Path(cfg.out)
    config = json.loads((run / "config.json").read_text())
    assert config["latent_dim"] == 8 and config["model_config"]["hidden_dim"] == 32
    assert config["groups"] == [[0, 1]] and config["member_seeds"] == [0, 1]
    assert config["dataset"]["env"] == "cubes" and config["dataset"]["split"] == "train"
    assert summary["latent_dim"] == 8 and not summary["interrupted"]
    assert json.loads((run / "summary.json").read_text())["ensemble"] == 2
    ens, _ = load_ensemble(run)
    assert ens.num_members == 2 and not ens.training and ens.seeds == [0, 1]
    ref = _group_members(cfg)
    for name, value in ref[1].state_dict().items():
        assert torch.equal(ens.member(1).state_dict()[name], value), name
    # a run whose config asks for more epochs than its checkpoints hold is unfinished
    config["train"]["epochs"] = 7
    (run / "config.json").write_text(json.dumps(config))
    try:
        with pytest.raises(CheckpointError, match="unfinished.*epoch 2/7.*--resume"):
            load_ensemble(run)
    finally:
        config["train"]["epochs"] = cfg.epochs
        (run / "config.json").write_text(json.dumps(config))


def test_heads_learn_positions_on_the_frozen_model(trained_run, train_set):
    cfg, summary = trained_run
    ens, _ = load_ensemble(cfg.out)
    frames = open_dataset(train_set).load_frames()
    trained = position_metrics(ens, frames)
    untrained = copy.deepcopy(ens)
    fresh = VectorizedEnsemble(ens.config, ens.seeds)  # the heads as initialised
    untrained.net.position_decoder.load_state_dict(fresh.net.position_decoder.state_dict())
    before = position_metrics(untrained.eval(), frames)
    for m in range(2):
        assert trained[m]["rmse_per_coord_t0_cm"] < 0.7 * before[m]["rmse_per_coord_t0_cm"]
    # the held-out numbers of the heads phase are in the summary
    last = summary["per_group"][0]["last_eval"]
    assert all(0 < r["position_rmse_cm"] < 100 and 0 <= r["in_hand_accuracy"] <= 1
               for r in last)


def test_another_configuration_is_refused(trained_run):
    cfg, _ = trained_run
    with pytest.raises(CheckpointError, match="lr: checkpoint 5e-05 vs now 0.001"):
        train_group(TrainConfig(**{**cfg.__dict__, "lr": 1e-3}), 0, [0, 1])
    with pytest.raises(ConfigError, match="cannot resume .*lr: 5e-05 there, 0.001 now"):
        resume_config(cfg.out, lr=1e-3)
    resumed = resume_config(cfg.out, epochs=cfg.epochs + 1, workers=3)  # these may change
    assert resumed.epochs == cfg.epochs + 1 and resumed.lr == cfg.lr and resumed.resume
    with pytest.raises(ConfigError, match="exclude each other"):
        train(resume_config(cfg.out, overwrite=True))


@pytest.mark.parametrize(("kw", "needle"), [
    (dict(batch_size=4096), "fewer than one batch of 4096"),
    (dict(ensemble=0), "ensemble must be >= 1"),
    (dict(val_fraction=1.0), "val_fraction must be in"),
    (dict(dtype="float16"), "unknown dtype 'float16'"),
    (dict(ablation="bogus"), "unknown ablation 'bogus'"),
    (dict(resume=True, overwrite=True), "exclude each other"),
    (dict(data=None), "data is required"),
    (dict(model={"latent_dim": 0}), "latent_dim must be >= 1"),
    (dict(model={"margin": 0.0}), "margin must be > 0"),
    (dict(device="tpu"), "unknown device 'tpu'"),
    (dict(lr_schedule="step"), "unknown lr_schedule 'step'"),
    (dict(warmup_steps=-1), "warmup_steps must be >= 0"),
])
def test_unusable_settings_are_refused_before_any_work(train_set, tmp_path, kw, needle):
    cfg = dataclasses.replace(_cfg(train_set, tmp_path / "big"), **kw)
    with pytest.raises(ConfigError, match=needle):
        train(cfg)
    assert not (tmp_path / "big").exists()


def test_a_non_empty_out_is_kept_without_overwrite(train_set, tmp_path):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "keep.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        train(_cfg(train_set, tmp_path / "old"))
    assert [p.name for p in (tmp_path / "old").iterdir()] == ["keep.txt"]


def test_held_out_episodes_and_groups(train_set):
    ep = dataset_episode_of_transition(open_dataset(train_set))
    tr, val = split_transitions(ep, 0.2, seed=0)
    assert len(tr) + len(val) == len(ep) and len(val) > 0
    assert not set(ep[tr].tolist()) & set(ep[val].tolist())  # whole episodes
    assert torch.equal(split_transitions(ep, 0.2, seed=0)[1], val)
    assert len(split_transitions(ep, 0.0, seed=0)[1]) == 0
    assert split_groups(20, 3) == [list(range(0, 7)), list(range(7, 14)), list(range(14, 20))]
    assert split_groups(2, 5) == [[0], [1]]


def test_same_states_are_blocks_within_a_millimetre_with_the_same_hand():
    pos = torch.zeros(4, 2, 3)
    pos[1, 0, 0] = 0.0008  # 0.8 mm: the same state
    pos[2, 1, 1] = 0.002  # 2 mm: another state
    held = torch.zeros(4, 2, dtype=torch.bool)
    held[3, 0] = True  # same place, but a block in hand
    same = same_states(pos, held)
    assert same.diagonal().all()
    assert same[0, 1] and same[1, 0] and not same[0, 2] and not same[0, 3]


def test_held_out_ranking_leaves_out_candidates_that_are_the_true_next_state(train_set,
                                                                           small_config):
    """Every transition doubled within one chunk: each then has a candidate with its own next
    state, which no model can rank below itself. Hits@1 stays as it was (before
    :func:`same_states`, that tie made every transition a miss); MRR falls, since every other
    state is now there twice."""
    ds = open_dataset(train_set)
    frames = ds.load_frames()
    idx = torch.arange(16)
    ens = VectorizedEnsemble(small_config, [0, 1]).eval()
    cfg = TrainConfig(data=str(train_set), eval_batch=256)
    once = evaluate_transitions(ens, frames, idx, cfg, heads=False)
    twice = evaluate_transitions(ens, frames, torch.cat([idx, idx]), cfg, heads=False)
    for a, b in zip(once, twice, strict=True):
        assert b["hits_at_1"] == pytest.approx(a["hits_at_1"])
        assert b["mrr"] <= a["mrr"]
    assert max(a["hits_at_1"] for a in once) > 0


def test_held_out_negatives_are_a_fixed_derangement_not_the_neighbour():
    for n in (2, 7, 256):
        perm = eval_negatives(n, seed=3)
        assert sorted(perm.tolist()) == list(range(n))
        assert (perm != torch.arange(n)).all()
        assert torch.equal(perm, eval_negatives(n, seed=3))
    neighbours = (eval_negatives(256) == torch.roll(torch.arange(256), 1)).float().mean()
    assert neighbours < 0.05
