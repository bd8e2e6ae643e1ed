"""Batched forward and analytic inverse kinematics of the UR5, in torch.

Everything runs in float64 on whatever device the inputs live on, and is vectorised over the
batch. Poses are 4x4 homogeneous transforms of the flange (tool flange, frame 6 of the standard
DH chain) in the robot base frame, which coincides with the world frame.

The kinematics follow Universal Robots' published standard DH table for the UR5, with zero joint
offsets: ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` and ``flange = T_1 ... T_6``. The MuJoCo
model is built from the same constants, so this FK equals the simulator's.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "DH_A",
    "DH_ALPHA",
    "DH_D",
    "JOINT_LIMIT",
    "POS_TOL",
    "ROT_TOL",
    "fk",
    "ik",
    "ik_top_down",
    "top_down_flange_pose",
]

DH_D: tuple[float, ...] = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
"""Standard DH link offsets d_i (m) along the previous z axis."""
DH_A: tuple[float, ...] = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
"""Standard DH link lengths a_i (m) along the new x axis."""
DH_ALPHA: tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
"""Standard DH link twists alpha_i (rad) about the new x axis."""

JOINT_LIMIT = 2.0 * math.pi
"""Every joint is limited to [-JOINT_LIMIT, JOINT_LIMIT] rad."""
POS_TOL = 1e-6
"""An IK solution is accepted only if its FK position is within this many metres of the target."""
ROT_TOL = 1e-6
"""An IK solution is accepted only if its FK rotation is within this many radians of the target."""

_DTYPE = torch.float64
_TWO_PI = 2.0 * math.pi
# How far an acos/asin argument may leave [-1, 1] through rounding and still count as reachable
# (it is clamped; the FK check has the final word).
_ARG_SLACK = 1e-9
# Below this |sin q5| the wrist counts as singular: q5 snaps to 0 or pi and q6, now free, is taken
# from q_ref. Exactly singular poses come out of acos with |q5| ~ 1e-8 from rounding; snapping
# moves the flange by far less than the FK tolerances.
_WRIST_SINGULAR = 5e-7
_TINY = 1e-300


def _dh_transform(theta: Tensor, joint: int) -> Tensor:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha) of one joint, batched over ``theta``'s shape."""
    d, a, alpha = DH_D[joint], DH_A[joint], DH_ALPHA[joint]
    ca, sa = math.cos(alpha), math.sin(alpha)
    c, s = torch.cos(theta), torch.sin(theta)
    zero = torch.zeros_like(theta)
    one = torch.ones_like(theta)
    rows = (
        (c, -s * ca, s * sa, a * c),
        (s, c * ca, -c * sa, a * s),
        (zero, zero + sa, zero + ca, zero + d),
        (zero, zero, zero, one),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


def _rigid_inverse(t: Tensor) -> Tensor:
    """Inverse of rigid transforms ``t[..., 4, 4]``."""
    rot_t = t[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(t)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ t[..., :3, 3:4]).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def fk(q: Tensor) -> Tensor:
    """Flange pose ``[..., 4, 4]`` in the base frame for joint angles ``q[..., 6]`` (rad).

    Accepts any leading batch shape; the result is float64 on ``q``'s device.
    """
    if q.ndim < 1 or q.shape[-1] != 6:
        raise ValueError(f"fk expects q of shape [..., 6], got {tuple(q.shape)}")
    q = q.to(_DTYPE)
    pose = _dh_transform(q[..., 0], 0)
    for joint in range(1, 6):
        pose = pose @ _dh_transform(q[..., joint], joint)
    return pose


def top_down_flange_pose(tcp: Tensor, yaw: Tensor | float, tool_offset: float) -> Tensor:
    """Flange pose ``[N, 4, 4]`` that puts a downward-pointing tool's centre point at ``tcp``.

    The flange z axis points straight down (0, 0, -1), the flange y axis (the direction the
    gripper fingers close along) is (cos yaw, sin yaw, 0) and x = y x z = (-sin yaw, cos yaw, 0).
    The tool centre point lies ``tool_offset`` metres along flange +z, so the flange sits
    ``tool_offset`` above ``tcp``. ``yaw`` is a float, a 0-d tensor or a tensor of shape [N].
    """
    if tcp.ndim != 2 or tcp.shape[1] != 3:
        raise ValueError(
            f"top_down_flange_pose expects tcp of shape [N, 3], got {tuple(tcp.shape)}"
        )
    tcp = tcp.to(_DTYPE)
    n = tcp.shape[0]
    yaw_t = torch.as_tensor(yaw, dtype=_DTYPE, device=tcp.device)
    if yaw_t.ndim == 0:
        yaw_t = yaw_t.expand(n)
    elif yaw_t.shape != (n,):
        raise ValueError(
            f"top_down_flange_pose expects yaw as a float or of shape [N] = [{n}], "
            f"got {tuple(yaw_t.shape)}"
        )
    c, s = torch.cos(yaw_t), torch.sin(yaw_t)
    zero = torch.zeros_like(c)
    pose = torch.zeros((n, 4, 4), dtype=_DTYPE, device=tcp.device)
    pose[:, :3, 0] = torch.stack((-s, c, zero), dim=-1)
    pose[:, :3, 1] = torch.stack((c, s, zero), dim=-1)
    pose[:, 2, 2] = -1.0
    pose[:, :3, 3] = tcp
    pose[:, 2, 3] += tool_offset
    pose[:, 3, 3] = 1.0
    return pose


def _ik_candidates(target: Tensor, q6_free: Tensor) -> tuple[Tensor, Tensor]:
    """All 8 analytic branches ``[N, 8, 6]`` for flange poses ``[N, 4, 4]``, and their feasibility.

    Branch index bits are (shoulder q1 sign, wrist q5 sign, elbow q3 sign). Infeasible branches
    hold finite garbage and are flagged False. ``q6_free[N]`` is used for q6 at wrist singularities.
    """
    d1, _, _, d4, _, d6 = DH_D
    a2, a3 = DH_A[1], DH_A[2]
    signs = torch.tensor((1.0, -1.0), dtype=_DTYPE, device=target.device)

    # q1 from the wrist centre (origin of frame 5) seen from above.
    p = target[:, :3, 3]
    p5 = p - d6 * target[:, :3, 2]
    r = torch.sqrt((p5[:, 0] ** 2 + p5[:, 1] ** 2).clamp_min(_TINY))
    ratio1 = d4 / r
    ok1 = ratio1 <= 1.0 + _ARG_SLACK
    phi = torch.acos(ratio1.clamp(-1.0, 1.0))
    psi = torch.atan2(p5[:, 1], p5[:, 0])
    q1 = psi[:, None] + math.pi / 2 + signs * phi[:, None]  # [N, 2]

    # q5 from the flange position along frame 1's z axis: d4 + d6 cos q5.
    s1, c1 = torch.sin(q1), torch.cos(q1)
    cos5 = (p[:, None, 0] * s1 - p[:, None, 1] * c1 - d4) / d6
    ok5 = cos5.abs() <= 1.0 + _ARG_SLACK  # [N, 2]
    q5 = signs * torch.acos(cos5.clamp(-1.0, 1.0))[..., None]  # [N, 2, 2]

    # q6 from the base's view of the flange frame, T61 = (T01^-1 T06)^-1.
    t16 = _rigid_inverse(_dh_transform(q1, 0)) @ target[:, None]  # [N, 2, 4, 4]
    t61 = _rigid_inverse(t16)
    sin5 = torch.sin(q5)
    singular = sin5.abs() < _WRIST_SINGULAR
    flat5 = math.pi * (cos5 <= 0).to(_DTYPE)
    q5 = torch.where(singular, signs * flat5[..., None], q5)
    sign5 = torch.copysign(torch.ones_like(sin5), sin5)
    q6 = torch.atan2(-t61[:, :, None, 1, 2] * sign5, t61[:, :, None, 0, 2] * sign5)
    q6 = torch.where(singular, q6_free[:, None, None], q6)  # [N, 2, 2]

    # q3 from the planar 2-link arm: distance from frame 1 to frame 3's origin.
    t45_56 = _dh_transform(q5, 4) @ _dh_transform(q6, 5)
    t14 = t16[:, :, None] @ _rigid_inverse(t45_56)  # [N, 2, 2, 4, 4]
    p13 = t14[..., :3, 3] - d4 * t14[..., :3, 1]
    r13_sq = (p13**2).sum(-1)
    r13 = torch.sqrt(r13_sq.clamp_min(_TINY))
    cos3 = (r13_sq - a2**2 - a3**2) / (2.0 * a2 * a3)
    ok3 = cos3.abs() <= 1.0 + _ARG_SLACK  # [N, 2, 2]
    q3 = signs * torch.acos(cos3.clamp(-1.0, 1.0))[..., None]  # [N, 2, 2, 2]

    # q2 from the same triangle, q4 from what remains of T14.
    sin_arg = a3 * torch.sin(q3) / r13[..., None]
    q2 = -torch.atan2(p13[..., None, 1], -p13[..., None, 0]) + torch.asin(sin_arg.clamp(-1.0, 1.0))
    t13 = _dh_transform(q2, 1) @ _dh_transform(q3, 2)
    t34 = _rigid_inverse(t13) @ t14[:, :, :, None]
    q4 = torch.atan2(t34[..., 1, 0], t34[..., 0, 0])  # [N, 2, 2, 2]

    shape = q3.shape
    q = torch.stack(
        (
            q1[:, :, None, None].expand(shape),
            q2,
            q3,
            q4,
            q5[:, :, :, None].expand(shape),
            q6[:, :, :, None].expand(shape),
        ),
        dim=-1,
    )
    feasible = (
        ok1[:, None, None, None] & ok5[:, :, None, None] & ok3[..., None] & (r13 > 0)[..., None]
    ).expand(shape)
    return q.reshape(-1, 8, 6), feasible.reshape(-1, 8)


def _wrap_towards(q: Tensor, ref: Tensor) -> Tensor:
    """Shift each angle by a multiple of 2 pi to lie nearest ``ref``, within the joint limits."""
    q = q + _TWO_PI * torch.round((ref - q) / _TWO_PI)
    q = torch.where(q > JOINT_LIMIT, q - _TWO_PI, q)
    return torch.where(q < -JOINT_LIMIT, q + _TWO_PI, q)


def _pose_matches(pose: Tensor, target: Tensor) -> Tensor:
    """Whether ``pose`` is within POS_TOL / ROT_TOL of ``target`` (both [..., 4, 4])."""
    pos_err = torch.linalg.vector_norm(pose[..., :3, 3] - target[..., :3, 3], dim=-1)
    # For a rotation by angle t, ||R1 - R2||_F = 2 sqrt(2) sin(t / 2).
    chord = torch.linalg.matrix_norm(pose[..., :3, :3] - target[..., :3, :3]) / (2.0 * math.sqrt(2))
    rot_err = 2.0 * torch.asin(chord.clamp(0.0, 1.0))
    return (pos_err < POS_TOL) & (rot_err < ROT_TOL)


def ik(target: Tensor, q_ref: Tensor) -> tuple[Tensor, Tensor]:
    """Joint angles reaching flange poses ``target[N, 4, 4]``, closest to ``q_ref``.

    Solves the UR5's closed-form IK (all 8 branches), wraps each joint by multiples of 2 pi to be
    nearest the matching entry of ``q_ref`` (``[N, 6]`` or ``[6]``, which must be finite) within
    the +-2 pi joint limits, keeps only branches whose FK reproduces the target (position within
    POS_TOL, rotation within ROT_TOL) and returns the one nearest ``q_ref`` in Euclidean joint
    distance. Returns ``(q[N, 6], ok[N])``; rows with no valid solution (out of reach, singular,
    non-rigid or non-finite target) get ``q = q_ref`` and ``ok = False``. The output is always
    finite, float64, on ``target``'s device.
    """
    if target.ndim != 3 or target.shape[1:] != (4, 4):
        raise ValueError(f"ik expects target of shape [N, 4, 4], got {tuple(target.shape)}")
    target = target.to(_DTYPE)
    n = target.shape[0]
    q_ref = q_ref.to(dtype=_DTYPE, device=target.device)
    if q_ref.shape == (6,):
        q_ref = q_ref.expand(n, 6)
    elif q_ref.shape != (n, 6):
        raise ValueError(
            f"ik expects q_ref of shape [N, 6] = [{n}, 6] or [6], got {tuple(q_ref.shape)}"
        )

    cand, feasible = _ik_candidates(target, q_ref[:, 5])
    cand = _wrap_towards(cand, q_ref[:, None, :])
    feasible = feasible & torch.isfinite(cand).all(-1) & _pose_matches(fk(cand), target[:, None])

    dist = ((cand - q_ref[:, None, :]) ** 2).sum(-1)
    dist = torch.where(feasible, dist, math.inf)
    best = dist.argmin(dim=1)
    q = cand[torch.arange(n, device=target.device), best]
    ok = feasible.any(dim=1)
    return torch.where(ok[:, None], q, q_ref), ok


def ik_top_down(
    tcp: Tensor, yaw: Tensor | float, q_ref: Tensor, tool_offset: float
) -> tuple[Tensor, Tensor]:
    """IK for a downward-pointing tool with centre point at ``tcp[N, 3]`` and finger axis ``yaw``.

    Equivalent to ``ik(top_down_flange_pose(tcp, yaw, tool_offset), q_ref)``.
    """
    return ik(top_down_flange_pose(tcp, yaw, tool_offset), q_ref)
