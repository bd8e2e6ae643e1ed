"""The MuJoCo scene: a UR5 with a parallel-jaw gripper on a table, a block set and cameras.

Everything is authored here with :class:`mujoco.MjSpec` (no downloaded assets). The UR5 chain is
built directly from the standard DH table, so MuJoCo's forward kinematics equals
:func:`sim.ik.fk` exactly; link masses come from the UR5 datasheet and collision shapes are
capsules, cylinders and boxes (cheap in MJWarp). Blocks are free bodies with real masses; prisms
are convex meshes.

Collision filtering (``contype``/``conaffinity`` bits): blocks collide with everything, the arm
links collide with blocks only, the finger pads and palm collide with blocks, the table and each
other. Ray casts for height queries see geom group 0 only (table and blocks).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.blocks import BLOCK_SETS, BLOCK_SPECS, WORKSPACE_CENTER, BlockType
from sim.ik import DH_A, DH_ALPHA, DH_D

HOME_QPOS = (0.452, -1.411, -1.568, 1.408, -1.571, 0.452)
"""Arm home pose [rad]: top-down hand with the TCP at (0.25, 0, 0.40) m, behind the workspace and
above both side cameras' view of it. It is the elbow-up, wrist-down IK branch that all workspace
targets are reached with (BulletArm's home [0, −2.137, 1.432, …] is in another base convention
and, in the DH frame, reaches over the base)."""

TOOL_OFFSET = 0.09
"""Distance from the flange to the tool centre point (TCP) along the flange z axis [m]."""

FINGER_STROKE = 0.0375
"""Travel of each finger [m]: the inner gap goes from 7.5 cm (open) to 0 (closed)."""

PAD_SIZE = (0.01, 0.0025, 0.03)
"""Half extents of a finger pad (along flange x, y, z) [m]: 2 × 0.5 × 6 cm."""

ARM_KP = (3500.0, 3500.0, 3500.0, 3000.0, 3000.0, 3000.0)
ARM_KV = (200.0, 200.0, 200.0, 15.0, 15.0, 15.0)
"""Actuator velocity gains; the primitive feeds the reference velocity forward through the
position target, so this damps tracking error rather than motion."""
JOINT_DAMPING = (2.0, 2.0, 2.0, 0.5, 0.5, 0.5)
ARM_FORCE = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
LINK_MASS = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)
LINK_RADIUS = (0.06, 0.054, 0.04, 0.04, 0.04, 0.035)

GRIPPER_KP = 2000.0
GRIPPER_FORCE = 40.0
"""Force limit of the gripper actuator [N]."""

_BLOCK_BIT, _ARM_BIT = 1, 2

SINGLE_COLOR = (0.85, 0.55, 0.2, 1.0)
DISTINCT_COLORS = (
    (0.90, 0.10, 0.10, 1.0),
    (0.10, 0.70, 0.10, 1.0),
    (0.10, 0.25, 0.95, 1.0),
    (0.95, 0.85, 0.10, 1.0),
    (0.85, 0.10, 0.85, 1.0),
    (0.10, 0.85, 0.85, 1.0),
    (0.95, 0.50, 0.05, 1.0),
    (0.50, 0.25, 0.05, 1.0),
)
"""Uniquely coloured blocks (well separated hues, for HSV segmentation of real-camera style)."""


@dataclass
class CameraConfig:
    """A side camera looking at a point of the workspace."""

    name: str
    pos: tuple[float, float, float]
    target: tuple[float, float, float] = (WORKSPACE_CENTER[0], WORKSPACE_CENTER[1], 0.02)
    fovy: float = 42.0


CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}


@dataclass(frozen=True)
class SolverConfig:
    """MuJoCo solver options of the scene (``MjModel.opt``) and the finger pads' contact
    parameters; both physics backends read them.

    Chosen by measurement (``benchmarks/solver_sweep.py``, tables in ``benchmarks/RESULTS.md``):
    pyramidal friction cones, impratio 1, 5 Newton and 5 line-search iterations and no noslip
    pass run MJWarp 5.5x faster on an H100 than the earlier elliptic / 10 / 20 / 20 / 4, with
    every task's optimal expert still at 98-100 % over 100 episodes and carried blocks slipping
    less (95th percentile 2.8 mm against 3.8 mm). Elliptic cones at impratio 10 with 5
    iterations and no noslip diverge (NaN); a shorter primitive schedule fails Shapes towers.
    """

    cone: str = "pyramidal"
    impratio: float = 1.0
    iterations: int = 5
    ls_iterations: int = 5
    noslip_iterations: int = 0
    ccd_iterations: int = 35
    """GJK/EPA iterations of convex collisions (the prisms, convex meshes, against blocks and
    pads); MuJoCo's default."""
    ccd_tolerance: float = 1e-6
    """GJK/EPA stopping tolerance (MuJoCo's default)."""
    multiccd: bool = True
    """Several contacts per convex pair (MuJoCo's default): a prism resting on a face touches
    at more than one point."""
    pad_solref: tuple[float, float] = (0.004, 1.0)
    """The finger pads' contact ``solref`` (time constant [s], damping ratio): the stiffest
    MuJoCo allows at the 2 ms step, since softer pads let a carried block slip (95th
    percentile 3.9 mm here, 7.8 mm at 8 ms, 73 mm at MuJoCo's default 20 ms). MuJoCo raises a
    time constant below 2 × timestep to 2 × timestep (at a 3 ms step: 6 ms)."""
    pad_margin: float = 0.0
    """The finger pads' contact margin [m]: contacts (constraint rows) form this far before
    the pads touch a block."""

    def __post_init__(self) -> None:
        if self.cone not in CONES:
            raise ValueError(f"unknown cone {self.cone!r}; choose one of {sorted(CONES)}")
        if min(self.iterations, self.ls_iterations, self.ccd_iterations) < 1 \
                or self.noslip_iterations < 0:
            raise ValueError("solver and ccd iterations must be >= 1 and noslip_iterations >= 0")
        if not self.ccd_tolerance > 0:
            raise ValueError(f"ccd_tolerance must be > 0, got {self.ccd_tolerance}")
        if not (self.pad_solref[0] > 0 and self.pad_solref[1] > 0) or self.pad_margin < 0:
            raise ValueError(f"pad_solref must be > 0 and pad_margin >= 0, got "
                             f"{self.pad_solref} and {self.pad_margin}")


