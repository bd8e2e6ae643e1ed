"""The oracle model's ideal pick/place effects on hand-built scenes."""

import torch

from planning.oracle import HELD_HEIGHT, UNIT, OracleModel, OracleObservation
from sim.blocks import BlockType

C, ROOF = BlockType.CUBE, BlockType.ROOF
IDENTITY = torch.tensor([1.0, 0.0, 0.0, 0.0])


def _obs(positions, kinds, held=None) -> OracleObservation:
    pos = torch.tensor(positions, dtype=torch.float64)[None]
    k = len(kinds)
    held = torch.zeros(1, k, dtype=torch.bool) if held is None else torch.tensor([held])
    return OracleObservation(pos, IDENTITY.expand(1, k, 4), tuple(kinds), held)


def _step(model, z, x, y, place):
    return model.predict_next(z[:, 0:1], torch.tensor([[x, y, float(place)]]))[:, 0]


def test_encode_layout() -> None:
    z = OracleModel(members=2).encode(_obs([[0.45, 0.0, 0.015], [0.5, 0.06, 0.015]], [C, C],
                                           held=[False, True]))
    assert z.shape == (2, 1, 2, 7)
    torch.testing.assert_close(z[0, 0, 0], torch.tensor([15.0, 0.0, 0.5, 0.0, 0.5, 0.5, 0.5]))
    assert z[1, 0, 1, 3] == 1.0


def test_pick_takes_the_top_block_and_nothing_off_blocks() -> None:
    model = OracleModel()
    # A two-cube tower at (0.45, 0) and a single cube at (0.55, 0.05).
    z = model.encode(_obs([[0.45, 0.0, 0.015], [0.45, 0.0, 0.045], [0.55, 0.05, 0.015]],
                          [C, C, C]))
    out = _step(model, z, 0.452, 0.01, place=False)  # inside the footprint, off-centre
    assert out[0, 1, 3] == 1 and out[0, 0, 3] == 0 and out[0, 2, 3] == 0
    torch.testing.assert_close(out[0, 1, :3] * UNIT,
                               torch.tensor([0.452, 0.01, HELD_HEIGHT]))
    torch.testing.assert_close(out[0, [0, 2]], z[0, 0, [0, 2]])
    miss = _step(model, z, 0.45, 0.02, place=False)  # 2 cm off a 1.5 cm half-width
    torch.testing.assert_close(miss, z[:, 0])
    near = OracleModel(pick_tolerance=0.006)
    assert _step(near, z, 0.45, 0.02, place=False)[0, 1, 3] == 1


def test_place_rests_on_what_the_footprint_covers() -> None:
    model = OracleModel()
    z = model.encode(_obs([[0.45, 0.0, 0.015], [0.5, 0.1, 0.3], [0.55, 0.05, 0.015]],
                          [C, C, C], held=[False, True, False]))
    on_cube = _step(model, z, 0.46, 0.0, place=True)  # overlaps cube 0 by 2 cm
    torch.testing.assert_close(on_cube[0, 1, :3] * UNIT, torch.tensor([0.46, 0.0, 0.045]))
    assert on_cube[0, 1, 3] == 0
    on_table = _step(model, z, 0.40, -0.1, place=True)
    torch.testing.assert_close(on_table[0, 1, 2] * UNIT, torch.tensor(0.015))
    picking_while_holding = _step(model, z, 0.45, 0.0, place=False)
    torch.testing.assert_close(picking_while_holding, z[:, 0])


def test_two_pinched_cubes_are_set_down_side_by_side() -> None:
    """Both held (a pinch, sim.env.held_objects): their centre goes to the place point, each
    keeps its offset and rests on what is under its own footprint."""
    model = OracleModel()
    z = model.encode(_obs([[0.3, 0.0, 0.3], [0.33, 0.0, 0.3], [0.385, -0.1, 0.015]], [C, C, C],
                          held=[True, True, False]))
    out = _step(model, z, 0.40, -0.1, place=True)
    torch.testing.assert_close(out[0, :2, :2] * UNIT, torch.tensor([[0.385, -0.1], [0.415, -0.1]]))
    torch.testing.assert_close(out[0, :2, 2] * UNIT, torch.tensor([0.045, 0.015]))
    assert not out[0, :, 3].any()


def test_roof_over_a_gap_lands_on_both_cubes() -> None:
    model = OracleModel()
    gap = 0.0345 / 2
    z = model.encode(_obs([[0.5, -gap, 0.015], [0.5, gap, 0.015], [0.4, 0.1, 0.3]],
                          [C, C, ROOF], held=[False, False, True]))
    out = _step(model, z, 0.5, 0.0, place=True)
    torch.testing.assert_close(out[0, 2, 2] * UNIT, torch.tensor(0.03 + 0.0145))
    empty = model.encode(_obs([[0.5, -gap, 0.015], [0.5, gap, 0.015]], [C, C]))
    torch.testing.assert_close(_step(model, empty, 0.5, 0.0, place=True), empty[:, 0])
