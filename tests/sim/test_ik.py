"""Tests for the UR5 forward and analytic inverse kinematics in sim.ik."""

from __future__ import annotations

import math

import pytest
import torch

from sim.ik import DH_A, DH_ALPHA, DH_D, fk, ik, ik_top_down, top_down_flange_pose

F64 = torch.float64
HOME = torch.tensor([0.0, -2.137, 1.432, -0.915, -1.591, 0.071], dtype=F64)
TOOL_OFFSET = 0.16


def _wrap_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle difference a - b wrapped into [-pi, pi)."""
    return torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi


def _well_conditioned(q: torch.Tensor, margin: float = 0.1) -> torch.Tensor:
    """Rows of q away from the elbow, wrist and shoulder singularities (where branches merge)."""
    pose = fk(q)
    wrist = pose[:, :3, 3] - DH_D[5] * pose[:, :3, 2]
    radial = torch.linalg.vector_norm(wrist[:, :2], dim=-1)
    return (
        (torch.sin(q[:, 2]).abs() > margin)
        & (torch.sin(q[:, 4]).abs() > margin)
        & (radial > DH_D[3] + margin)
    )


def _workspace_tcp(n: int, gen: torch.Generator) -> torch.Tensor:
    lo = torch.tensor([0.35, -0.15, 0.0], dtype=F64)
    hi = torch.tensor([0.65, 0.15, 0.35], dtype=F64)
    return lo + (hi - lo) * torch.rand(n, 3, generator=gen, dtype=F64)


def test_dh_constants() -> None:
    assert DH_D == (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
    assert DH_A == (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
    assert DH_ALPHA == (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


def test_fk_zero_matches_hand_computed_pose() -> None:
    # All joints at zero: the chain reduces to Tz(d1) Rx(pi/2) Tx(a2) Tx(a3) Tz(d4) Rx(pi/2)
    # Tz(d5) Rx(-pi/2) Tz(d6), i.e. rotation Rx(pi/2) and the offsets below.
    d1, _, _, d4, d5, d6 = DH_D
    a2, a3 = DH_A[1], DH_A[2]
    expected = torch.tensor(
        [
            [1.0, 0.0, 0.0, a2 + a3],
            [0.0, 0.0, -1.0, -(d4 + d6)],
            [0.0, 1.0, 0.0, d1 - d5],
            [0.0, 0.0, 0.0, 1.0],
        ],
        dtype=F64,
    )
    pose = fk(torch.zeros(6))
    assert pose.dtype == F64
    torch.testing.assert_close(pose, expected, atol=1e-15, rtol=0.0)
    torch.testing.assert_close(
        pose[:3, 3], torch.tensor([-0.81725, -0.19145, -0.005491], dtype=F64), atol=1e-15, rtol=0
    )


def test_fk_batch_shapes() -> None:
    q = torch.zeros(2, 3, 6)
    assert fk(q).shape == (2, 3, 4, 4)
    torch.testing.assert_close(fk(q)[1, 2], fk(torch.zeros(6)))


def test_fk_home_is_top_down() -> None:
    pose = fk(HOME)
    # Flange z points (nearly) straight down.
    assert pose[2, 2] < -0.99
    torch.testing.assert_close(
        pose[:3, 3], torch.tensor([-0.169341, -0.107487, 0.624498], dtype=F64), atol=1e-6, rtol=0
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_random_joints(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    q = (2 * torch.rand(4000, 6, generator=gen, dtype=F64) - 1) * math.pi
    q = q[_well_conditioned(q)]
    assert q.shape[0] > 1000
    target = fk(q)
    q_ref = q + 1e-3 * torch.randn(q.shape, generator=gen, dtype=F64)
    q_ik, ok = ik(target, q_ref)
    assert ok.all()
    assert _wrap_diff(q_ik, q).abs().max() < 1e-6
    assert (q_ik - q).abs().max() < 1e-6  # wrapped towards q_ref, hence onto q itself
    torch.testing.assert_close(fk(q_ik), target, atol=1e-9, rtol=0.0)


def test_q_ref_single_vector_and_wrapping() -> None:
    q = torch.tensor([[0.3, -1.2, 1.0, -1.4, -1.5, 0.2]], dtype=F64)
    shift = torch.tensor(
        [-2 * math.pi, 2 * math.pi, 0.0, 2 * math.pi, 0.0, -2 * math.pi], dtype=F64
    )
    q_ref = q[0] + shift
    q_ik, ok = ik(fk(q), q_ref)
    assert ok.all()
    torch.testing.assert_close(q_ik[0], q_ref, atol=1e-9, rtol=0.0)


def test_wrapping_respects_joint_limits() -> None:
    # Every branch's q1 nearest q_ref = 6.2 would lie beyond the +2 pi limit and is shifted back.
    q = torch.tensor([[0.3, -1.2, 1.0, -1.4, -1.5, 0.2]], dtype=F64)
    q_ref = q[0].clone()
    q_ref[0] = 6.2
    q_ik, ok = ik(fk(q), q_ref)
    assert ok.all()
    assert q_ik.abs().max() <= 2 * math.pi
    torch.testing.assert_close(fk(q_ik), fk(q), atol=1e-9, rtol=0.0)


@pytest.mark.parametrize("random_yaw", [False, True])
def test_top_down_workspace(random_yaw: bool) -> None:
    gen = torch.Generator().manual_seed(3)
    n = 2000
    tcp = _workspace_tcp(n, gen)
    yaw: torch.Tensor | float = (
        (2 * torch.rand(n, generator=gen, dtype=F64) - 1) * math.pi if random_yaw else 0.0
    )
    target = top_down_flange_pose(tcp, yaw, TOOL_OFFSET)
    q, ok = ik_top_down(tcp, yaw, HOME, TOOL_OFFSET)
    assert ok.all()
    assert q.abs().max() <= 2 * math.pi
    pose = fk(q)
    torch.testing.assert_close(pose, target, atol=1e-9, rtol=0.0)
    down = torch.tensor([0.0, 0.0, -1.0], dtype=F64).expand(n, 3)
    torch.testing.assert_close(pose[:, :3, 2], down, atol=1e-9, rtol=0.0)
    tcp_fk = pose[:, :3, 3] + TOOL_OFFSET * pose[:, :3, 2]
    torch.testing.assert_close(tcp_fk, tcp, atol=1e-9, rtol=0.0)


def test_top_down_flange_pose_frame() -> None:
    yaw = torch.tensor([0.0, 0.7, -2.0], dtype=F64)
    tcp = torch.tensor([[0.5, 0.0, 0.1], [0.4, 0.1, 0.0], [0.6, -0.1, 0.2]], dtype=F64)
    pose = top_down_flange_pose(tcp, yaw, TOOL_OFFSET)
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero = torch.zeros(3, dtype=F64)
    torch.testing.assert_close(pose[:, :3, 0], torch.stack((-s, c, zero), -1))
    torch.testing.assert_close(pose[:, :3, 1], torch.stack((c, s, zero), -1))
    torch.testing.assert_close(
        pose[:, :3, 2], torch.tensor([0.0, 0.0, -1.0], dtype=F64).expand(3, 3)
    )
    torch.testing.assert_close(torch.linalg.cross(pose[:, :3, 0], pose[:, :3, 1]), pose[:, :3, 2])
    torch.testing.assert_close(torch.linalg.det(pose[:, :3, :3]), torch.ones(3, dtype=F64))
    expected_pos = tcp + torch.tensor([0.0, 0.0, TOOL_OFFSET], dtype=F64)
    torch.testing.assert_close(pose[:, :3, 3], expected_pos)
    torch.testing.assert_close(
        pose[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(3, 4)
    )


def test_unreachable_targets_return_q_ref() -> None:
    tcp = torch.tensor(
        [
            [2.0, 0.0, 0.2],  # far out of reach
            [0.0, 2.0, 1.0],
            [0.0, 0.0, 0.3],  # wrist centre on the base axis
            [0.05, 0.0, 0.3],  # wrist centre closer to the base axis than d4
            [0.5, 0.0, 0.1],  # reachable control
        ],
        dtype=F64,
    )
    q_ref = HOME + 0.01 * torch.arange(5, dtype=F64)[:, None]
    q, ok = ik_top_down(tcp, 0.0, q_ref, TOOL_OFFSET)
    assert ok.tolist() == [False, False, False, False, True]
    assert torch.isfinite(q).all()
    torch.testing.assert_close(q[:4], q_ref[:4], atol=0.0, rtol=0.0)


def test_invalid_targets_are_rejected_without_nan() -> None:
    good = fk(HOME)
    not_rigid = good.clone()
    not_rigid[:3, :3] *= 1.1
    nan_pose = good.clone()
    nan_pose[0, 3] = math.nan
    inf_pose = good.clone()
    inf_pose[1, 1] = math.inf
    target = torch.stack((good, not_rigid, nan_pose, inf_pose))
    q, ok = ik(target, HOME)
    assert ok.tolist() == [True, False, False, False]
    assert torch.isfinite(q).all()
    torch.testing.assert_close(q[0], HOME, atol=1e-9, rtol=0.0)
    torch.testing.assert_close(q[1:], HOME.expand(3, 6), atol=0.0, rtol=0.0)


def test_wrist_singularity_is_finite() -> None:
    q = torch.tensor(
        [[0.4, -1.3, 1.1, -1.0, 0.0, 0.5], [0.4, -1.3, 1.1, -1.0, math.pi, 0.5]], dtype=F64
    )
    target = fk(q)
    q_ref = q + 0.01
    q_ik, ok = ik(target, q_ref)
    assert ok.all()
    # q6 is free at the singularity and is taken from q_ref; q4 absorbs the difference.
    torch.testing.assert_close(q_ik[:, 5], q_ref[:, 5], atol=0.0, rtol=0.0)
    torch.testing.assert_close(fk(q_ik), target, atol=1e-12, rtol=0.0)
    assert (q_ik - q_ref).abs().max() < 0.1


def test_large_batch_is_vectorised() -> None:
    gen = torch.Generator().manual_seed(4)
    n = 10000
    tcp = _workspace_tcp(n, gen)
    tcp[::7, 0] += 2.0  # sprinkle in unreachable rows
    yaw = (2 * torch.rand(n, generator=gen, dtype=F64) - 1) * math.pi
    q, ok = ik_top_down(tcp, yaw, HOME, TOOL_OFFSET)
    assert q.shape == (n, 6) and q.dtype == F64
    assert ok.shape == (n,) and ok.dtype == torch.bool
    assert torch.isfinite(q).all()
    assert not ok[::7].any()


def test_float32_input_gives_float64_output() -> None:
    q, ok = ik(fk(HOME)[None].float(), HOME.float())
    assert q.dtype == F64 and ok.item()


@pytest.mark.parametrize(
    "call",
    [
        lambda: fk(torch.zeros(5)),
        lambda: fk(torch.tensor(0.0)),
        lambda: ik(torch.eye(4), HOME),
        lambda: ik(torch.eye(4).expand(2, 4, 4), torch.zeros(3, 6)),
        lambda: ik(torch.eye(4).expand(2, 4, 4), torch.zeros(2, 5)),
        lambda: ik(torch.zeros(2, 3, 4), HOME),
        lambda: top_down_flange_pose(torch.zeros(3), 0.0, TOOL_OFFSET),
        lambda: top_down_flange_pose(torch.zeros(2, 3), torch.zeros(3), TOOL_OFFSET),
        lambda: ik_top_down(torch.zeros(2, 2), 0.0, HOME, TOOL_OFFSET),
    ],
)
def test_bad_shapes_raise(call) -> None:
    with pytest.raises(ValueError, match="shape"):
        call()
