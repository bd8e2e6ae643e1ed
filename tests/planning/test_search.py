"""Grid search with the oracle (and a small random ensemble): choices, sharding, chunking."""


import pytest
import torch

from dataset.format import normalize_action
from planning.heuristics import interchangeable
from planning.models import EnsembleModel
from planning.oracle import OracleModel, OracleObservation
from planning.search import (
    SearchConfig,
    action_grid,
    decide,
    encode_goal,
    merge_decisions,
)
from sim.blocks import BlockType
from sim.config import ConfigError

GRID = 11  # x: 0.35..0.65 every 3 cm, y: -0.15..0.15 every 3 cm
IDENTITY = torch.tensor([1.0, 0.0, 0.0, 0.0])


def _obs(worlds, held=None) -> OracleObservation:
    pos = torch.tensor(worlds, dtype=torch.float64)
    w, k = pos.shape[:2]
    held = torch.zeros(w, k, dtype=torch.bool) if held is None else torch.tensor(held)
    return OracleObservation(pos, IDENTITY.expand(w, k, 4), (BlockType.CUBE,) * k, held)


# Three cubes on grid points; the goal puts cube 1 on cube 0 (cube 2 stays).
START = [[0.41, 0.0, 0.015], [0.53, 0.06, 0.015], [0.59, -0.09, 0.015]]
GOAL = [[0.41, 0.0, 0.015], [0.41, 0.0, 0.045], [0.59, -0.09, 0.015]]


def _index(x: float, y: float) -> int:
    points = action_grid(GRID, dtype=torch.float64)
    return int(((points - torch.tensor([x, y], dtype=torch.float64)).abs().sum(1)).argmin())


def test_action_grid_spans_the_workspace() -> None:
    points = action_grid(GRID)
    assert points.shape == (GRID * GRID, 2)
    torch.testing.assert_close(points[0], torch.tensor([0.35, -0.15]))
    torch.testing.assert_close(points[-1], torch.tensor([0.65, 0.15]))
    torch.testing.assert_close(points[GRID + 2], torch.tensor([0.38, -0.09]))


@pytest.mark.parametrize("name", ["interchangeable", "sequential"])
def test_oracle_builds_a_two_stack_in_two_decisions(name: str) -> None:
    model = OracleModel(members=2)
    cfg = SearchConfig(grid=GRID, heuristic=name, keep_grid=True)
    goal = encode_goal(model, _obs([GOAL]), order=torch.tensor([[0, 1, 2]]))
    first = decide(model, _obs([START]), goal, torch.tensor([False]), cfg)
    assert first.index.item() == _index(0.53, 0.06)  # pick cube 1
    assert first.action[0, 2] == 0 and first.grid_values.shape == (1, GRID * GRID)
    # Alg. 1: cube 1 held -> 1, the others on their goals; Alg. 2: same (flag still set).
    torch.testing.assert_close(first.value, torch.tensor([1.0]))
    assert first.disagreement.item() == 0.0
    held = [[0.41, 0.0, 0.015], [0.53, 0.06, 0.25], [0.59, -0.09, 0.015]]
    second = decide(model, _obs([held], held=[[False, True, False]]), goal,
                    torch.tensor([True]), cfg)
    assert second.index.item() == _index(0.41, 0.0) and second.action[0, 2] == 1
    torch.testing.assert_close(second.value, torch.tensor([0.0]))


def test_worlds_are_independent_and_chunking_does_not_change_choices() -> None:
    model = OracleModel()
    other = [[0.35, 0.15, 0.015], [0.62, -0.12, 0.015], [0.50, 0.0, 0.015]]
    obs = _obs([START, other, START])
    goal = encode_goal(model, _obs([GOAL, GOAL, GOAL]))
    holding = torch.tensor([False, False, False])
    big = decide(model, obs, goal, holding, SearchConfig(grid=GRID))
    tiny = decide(model, obs, goal, holding, SearchConfig(grid=GRID, memory_budget=20_000))
    alone = decide(model, _obs([START]), encode_goal(model, _obs([GOAL])), holding[:1],
                   SearchConfig(grid=GRID))
    assert (big.index == tiny.index).all() and (big.value == tiny.value).all()
    assert big.index[0] == big.index[2] == alone.index[0]