@dataclass
class SceneConfig:
    """What the compiled scene contains."""

    env: str = "cubes"
    colors: str = "single"
    """'single' (one colour for all blocks, as in the paper) or 'distinct' (one per object)."""
    timestep: float = 0.002
    solver: SolverConfig = field(default_factory=SolverConfig)
    image_size: int = 90
    cameras: tuple[CameraConfig, ...] = field(
        default_factory=lambda: (
            CameraConfig("side_right", (0.92, -0.36, 0.42)),
            CameraConfig("side_left", (0.92, 0.36, 0.42)),
        )
    )

    def __post_init__(self) -> None:
        if not self.timestep > 0:
            raise ValueError(f"timestep must be > 0 s, got {self.timestep}")


def default_config() -> SceneConfig:
    """Scene defaults: Cubes, one colour, 2 ms step, two 90 × 90 side cameras."""
    return SceneConfig()


def _quat_x(angle: float) -> list[float]:
    return [float(np.cos(angle / 2)), float(np.sin(angle / 2)), 0.0, 0.0]


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> list[float]:
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return [*right.tolist(), *up.tolist()]


def _prism_vertices(size: tuple[float, float, float]) -> list[float]:
    hx, hy, hz = size[0] / 2, size[1] / 2, size[2] / 2
    verts = []
    for x in (-hx, hx):
        verts += [x, -hy, -hz, x, hy, -hz, x, 0.0, hz]
    return verts


