"""UR5e arm with a parallel-jaw gripper, built from primitive shapes, and its Cartesian controller.

The arm is generated from the UR5e's public Denavit-Hartenberg parameters: joint i+1 sits at
``Tz(d_i) Tx(a_i) Rx(alpha_i)`` in the frame of joint i, and every joint turns about its local z.
Each link is drawn as a cylinder along z (length d_i) followed by one along x (length a_i), which is
exactly the segment the DH convention puts between two consecutive joint frames. Masses are the
published per-link masses (shoulder to wrist 3); inertias are those of the primitive.

The gripper hangs off the flange (``tool0``): a palm box and two prismatic paddle fingers that close
along the tool x axis. Each finger's inner face carries a 12 x 32 taxel pad at 2 mm pitch
(24 mm tall, 64 mm wide) near the fingertip. The tool-centre point (TCP, link ``tcp``) is the centre
of the pads, on the closing axis; the end-effector pose in observations and actions is the TCP pose.

Control (:class:`RobotController`): the policy sends an absolute TCP pose at 10 Hz. The controller
limits the step (``max_ee_step_m`` / ``max_ee_rot_rad`` per control step), interpolates the pose in
Cartesian space (<= ``ik_waypoint_m`` per waypoint) and solves plain damped IK at each waypoint:
pybullet's IK with joint limits or rest poses is biased by millimetres, plain IK with small damping
is accurate to micrometres, and IK_SDLS segfaults in pybullet 3.2.7. Joint solutions are unwrapped to
the branch nearest the current configuration so a wrist never spins by 2 pi.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

# --- UR5e public kinematics and dynamics -------------------------------------------------------
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
LINK_MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
LINK_RADII = (0.060, 0.054, 0.045, 0.040, 0.040, 0.038)
JOINT_TORQUES = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # UR5e rated joint torques, N m
JOINT_SPEED = math.pi  # 180 deg/s
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")

# --- gripper geometry (metres) ---------------------------------------------------------------------
PALM_SIZE = (0.125, 0.05, 0.04)  # x (closing axis), y, z
FINGER_THICKNESS = 0.008
FINGER_WIDTH = 0.070  # along tool y
FINGER_LENGTH = 0.100  # along tool z, below the palm
FINGER_MAX_OPEN = 0.05  # half-gap: inner face distance from the closing axis
PAD_ROWS, PAD_COLS, PAD_PITCH = 12, 32, 0.002
PAD_TIP_MARGIN = 0.002  # pad ends 2 mm above the fingertip
PAD_CENTER_Z = FINGER_LENGTH - PAD_TIP_MARGIN - PAD_ROWS * PAD_PITCH / 2  # in finger frame
TCP_OFFSET = PALM_SIZE[2] + PAD_CENTER_Z  # flange -> TCP along tool z

# Collision groups. Static scenery (table, container) never collides with itself, which saves the
# broadphase pairs; the tactile rays see objects and scenery but mask the robot out.
OBJECT_GROUP = 1
ROBOT_GROUP = 2
STATIC_GROUP = 4
OBJECT_MASK = OBJECT_GROUP | ROBOT_GROUP | STATIC_GROUP
ROBOT_MASK = OBJECT_GROUP | STATIC_GROUP
STATIC_MASK = OBJECT_GROUP | ROBOT_GROUP
RAY_MASK = OBJECT_GROUP | STATIC_GROUP


@dataclass(frozen=True)
class RobotConfig:
    """How the arm and gripper are driven."""

    finger_force_n: float = 20.0  # enough to hold a 16 mm marker; ~100 N crushes through it
    finger_speed_mps: float = 0.12
    finger_friction: float = 1.2
    max_ee_step_m: float = 0.03  # per 10 Hz control step (0.3 m/s)
    max_ee_rot_rad: float = 0.35  # per control step
    ik_waypoint_m: float = 0.005
    ik_iterations: int = 60
    ik_damping: float = 1e-3
    home_tcp: tuple[float, float, float] = (0.40, 0.0, 0.30)
    # Couple the two fingers with a gear constraint, as a real parallel gripper's linkage does. Uncoupled,
    # two force-limited fingers squeezing an object are in neutral balance and the pair drifts along the
    # closing axis with the object between them (by up to 1 cm over a carry). The occluded marker keeps
    # them uncoupled so its datasets and results stay as published; puzzle insertion couples them.
    coupled_fingers: bool = False
    # A force-controlled grip (a task option, like the coupling; None keeps the position-only gripper).
    # When set, commands below 0.5 set the opening as usual (0 = open, 0.5 = closed) and commands from
    # 0.5 to 1 close fully with a squeeze force rising from grip_force_min_n to finger_force_n, as a
    # real gripper's force setting does. A light squeeze lets a held object turn about the closing axis.
    grip_force_min_n: float | None = None


HOME_SEED_JOINTS = (math.pi, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)  # elbow up, facing +x


def _cyl_inertia(m: float, r: float, h: float, axis: str) -> tuple[float, float, float]:
    ia = 0.5 * m * r * r
    it = m * (3 * r * r + h * h) / 12.0
    return {"x": (ia, it, it), "y": (it, ia, it), "z": (it, it, ia)}[axis]


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (m * (sy * sy + sz * sz) / 12, m * (sx * sx + sz * sz) / 12, m * (sx * sx + sy * sy) / 12)


def _inertial(m: float, com: tuple[float, float, float], inertia: tuple[float, float, float]) -> str:
    return (
        f'<inertial><origin xyz="{com[0]:.6f} {com[1]:.6f} {com[2]:.6f}"/><mass value="{m:.6f}"/>'
        f'<inertia ixx="{inertia[0]:.8f}" iyy="{inertia[1]:.8f}" izz="{inertia[2]:.8f}" ixy="0" ixz="0" iyz="0"/>'
        "</inertial>"
    )


def _shape(geom: str, xyz, rpy=(0.0, 0.0, 0.0), rgba="0.6 0.65 0.7 1", collide: bool = True) -> str:
    origin = f'<origin xyz="{xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f}" rpy="{rpy[0]:.6f} {rpy[1]:.6f} {rpy[2]:.6f}"/>'
    mat = "c" + rgba.replace(" ", "_")  # one material per colour: URDF materials are shared by name
    out = f'<visual>{origin}<geometry>{geom}</geometry><material name="{mat}"><color rgba="{rgba}"/></material></visual>'
    if collide:
        out += f"<collision>{origin}<geometry>{geom}</geometry></collision>"
    return out


def ur5e_urdf() -> str:
    """The URDF text of the UR5e + gripper (deterministic: same text every call)."""
    links: list[str] = []
    joints: list[str] = []
    grey, dark, blue = "0.62 0.66 0.72 1", "0.2 0.2 0.22 1", "0.25 0.45 0.8 1"
    links.append(
        '<link name="base_link">'
        + _inertial(4.0, (0, 0, 0.045), _cyl_inertia(4.0, 0.075, 0.09, "z"))
        + _shape('<cylinder radius="0.075" length="0.09"/>', (0, 0, 0.045), rgba=dark)
        + "</link>"
    )
    parent = "base_link"
    origin_xyz, origin_rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    for i in range(6):
        a, d, r, m = DH_A[i], DH_D[i], LINK_RADII[i], LINK_MASSES[i]
        name = f"{JOINT_NAMES[i]}_link"
        shapes = _shape(f'<cylinder radius="{r * 1.05:.4f}" length="{2.2 * r:.4f}"/>', (0, 0, 0), rgba=blue, collide=False)
        com_parts: list[tuple[float, np.ndarray]] = []
        if abs(d) > 1e-9:
            shapes += _shape(f'<cylinder radius="{r:.4f}" length="{abs(d):.4f}"/>', (0, 0, d / 2), rgba=grey)
            com_parts.append((abs(d), np.array([0, 0, d / 2])))
        if abs(a) > 1e-9:
            shapes += _shape(
                f'<cylinder radius="{r:.4f}" length="{abs(a):.4f}"/>', (a / 2, 0, d), (0, math.pi / 2, 0), rgba=grey
            )
            com_parts.append((abs(a), np.array([a / 2, 0, d])))
        total = sum(w for w, _ in com_parts)
        com = sum(w * c for w, c in com_parts) / total
        length = max(abs(a), abs(d))
        inertia = _cyl_inertia(m, r, length, "x" if abs(a) > abs(d) else "z")
        links.append(f'<link name="{name}">' + _inertial(m, tuple(com), inertia) + shapes + "</link>")
        lim = math.pi if JOINT_NAMES[i] == "elbow" else 2 * math.pi
        joints.append(
            f'<joint name="{JOINT_NAMES[i]}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
            f'<origin xyz="{origin_xyz[0]:.6f} {origin_xyz[1]:.6f} {origin_xyz[2]:.6f}" '
            f'rpy="{origin_rpy[0]:.6f} {origin_rpy[1]:.6f} {origin_rpy[2]:.6f}"/>'
            f'<axis xyz="0 0 1"/><limit lower="{-lim:.6f}" upper="{lim:.6f}" effort="{JOINT_TORQUES[i]}" '
            f'velocity="{JOINT_SPEED:.6f}"/><dynamics damping="0.0" friction="0.0"/></joint>'
        )
        parent = name
        origin_xyz, origin_rpy = (a, 0.0, d), (DH_ALPHA[i], 0.0, 0.0)
    # flange
    links.append('<link name="tool0">' + _inertial(0.01, (0, 0, 0), (1e-6, 1e-6, 1e-6)) + "</link>")
    joints.append(
        f'<joint name="flange" type="fixed"><parent link="{parent}"/><child link="tool0"/>'
        f'<origin xyz="{origin_xyz[0]:.6f} {origin_xyz[1]:.6f} {origin_xyz[2]:.6f}" '
        f'rpy="{origin_rpy[0]:.6f} {origin_rpy[1]:.6f} {origin_rpy[2]:.6f}"/></joint>'
    )
    px, py, pz = PALM_SIZE
    links.append(
        '<link name="palm">'
        + _inertial(0.6, (0, 0, pz / 2), _box_inertia(0.6, px, py, pz))
        + _shape(f'<box size="{px} {py} {pz}"/>', (0, 0, pz / 2), rgba=dark)
        + "</link>"
    )
    joints.append('<joint name="palm_mount" type="fixed"><parent link="tool0"/><child link="palm"/><origin xyz="0 0 0"/></joint>')
    for side, sign in (("left", 1.0), ("right", -1.0)):
        t, w, L = FINGER_THICKNESS, FINGER_WIDTH, FINGER_LENGTH
        cx = sign * t / 2
        pad_x = -sign * 0.0003  # visual only, on the inner face
        links.append(
            f'<link name="finger_{side}">'
            + _inertial(0.08, (cx, 0, L / 2), _box_inertia(0.08, t, w, L))
            + _shape(f'<box size="{t} {w} {L}"/>', (cx, 0, L / 2), rgba=dark)
            + _shape(
                f'<box size="0.001 {PAD_COLS * PAD_PITCH} {PAD_ROWS * PAD_PITCH}"/>',
                (pad_x, 0, PAD_CENTER_Z),
                rgba="0.9 0.55 0.15 1",
                collide=False,
            )
            + "</link>"
        )
        joints.append(
            f'<joint name="finger_{side}_joint" type="prismatic"><parent link="palm"/><child link="finger_{side}"/>'
            f'<origin xyz="0 0 {pz}"/><axis xyz="{sign} 0 0"/>'
            f'<limit lower="0" upper="{FINGER_MAX_OPEN}" effort="100" velocity="1.0"/></joint>'
        )
    links.append('<link name="tcp">' + _inertial(0.001, (0, 0, 0), (1e-7, 1e-7, 1e-7)) + "</link>")
    joints.append(
        f'<joint name="tcp_joint" type="fixed"><parent link="palm"/><child link="tcp"/><origin xyz="0 0 {TCP_OFFSET:.6f}"/></joint>'
    )
    return '<?xml version="1.0"?>\n<robot name="ur5e_gripper">\n' + "\n".join(links + joints) + "\n</robot>\n"


def urdf_path() -> Path:
    """Write the URDF once per content into a cache dir (atomically) and return its path."""
    text = ur5e_urdf()
    import hashlib

    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    cache = Path(os.environ.get("CONSENSUS_SIM_CACHE", Path(tempfile.gettempdir()) / "consensus_sim"))
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"ur5e_gripper_{digest}.urdf"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(dir=cache, prefix=".tmp-urdf-")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path


# --- rotations ------------------------------------------------------------------------------------
def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """First two columns of R, column-major: [R00, R10, R20, R01, R11, R21]."""
    return np.concatenate([R[:, 0], R[:, 1]]).astype(np.float64)


def matrices_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """(..., 6) rot6d (two columns, as the actions and the robot state carry them) -> (..., 3, 3) by
    Gram-Schmidt; NaN where the columns are degenerate (near zero, parallel or not finite)."""
    def dot(u, v):  # row-wise, as np.dot sums (bit for bit: rollouts replay the same actions)
        return (u[..., None, :] @ v[..., :, None])[..., 0]

    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:6]
    with np.errstate(invalid="ignore", divide="ignore"):
        na = np.sqrt(dot(a, a))
        x = a / na
        b = b - x * dot(x, b)
        nb = np.sqrt(dot(b, b))
        y = b / nb
    R = np.stack([x, y, np.cross(x, y)], axis=-1)
    bad = (na[..., 0] < 1e-6) | (nb[..., 0] < 1e-6) | ~np.isfinite(R).all(axis=(-2, -1))
    R[bad] = np.nan
    return R


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray | None:
    """One rotation from rot6d; None when the columns are degenerate."""
    R = matrices_from_rot6d(np.asarray(r6)[:6])
    return None if np.isnan(R).any() else R


def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """xyzw quaternion of a rotation matrix."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return tuple(float(v) for v in q)