def test_sharded_search_chooses_exactly_the_unsharded_action() -> None:
    model = OracleModel(members=3)
    obs = _obs([START, START])
    goal = encode_goal(model, _obs([GOAL, GOAL]))
    holding = torch.tensor([False, False])
    cfg = SearchConfig(grid=GRID, keep_grid=True)
    full = decide(model, obs, goal, holding, cfg)
    bounds = [0, 17, 60, 61, GRID * GRID]
    shards = [decide(model, obs, goal, holding, cfg, candidates=(a, b))
              for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    merged = merge_decisions(shards)
    assert (merged.index == full.index).all() and (merged.value == full.value).all()
    assert (merged.action == full.action).all()
    assert (merged.member_values == full.member_values).all()
    assert (merged.grid_values == full.grid_values).all()
    # Ties: every candidate equal -> the lowest global index wins, as unsharded.
    flat = _obs([GOAL])
    tie = [decide(model, flat, encode_goal(model, flat), torch.tensor([True]),
                  SearchConfig(grid=GRID), candidates=(a, b))
           for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    assert merge_decisions(tie).index.item() == 0


def test_excluded_points_are_never_chosen_and_shards_agree() -> None:
    model = OracleModel(members=2)
    obs = _obs([START, START])
    goal = encode_goal(model, _obs([GOAL, GOAL]))
    holding = torch.tensor([False, False])
    nan = float("nan")
    # World 0 excludes the pick of cube 1; world 1 excludes nothing (NaN row).
    exclude = torch.tensor([[[0.53, 0.06]], [[nan, nan]]])
    cfg = SearchConfig(grid=GRID, failed_pick_radius=0.035)
    dec = decide(model, obs, goal, holding, cfg, exclude=exclude)
    points = action_grid(GRID, dtype=torch.float64)
    assert (points[dec.index[0]] - torch.tensor([0.53, 0.06])).norm() >= 0.035
    assert dec.index[1].item() == _index(0.53, 0.06) and torch.isfinite(dec.value).all()
    off = decide(model, obs, goal, holding, SearchConfig(grid=GRID), exclude=exclude)
    assert (off.index == _index(0.53, 0.06)).all()  # radius 0: exclusion off
    bounds = [0, 40, 77, GRID * GRID]
    shards = [decide(model, obs, goal, holding, cfg, candidates=(a, b), exclude=exclude)
              for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    merged = merge_decisions(shards)
    assert (merged.index == dec.index).all() and (merged.value == dec.value).all()


def test_bad_settings_raise_config_errors() -> None:
    model = OracleModel(members=20)
    obs = _obs([START])
    goal = encode_goal(model, _obs([GOAL]))
    with pytest.raises(ConfigError, match="memory budget 100 bytes cannot hold one candidate"):
        decide(model, obs, goal, torch.tensor([False]), SearchConfig(grid=GRID, memory_budget=100))
    with pytest.raises(ConfigError, match="unknown heuristic"):
        decide(model, obs, goal, torch.tensor([False]), SearchConfig(heuristic="nope"))
    with pytest.raises(ConfigError, match="failed_pick_radius"):
        decide(model, obs, goal, torch.tensor([False]), SearchConfig(failed_pick_radius=-0.01))
    with pytest.raises(ConfigError, match="candidate range"):
        decide(model, obs, goal, torch.tensor([False]), SearchConfig(grid=GRID),
               candidates=(5, 500))


# ------------------------------------------------------------------ the trained-ensemble adapter

def test_ensemble_model_scores_like_the_ensemble(tmp_path, fake_run) -> None:
    ens = fake_run(tmp_path)
    model = EnsembleModel.from_run(tmp_path, "cubes", 3, delta=0.5, members=[2, 0])
    assert model.members == 2
    g = torch.Generator().manual_seed(0)
    obs, goal_obs = torch.randn(2, 2, 3, 14, 18, 18, generator=g)
    goal = encode_goal(model, goal_obs)
    dec = decide(model, obs, goal, torch.tensor([False, True]),
                 SearchConfig(grid=6, keep_grid=True, memory_budget=200_000))
    # Reference: member 2 and 0 of the stored ensemble, one member and world at a time.
    ens.eval()
    points = action_grid(6)
    for w, place in ((0, 0.0), (1, 1.0)):
        acts = normalize_action(torch.cat([points, torch.full((36, 1), place)], 1))
        per_member = []
        for m in (2, 0):
            one = ens.member(m).eval()
            z = one.encode(obs[w : w + 1])
            zp = one.transition(z.expand(36, -1, -1), acts)
            zg = one.encode(goal_obs[w : w + 1])
            per_member.append(interchangeable(zp, zg, torch.sigmoid(one.in_hand_logits(zp)),
                                              0.5))
        ref = torch.stack(per_member).mean(0)
        torch.testing.assert_close(dec.grid_values[w], ref, rtol=1e-4, atol=1e-5)
        assert dec.index[w] == ref.argmin()


@pytest.mark.parametrize("margin", [1.0, 16.0])
def test_planning_latents_are_in_units_of_the_default_margin(margin: float) -> None:
    from training.ensemble import VectorizedEnsemble
    from training.model import default_config

    cfg = default_config(latent_dim=8, hidden_dim=32, head_hidden=16, margin=margin)
    ens = VectorizedEnsemble(cfg, seeds=[0, 1]).eval()
    model = EnsembleModel(ens, delta=0.5)
    scale = (1.0 / margin) ** 0.5  # σ at its default: 2σ²γ is 16 times C-SWM's at γ = 16
    assert model.latent_scale == scale
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(3, 3, 14, 18, 18, generator=g)
    acts = torch.tensor([[0.4, 0.0, 0.0], [0.5, 0.1, 1.0], [0.6, -0.1, 0.0]])
    with torch.no_grad():
        z = ens.encode(obs.unsqueeze(0).expand(2, *obs.shape))
        z_next = ens.net.transition_model(z, normalize_action(acts).expand(2, -1, -1))
        held = torch.sigmoid(ens.in_hand_logits(z_next))
    zs = model.encode(obs)
    if margin == 1.0:  # C-SWM's values: the ensemble's latents, bit for bit
        assert torch.equal(zs, z)
    torch.testing.assert_close(zs, z * scale)
    torch.testing.assert_close(model.predict_next(zs, acts), z_next * scale)
    torch.testing.assert_close(model.in_hand(model.predict_next(zs, acts)), held)


def test_ensemble_model_refuses_bad_runs(tmp_path, fake_run) -> None:
    fake_run(tmp_path / "a")
    with pytest.raises(ConfigError, match="exceeds the ensemble's 3 members"):
        EnsembleModel.from_run(tmp_path / "a", "cubes", 3, delta=0.5, members=4)
    with pytest.raises(ConfigError, match="trained on env 'cubes' with 3 objects"):
        EnsembleModel.from_run(tmp_path / "a", "shapes", 8, delta=0.5)
    with pytest.raises(ConfigError, match="distinct indices"):
        EnsembleModel.from_run(tmp_path / "a", "cubes", 3, delta=0.5, members=[0, 0])
    fake_run(tmp_path / "b", epoch=0)
    with pytest.raises(ConfigError, match="unfinished"):
        EnsembleModel.from_run(tmp_path / "b", "cubes", 3, delta=0.5)
    with pytest.raises(ConfigError, match="not a training run"):
        EnsembleModel.from_run(tmp_path / "missing", "cubes", 3, delta=0.5)


@pytest.mark.parametrize("match_cost", ["l2", "step", "sq_l2"])
def test_oracle_plans_stack4_in_its_own_model(match_cost: str) -> None:
    """Closed loop inside the oracle's model (no physics): four cubes stacked in 6 picks and
    places, the goal being the twin world's final state. Matching on squared L2 instead lets
    the one held (far) cube pull cubes off their goals and the planner cycles."""
    model = OracleModel()
    start = [[0.38, -0.12, 0.015], [0.50, 0.09, 0.015], [0.62, 0.0, 0.015],
             [0.44, 0.12, 0.015], [0.56, -0.09, 0.015], [0.38, 0.03, 0.015]]
    final = [list(p) for p in start]
    for level, obj in enumerate((1, 2, 3)):  # cubes 1..3 onto cube 0
        final[obj] = [0.38, -0.12, 0.015 + 0.03 * (level + 1)]
    goal = encode_goal(model, _obs([final]))
    z = model.encode(_obs([start]))
    cfg = SearchConfig(grid=GRID, match_cost=match_cost)
    steps = 0
    while steps < 10:
        holding = z[0, :, :, 3].amax(-1) > 0.5
        dec = decide(_Latent(model), z, goal, holding, cfg)
        z = model.predict_next(z, dec.action)
        steps += 1
        if dec.value.item() < 1e-6:
            break
    if match_cost == "sq_l2":
        assert steps == 10 and dec.value.item() >= 7
        return
    assert steps == 6
    tower = z[0, 0, :4, :3]  # cubes are interchangeable: cubes 1-3 go onto cube 0 in any order
    torch.testing.assert_close(tower[:, 2].sort().values, torch.tensor([0.5, 1.5, 2.5, 3.5]))
    torch.testing.assert_close(tower[:, :2], tower[:1, :2].expand(4, 2))


class _Latent:
    """The oracle observing its own latents (encode is the identity)."""

    def __init__(self, model: OracleModel):
        self._model = model
        self.members, self.delta, self.device = model.members, model.delta, model.device
        self.predict_next, self.in_hand = model.predict_next, model.in_hand
        self.bytes_per_prediction = model.bytes_per_prediction

    def encode(self, z: torch.Tensor) -> torch.Tensor:
        return z


def test_compiled_transitions_score_like_eager(tmp_path, fake_run) -> None:
    """``compile=True`` (torch.compile of the candidate transitions) changes no decision."""
    fake_run(tmp_path)
    g = torch.Generator().manual_seed(1)
    obs, goal_obs = torch.randn(2, 2, 3, 14, 18, 18, generator=g)
    held = torch.tensor([False, True])
    cfg = SearchConfig(grid=6, keep_grid=True, memory_budget=200_000)
    decisions = []
    for compile in (False, True):
        model = EnsembleModel.from_run(tmp_path, "cubes", 3, delta=0.5, compile=compile)
        decisions.append(decide(model, obs, encode_goal(model, goal_obs), held, cfg))
    torch.testing.assert_close(decisions[1].grid_values, decisions[0].grid_values,
                               rtol=1e-4, atol=1e-5)
    assert torch.equal(decisions[1].index, decisions[0].index)