def _add_arm(spec: mujoco.MjSpec) -> mujoco.MjsBody:
    """Add the UR5 chain; returns the flange body (DH frame 6)."""
    base = spec.worldbody.add_body(name="base", pos=[0, 0, 0])
    base.add_geom(
        name="base_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.075, 0.02, 0],
        pos=[0, 0, 0.02], mass=4.0, group=1, contype=0, conaffinity=0, rgba=[0.3, 0.3, 0.3, 1],
    )
    parent = base
    for i in range(6):
        if i == 0:
            pos, quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        else:
            pos, quat = [DH_A[i - 1], 0.0, DH_D[i - 1]], _quat_x(DH_ALPHA[i - 1])
        body = parent.add_body(name=f"link{i + 1}", pos=pos, quat=quat, gravcomp=1.0)
        limit = np.pi if i == 2 else 2 * np.pi
        body.add_joint(
            name=f"joint{i + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
            range=[-limit, limit], damping=JOINT_DAMPING[i], armature=0.1,
        )
        # The link runs from this joint to the next DH origin: along x by a_i, along z by d_i.
        end = np.array([DH_A[i], 0.0, DH_D[i]])
        length = float(np.linalg.norm(end))
        geom_kwargs = dict(
            name=f"link{i + 1}_geom", mass=LINK_MASS[i], group=1, contype=_ARM_BIT,
            conaffinity=0, rgba=[0.55, 0.6, 0.65, 1.0],
        )
        if length > 1e-6:
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[LINK_RADIUS[i], 0, 0],
                fromto=[0, 0, 0, *end.tolist()], **geom_kwargs,
            )
        else:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[LINK_RADIUS[i], 0, 0],
                          **geom_kwargs)
        parent = body
    return parent