def matrix_from_quat(q) -> np.ndarray:
    return np.asarray(p.getMatrixFromQuaternion(q), dtype=np.float64).reshape(3, 3)


def top_down_rotation(yaw: float) -> np.ndarray:
    """TCP pointing down (tool z = -world z) with the closing axis (tool x) at `yaw` in the table plane."""
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    Rx = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1.0]])
    return Rz @ Rx


def slerp_matrix(R0: np.ndarray, R1: np.ndarray, t: float) -> np.ndarray:
    """Rotation a fraction t of the way from R0 to R1 (axis-angle interpolation)."""
    dR = R0.T @ R1
    angle, axis = rotation_angle_axis(dR)
    if angle < 1e-9:
        return R1.copy() if t >= 1 else R0.copy()
    return R0 @ axis_angle_matrix(axis, angle * t)


def rotation_angle_axis(R: np.ndarray) -> tuple[float, np.ndarray]:
    """Angle and unit axis of a rotation matrix (robust near 0 and pi)."""
    c = float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    nw = float(np.linalg.norm(w))
    if angle < 1e-6 or (nw < 1e-9 and angle < 1.0):
        return 0.0, np.array([0.0, 0.0, 1.0])
    if nw < 1e-6:  # near 180 degrees: axis from the largest diagonal of (R + I) / 2
        M = (R + np.eye(3)) / 2
        i = int(np.argmax(np.diag(M)))
        axis = M[:, i] / math.sqrt(max(M[i, i], 1e-12))
        return angle, axis / np.linalg.norm(axis)
    return angle, w / nw


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


