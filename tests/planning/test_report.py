"""``planning.report``: the Table 3 layout's rows."""

from planning.report import table3


def _summary(env: str, members: int, train: float | None, zero_shot: float | None,
             model: str = "/runs/a/model") -> dict:
    splits = {}
    for split, mean in (("train", train), ("zero_shot", zero_shot)):
        if mean is not None:
            splits[split] = {"mean": mean, "interval": [mean - 0.1, mean + 0.1], "episodes": 20}
    return {"env": env, "model": model, "heuristic": "fwm", "member_count": members,
            "splits": splits}


def test_runs_share_a_row_unless_their_cells_overlap():
    runs = [_summary("cubes", 20, 0.95, 0.30), _summary("shapes", 20, 0.70, 0.60),
            _summary("cubes", 20, 0.80, None), _summary("cubes", 1, 0.25, 0.04)]
    _, rows = table3(runs)
    twenty = [r["cells"] for r in rows if r["models"] == 20]
    assert len(twenty) == 2  # the second Cubes run at 20 members does not overwrite the first
    assert twenty[0]["cubes/train"]["mean"] == 0.95 and twenty[0]["shapes/train"]["mean"] == 0.70
    assert twenty[1]["cubes/train"]["mean"] == 0.80 and twenty[1]["cubes/zero_shot"] is None
    assert [r["models"] for r in rows] == [20, 20, 1]