def _add_gripper(spec: mujoco.MjSpec, link6: mujoco.MjsBody, solver: SolverConfig) -> None:
    """A Robotiq-2F-85-like parallel gripper on the flange, closing along the flange y axis;
    its pads' contact parameters come from ``solver``."""
    flange = link6.add_body(name="hand", pos=[0, 0, DH_D[5]], gravcomp=1.0)
    flange.add_geom(
        name="palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.045, 0.02], pos=[0, 0, 0.02],
        mass=0.6, group=1, contype=_BLOCK_BIT, conaffinity=_BLOCK_BIT, rgba=[0.2, 0.2, 0.2, 1],
    )
    flange.add_site(name="tcp", pos=[0, 0, TOOL_OFFSET], size=[0.004, 0, 0], group=3)
    pad_z = TOOL_OFFSET + 0.01 - PAD_SIZE[2]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = flange.add_body(name=f"finger_{side}", pos=[0, 0, 0], gravcomp=1.0)
        finger.add_joint(
            name=f"finger_{side}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -sign, 0],
            range=[0, FINGER_STROKE], damping=5.0, armature=0.01,
        )
        finger.add_geom(
            name=f"pad_{side}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PAD_SIZE),
            pos=[0, sign * (FINGER_STROKE + PAD_SIZE[1]), pad_z], mass=0.05, group=1,
            contype=_BLOCK_BIT, conaffinity=_BLOCK_BIT, condim=4,
            friction=[2.0, 0.05, 0.001], solref=list(solver.pad_solref),
            solimp=[0.95, 0.99, 0.001, 0.5, 2], margin=solver.pad_margin, priority=1,
            rgba=[0.1, 0.1, 0.1, 1],
        )
    spec.add_equality(
        type=mujoco.mjtEq.mjEQ_JOINT, name1="finger_right", name2="finger_left",
        data=[0, 1] + [0] * 10,
    )
    for name, pos, target in (
        ("hand_front", [0.16, 0.0, TOOL_OFFSET - 0.02], [0, 0, TOOL_OFFSET + 0.005]),
        ("hand_side", [0.11, 0.11, TOOL_OFFSET - 0.03], [0, 0, TOOL_OFFSET + 0.005]),
    ):
        p, t = np.array(pos), np.array(target)
        fwd = (t - p) / np.linalg.norm(t - p)
        right = np.cross(fwd, [0.0, 0.0, -1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        flange.add_camera(name=name, pos=pos, xyaxes=[*right, *up], fovy=45.0)


def build_spec(config: SceneConfig) -> mujoco.MjSpec:
    """Author the full scene for ``config`` as an editable MjSpec."""
    if config.env not in BLOCK_SETS:
        raise ValueError(f"unknown env {config.env!r}; choose one of {sorted(BLOCK_SETS)}")
    if config.colors not in ("single", "distinct"):
        raise ValueError(f"unknown colors {config.colors!r}; choose 'single' or 'distinct'")
    spec = mujoco.MjSpec()
    spec.modelname = f"fwm_{config.env}"
    spec.compiler.degree = False
    opt = spec.option
    opt.timestep = config.timestep
    solver = config.solver
    opt.cone = CONES[solver.cone]
    opt.impratio = solver.impratio
    opt.iterations = solver.iterations
    opt.ls_iterations = solver.ls_iterations
    opt.noslip_iterations = solver.noslip_iterations
    opt.ccd_iterations = solver.ccd_iterations
    opt.ccd_tolerance = solver.ccd_tolerance
    if not solver.multiccd:
        opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = max(640, config.image_size)
    spec.visual.global_.offheight = max(480, config.image_size)
    spec.visual.headlight.ambient = [0.2, 0.2, 0.2]
    spec.visual.headlight.diffuse = [0.3, 0.3, 0.3]
    spec.stat.center = [0.4, 0.0, 0.1]
    spec.stat.extent = 1.0

    spec.worldbody.add_light(name="sun", pos=[0.5, 0, 1.5], dir=[0, 0, -1],
                             type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             diffuse=[0.5, 0.5, 0.5], castshadow=0)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.01],
        rgba=[0.55, 0.55, 0.52, 1], contype=_BLOCK_BIT, conaffinity=_BLOCK_BIT, group=0,
    )
    for cam in config.cameras:
        pos, target = np.array(cam.pos, float), np.array(cam.target, float)
        spec.worldbody.add_camera(name=cam.name, pos=cam.pos,
                                  xyaxes=_look_at_xyaxes(pos, target), fovy=cam.fovy)

    _add_gripper(spec, _add_arm(spec), solver)
    for i, act_name in enumerate(f"joint{k}" for k in range(1, 7)):
        spec.add_actuator(
            name=f"act_{act_name}", target=act_name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED, biastype=mujoco.mjtBias.mjBIAS_AFFINE,
            gainprm=[ARM_KP[i]] + [0] * 9, biasprm=[0, -ARM_KP[i], -ARM_KV[i]] + [0] * 7,
            forcelimited=True, forcerange=[-ARM_FORCE[i], ARM_FORCE[i]],
            ctrlrange=[-2 * np.pi, 2 * np.pi], ctrllimited=True,
        )
    grip = spec.add_tendon(name="grip")
    grip.wrap_joint("finger_left", 0.5)
    grip.wrap_joint("finger_right", 0.5)
    spec.add_actuator(
        name="act_gripper", target="grip", trntype=mujoco.mjtTrn.mjTRN_TENDON,
        gaintype=mujoco.mjtGain.mjGAIN_FIXED, biastype=mujoco.mjtBias.mjBIAS_AFFINE,
        gainprm=[GRIPPER_KP] + [0] * 9, biasprm=[0, -GRIPPER_KP, -50.0] + [0] * 7,
        forcelimited=True, forcerange=[-GRIPPER_FORCE, GRIPPER_FORCE],
        ctrlrange=[0, FINGER_STROKE], ctrllimited=True,
    )

    kinds = BLOCK_SETS[config.env]
    for k, kind in enumerate(kinds):
        block = BLOCK_SPECS[kind]
        color = SINGLE_COLOR if config.colors == "single" else DISTINCT_COLORS[k]
        body = spec.worldbody.add_body(name=f"obj{k}", pos=[0.5, 0.4 + 0.1 * k, block.size[2] / 2])
        body.add_freejoint(name=f"obj{k}")
        geom_kwargs = dict(name=f"obj{k}_geom", mass=block.mass, rgba=list(color), group=0,
                           contype=_BLOCK_BIT, conaffinity=_BLOCK_BIT | _ARM_BIT, condim=4,
                           friction=[0.8, 0.02, 0.001])
        if block.prism:
            mesh_name = f"mesh_{kind.name.lower()}"
            if spec.mesh(mesh_name) is None:
                spec.add_mesh(name=mesh_name, uservert=_prism_vertices(block.size))
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, **geom_kwargs)
        else:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[s / 2 for s in block.size], **geom_kwargs)
    key_qpos = list(HOME_QPOS) + [0.0, 0.0]
    for k, kind in enumerate(kinds):
        key_qpos += [0.5, 0.4 + 0.1 * k, BLOCK_SPECS[kind].size[2] / 2, 1, 0, 0, 0]
    spec.add_key(name="home", qpos=key_qpos, ctrl=list(HOME_QPOS) + [0.0])
    return spec