class Robot:
    """The loaded arm in one pybullet client: joint/link indices, state, and the Cartesian controller."""

    def __init__(self, client: int, config: RobotConfig, base_pos=(0.0, 0.0, 0.0)):
        self.client = client
        self.config = config
        self.uid = p.loadURDF(
            str(urdf_path()), basePosition=base_pos, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=client,
        )
        names = {}
        for j in range(p.getNumJoints(self.uid, physicsClientId=client)):
            info = p.getJointInfo(self.uid, j, physicsClientId=client)
            names[info[1].decode()] = j
            names["link:" + info[12].decode()] = j
        self.arm_joints = [names[n] for n in JOINT_NAMES]
        self.finger_joints = [names["finger_left_joint"], names["finger_right_joint"]]
        self.finger_links = [names["link:finger_left"], names["link:finger_right"]]
        self.tcp_link = names["link:tcp"]
        self.movable = self.arm_joints + self.finger_joints
        for j in range(-1, p.getNumJoints(self.uid, physicsClientId=client)):
            mask = 0 if j == -1 else ROBOT_MASK  # the fixed base stands on the table: no pair needed
            p.setCollisionFilterGroupMask(self.uid, j, ROBOT_GROUP, mask, physicsClientId=client)
            p.changeDynamics(self.uid, j, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
        for link in self.finger_links:
            p.changeDynamics(
                self.uid, link, lateralFriction=config.finger_friction, spinningFriction=0.002,
                frictionAnchor=True, physicsClientId=client,
            )
        if config.coupled_fingers:
            gear = p.createConstraint(self.uid, self.finger_joints[0], self.uid, self.finger_joints[1], p.JOINT_GEAR,
                                      [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=client)
            p.changeConstraint(gear, gearRatio=-1.0, maxForce=200.0, erp=0.2, physicsClientId=client)
        self.target_pos = np.zeros(3)
        self.target_rot = np.eye(3)
        self.gripper_cmd = 0.0

    # --- state --------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.uid, self.arm_joints, physicsClientId=self.client)])

    def finger_positions(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.uid, self.finger_joints, physicsClientId=self.client)])

    def gripper_width(self) -> float:
        """Gap between the two pad surfaces, metres."""
        return float(self.finger_positions().sum())

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        st = p.getLinkState(self.uid, self.tcp_link, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(st[4]), matrix_from_quat(st[5])

    def link_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        st = p.getLinkState(self.uid, link, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(st[4]), matrix_from_quat(st[5])

    def state_vector(self) -> np.ndarray:
        pos, R = self.tcp_pose()
        return np.concatenate([pos, rot6d_from_matrix(R), [self.gripper_width()], self.joint_positions()]).astype(np.float32)

    # --- placement ------------------------------------------------------------------------------
    def reset_to(self, joints: np.ndarray, finger_open: float) -> None:
        for j, q in zip(self.arm_joints, joints):
            p.resetJointState(self.uid, j, float(q), 0.0, physicsClientId=self.client)
        for j in self.finger_joints:
            p.resetJointState(self.uid, j, float(finger_open), 0.0, physicsClientId=self.client)
        pos, R = self.tcp_pose()
        self.target_pos, self.target_rot = pos, R
        self._drive_arm(joints)
        self._drive_fingers(0.0)

    def reset_to_pose(self, pos: np.ndarray, R: np.ndarray, seed_joints: np.ndarray) -> np.ndarray:
        """Place the arm at a TCP pose by iterating IK on reset joint states (no physics)."""
        q = np.asarray(seed_joints, dtype=np.float64)
        self.reset_to(q, FINGER_MAX_OPEN * 0.9)
        for _ in range(20):
            q = self.solve_ik(pos, R, q)
            self.reset_to(q, FINGER_MAX_OPEN * 0.9)
        self.target_pos, self.target_rot = np.asarray(pos, dtype=np.float64), R.copy()
        return q

    # --- control ------------------------------------------------------------------------------
    def solve_ik(self, pos: np.ndarray, R: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        c = self.config
        sol = p.calculateInverseKinematics(
            self.uid, self.tcp_link, [float(v) for v in pos], quat_from_matrix(R),
            jointDamping=[c.ik_damping] * len(self.movable), maxNumIterations=c.ik_iterations,
            residualThreshold=1e-7, physicsClientId=self.client,
        )
        q = np.asarray(sol[:6], dtype=np.float64)
        # unwrap to the branch nearest the reference configuration
        q = q_ref + (q - q_ref + math.pi) % (2 * math.pi) - math.pi
        q[2] = float(np.clip(q[2], -math.pi, math.pi))
        return q

    def _drive_arm(self, q: np.ndarray) -> None:
        for k, j in enumerate(self.arm_joints):
            p.setJointMotorControl2(
                self.uid, j, p.POSITION_CONTROL, targetPosition=float(q[k]), force=JOINT_TORQUES[k],
                maxVelocity=JOINT_SPEED, positionGain=1.0, velocityGain=1.0, physicsClientId=self.client,
            )

    def finger_target(self, cmd: float) -> tuple[float, float]:
        """The finger joint target (half-gap, metres) and force limit (newtons) for a gripper command."""
        c = self.config
        cmd = float(np.clip(cmd, 0.0, 1.0))
        if c.grip_force_min_n is None:
            return FINGER_MAX_OPEN * 0.9 * (1.0 - cmd), c.finger_force_n
        if cmd < 0.5:
            return FINGER_MAX_OPEN * 0.9 * (1.0 - 2.0 * cmd), c.finger_force_n
        return 0.0, c.grip_force_min_n + (c.finger_force_n - c.grip_force_min_n) * (2.0 * cmd - 1.0)

    def _drive_fingers(self, cmd: float) -> None:
        target, force = self.finger_target(cmd)
        for j in self.finger_joints:
            p.setJointMotorControl2(
                self.uid, j, p.POSITION_CONTROL, targetPosition=target, force=force,
                maxVelocity=self.config.finger_speed_mps, positionGain=0.5, physicsClientId=self.client,
            )

    def plan_waypoints(self, pos: np.ndarray, R: np.ndarray | None) -> list[tuple[np.ndarray, np.ndarray]]:
        """Clip the commanded pose to the per-step limits and split it into IK waypoints."""
        c = self.config
        p0, R0 = self.target_pos, self.target_rot
        delta = np.asarray(pos, dtype=np.float64) - p0
        dist = float(np.linalg.norm(delta))
        if dist > c.max_ee_step_m:
            delta *= c.max_ee_step_m / dist
            dist = c.max_ee_step_m
        R1 = R0 if R is None else R
        angle, _ = rotation_angle_axis(R0.T @ R1)
        if angle > c.max_ee_rot_rad:
            R1 = slerp_matrix(R0, R1, c.max_ee_rot_rad / angle)
            angle = c.max_ee_rot_rad
        n = max(1, int(math.ceil(max(dist / c.ik_waypoint_m, angle / 0.05))))
        return [(p0 + delta * (k / n), slerp_matrix(R0, R1, k / n)) for k in range(1, n + 1)]

    def control_step(self, pos: np.ndarray, R: np.ndarray | None, gripper_cmd: float, physics_steps: int,
                     phase_s: dict | None = None) -> None:
        """One control period: interpolate to the commanded pose, IK at each waypoint, step physics.
        With `phase_s` (a dict) it adds the seconds spent in physics and in IK to its "physics" and "ik"."""
        clock = time.perf_counter if phase_s is not None else None
        t_ik = t_phys = 0.0
        waypoints = self.plan_waypoints(pos, R)
        waypoints = waypoints[: physics_steps]
        self.gripper_cmd = float(np.clip(gripper_cmd, 0.0, 1.0))
        self._drive_fingers(self.gripper_cmd)
        q = self.joint_positions()
        n = len(waypoints)
        base, extra = divmod(physics_steps, n)
        for k, (wp, wR) in enumerate(waypoints):
            t0 = clock() if clock else 0.0
            q = self.solve_ik(wp, wR, q)
            self._drive_arm(q)
            t1 = clock() if clock else 0.0
            for _ in range(base + (1 if k < extra else 0)):
                p.stepSimulation(physicsClientId=self.client)
            if clock:
                t2 = clock()
                t_ik += t1 - t0
                t_phys += t2 - t1
        self.target_pos, self.target_rot = waypoints[-1]
        if phase_s is not None:
            phase_s["ik"] = phase_s.get("ik", 0.0) + t_ik
            phase_s["physics"] = phase_s.get("physics", 0.0) + t_phys