@dataclass(frozen=True)
class SceneIndex:
    """Addresses into the compiled model that the batched environment needs."""

    kinds: tuple[BlockType, ...]
    arm_qpos: np.ndarray
    finger_qpos: np.ndarray
    obj_qpos: np.ndarray
    """Start address of each block's free joint in qpos, shape (nobj,)."""
    obj_qvel: np.ndarray
    obj_body: np.ndarray
    obj_geom: np.ndarray
    pad_geoms: tuple[int, int]
    robot_geoms: np.ndarray
    tcp_site: int
    camera_ids: tuple[int, ...]
    hand_camera_ids: tuple[int, int]


def index_model(model: mujoco.MjModel, config: SceneConfig) -> SceneIndex:
    """Look up the joint, body, geom and camera ids of a compiled scene."""
    kinds = BLOCK_SETS[config.env]

    def jid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    def gid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def cid(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)

    obj_geom = np.array([gid(f"obj{k}_geom") for k in range(len(kinds))])
    robot = [g for g in range(model.ngeom) if model.geom_group[g] == 1]
    return SceneIndex(
        kinds=kinds,
        arm_qpos=np.array([model.jnt_qposadr[jid(f"joint{i}")] for i in range(1, 7)]),
        finger_qpos=np.array([model.jnt_qposadr[jid(f"finger_{s}")] for s in ("left", "right")]),
        obj_qpos=np.array([model.jnt_qposadr[jid(f"obj{k}")] for k in range(len(kinds))]),
        obj_qvel=np.array([model.jnt_dofadr[jid(f"obj{k}")] for k in range(len(kinds))]),
        obj_body=np.array([model.geom_bodyid[g] for g in obj_geom]),
        obj_geom=obj_geom,
        pad_geoms=(gid("pad_left"), gid("pad_right")),
        robot_geoms=np.array(robot),
        tcp_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        camera_ids=tuple(cid(c.name) for c in config.cameras),
        hand_camera_ids=(cid("hand_front"), cid("hand_side")),
    )


def build_model(config: SceneConfig) -> tuple[mujoco.MjModel, SceneIndex]:
    """Compile the scene and index it."""
    model = build_spec(config).compile()
    return model, index_model(model, config)


def camera_parameters(model: mujoco.MjModel, image_size: int) -> dict[str, dict]:
    """Pinhole intrinsics and extrinsics of every camera, for export next to rendered data.

    ``K`` is the 3 × 3 intrinsic matrix for a square ``image_size`` image (pixel centres at
    half-integers, y down); ``pos``/``xmat`` give the camera frame in its parent body's frame
    (the world for side cameras, the hand for hand cameras); MuJoCo cameras look along −z with
    +y up.
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out = {}
    for cam in range(model.ncam):
        f = 0.5 * image_size / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
        c = 0.5 * image_size
        quat = model.cam_quat[cam]
        xmat = np.zeros(9)
        mujoco.mju_quat2Mat(xmat, quat)
        out[model.camera(cam).name] = dict(
            K=[[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]],
            fovy_deg=float(model.cam_fovy[cam]), width=image_size, height=image_size,
            parent_body=model.body(model.cam_bodyid[cam]).name,
            pos=model.cam_pos[cam].tolist(), xmat=xmat.reshape(3, 3).tolist(),
        )
    return out
