"""Spoon reorientation: pick a spoon lying flat, turn it upright inside the grip, stand it in a cup.

Scene. A spoon (a 14 cm handle, 10 x 4 mm, and a 45 x 28 mm head) lies flat on a stand (a 4 cm
tall block), its head on the stand and its handle overhanging the stand's edge towards the robot. A
cup (a square holder, 40 mm inside, 8 cm tall) stands elsewhere on the table. Stand, spoon yaw and
cup are placed at random; the spoon's head mass varies from episode to episode.

The reorientation is in-hand: the gripper grasps the overhanging handle near its end, lifts the
spoon horizontally, then loosens its grip (the gripper is force-controlled in this task: commands
from 0.5 to 1 squeeze with 0.15 N to 20 N, see ``RobotConfig.grip_force_min_n``). Under the light
squeeze the heavy head swings down and the spoon pivots about the closing axis between the pads,
until it hangs head-down; the gripper then squeezes again, carries the upright spoon over the cup,
lowers it in and lets go.

Why each modality is needed (the paper's "in-hand reorientation" task):

- Vision (the two side cameras / point cloud) locates the stand, the spoon's yaw and the cup:
  where to grasp and where to carry come from the cameras.
- Touch says how far the spoon has turned in the hand. The pivot is a slip under a light squeeze: how
  fast it turns depends on the head's mass and on how the friction between pads and handle goes, so the
  moment to squeeze again cannot be timed; it has to be felt. The 12 x 32 tactile image shows the
  handle as a band: two rows wide across the pad while the spoon lies flat, two columns wide along it
  once the spoon hangs upright, and the band's angle in between. The band's intensity also shows the
  squeeze force: this task's pads reach full scale at 2 N (the other tasks' at 15 N), so the loosened
  squeeze of 0.6-1.5 N reads 0.3-0.75 and the full 20 N squeeze saturates. Squeezing too early leaves the spoon slanted, and its head then misses the cup.
  From the side cameras at 96 x 128 the 10 mm handle is two or three pixels wide; robot_state does
  not see the spoon at all (the gripper width is the handle's 10 mm at any angle).
- Tactile alone (with robot state) cannot know where the stand or the cup are.

Success: the spoon is released (no finger touches it) with its head inside the cup, below the rim,
and its axis within 45 degrees of vertical. Sub-task flags in ``info`` (each "achieved so far"):
``touched`` (a finger touched the spoon), ``grasped`` (both fingers on it, lifted 3 cm off the
stand), ``reoriented`` (held by both fingers with its axis within 20 degrees of vertical, head
down), ``placed`` (its head inside the cup below the rim).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from consensus_cli.sim import robot as rb
from consensus_cli.sim.env import ManipulationEnv, SimConfig, TaskEnv, body_poses
from consensus_cli.sim.scripted import CartesianScript
from consensus_cli.sim.tactile import TactileConfig


@dataclass(frozen=True)
class SpoonReorientationConfig:
    """Geometry and randomisation of the task (metres, radians, kilograms, seconds)."""

    stand_x: tuple[float, float] = (0.46, 0.58)
    stand_y: tuple[float, float] = (-0.20, -0.13)
    spoon_yaw: tuple[float, float] = (-math.pi / 2 - 0.35, -math.pi / 2 + 0.35)  # handle -> head, about world -y
    stand_half: tuple[float, float] = (0.05, 0.03)  # along the spoon, across it
    stand_height: float = 0.04
    overhang: float = 0.085  # handle length beyond the stand's edge
    handle_half: tuple[float, float, float] = (0.07, 0.005, 0.002)  # length, width (across the pads), thickness
    head_half: tuple[float, float, float] = (0.0225, 0.014, 0.004)
    handle_mass: float = 0.012
    head_mass: tuple[float, float] = (0.018, 0.030)
    spoon_friction: float = 0.6
    cup_x: tuple[float, float] = (0.46, 0.60)
    cup_y: tuple[float, float] = (0.08, 0.18)
    cup_inner_half: float = 0.020
    cup_wall: float = 0.004
    cup_height: float = 0.08
    upright_tilt: float = math.radians(45)  # success: spoon axis within this of vertical
    reoriented_tilt: float = math.radians(20)
    time_limit_s: float = 20.0  # scripted expert: 99/100 on seeds 0..99, mean 7.2 s, max 9.4 s -> ~2x its slowest
    approach_height: float = 0.24  # TCP height of the home pose

    @property
    def spoon_length(self) -> float:
        return 2 * self.handle_half[0] + 2 * self.head_half[0]


@dataclass(frozen=True)
class Layout:
    """One episode's scene: the stand and the spoon on it, the cup, and the head's mass."""

    stand_xy: tuple[float, float]
    spoon_yaw: float
    cup_xy: tuple[float, float]
    head_mass: float

    def moved(self, **changes) -> "Layout":
        return dataclasses.replace(self, **changes)


class SpoonReorientationTask:
    name = "spoon_reorientation"
    subtask_keys = ("touched", "grasped", "reoriented", "placed")

    def __init__(self, config: SpoonReorientationConfig | None = None):
        self.config = config or SpoonReorientationConfig()
        c = self.config
        self.time_limit_s = c.time_limit_s
        self.workspace_min = (0.20, -0.40, 0.0)
        self.workspace_max = (0.85, 0.40, 0.50)
        self.stand_uid = self.spoon_uid = self.cup_uid = -1
        self.spoon_com = 0.0
        self.layout: Layout | None = None

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)

    # --- geometry -------------------------------------------------------------------------------
    @property
    def safe_z(self) -> float:
        """A TCP height at which the spoon, hanging head-down from the grip, clears the cup."""
        return self.config.cup_height + self.config.spoon_length + 0.03

    def stand_centre_local(self) -> float:
        """The stand's centre along the spoon, from the handle's centre."""
        c = self.config
        edge = -c.handle_half[0] + c.overhang
        return edge + c.stand_half[0]

    def spoon_start(self, layout: Layout) -> tuple[np.ndarray, float]:
        """World position of the spoon frame (its centre of mass) and its yaw, lying on the stand."""
        c = self.config
        d = np.array([math.cos(layout.spoon_yaw), math.sin(layout.spoon_yaw)])
        xy = np.asarray(layout.stand_xy) - d * (self.stand_centre_local() - self.spoon_com_local(layout.head_mass))
        return np.array([xy[0], xy[1], c.stand_height + c.handle_half[2] + 1e-4]), layout.spoon_yaw

    def spoon_com_local(self, head_mass: float) -> float:
        """The centre of mass along the spoon, from the handle's centre."""
        c = self.config
        head_x = c.handle_half[0] + c.head_half[0]
        return head_mass * head_x / (head_mass + c.handle_mass)

    # --- layout ---------------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator) -> Layout:
        c = self.config
        stand = (float(rng.uniform(*c.stand_x)), float(rng.uniform(*c.stand_y)))
        yaw = float(rng.uniform(*c.spoon_yaw))
        cup = (float(rng.uniform(*c.cup_x)), float(rng.uniform(*c.cup_y)))
        return Layout(stand, yaw, cup, float(rng.uniform(*c.head_mass)))

    # --- building -----------------------------------------------------------------------------
    def _cup_boxes(self) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
        c = self.config
        a, w, h = c.cup_inner_half, c.cup_wall, c.cup_height
        outer = a + w
        return [
            ((outer, outer, w / 2), (0.0, 0.0, w / 2)),  # floor
            ((outer, w / 2, h / 2), (0.0, a + w / 2, h / 2)),
            ((outer, w / 2, h / 2), (0.0, -(a + w / 2), h / 2)),
            ((w / 2, a, h / 2), (a + w / 2, 0.0, h / 2)),
            ((w / 2, a, h / 2), (-(a + w / 2), 0.0, h / 2)),
        ]

    def build(self, client: int, layout: Layout) -> None:
        c = self.config
        self.layout = layout
        # the stand, under the spoon's head
        sh = (c.stand_half[0], c.stand_half[1], c.stand_height / 2)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=sh, physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=sh, rgbaColor=[0.35, 0.45, 0.65, 1], physicsClientId=client)
        self.stand_uid = p.createMultiBody(
            0, col, vis, [layout.stand_xy[0], layout.stand_xy[1], c.stand_height / 2],
            p.getQuaternionFromEuler([0, 0, layout.spoon_yaw]), physicsClientId=client,
        )
        # the cup
        boxes = self._cup_boxes()
        n = len(boxes)
        col = p.createCollisionShapeArray([p.GEOM_BOX] * n, halfExtents=[b[0] for b in boxes],
                                          collisionFramePositions=[b[1] for b in boxes], physicsClientId=client)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * n, halfExtents=[b[0] for b in boxes],
                                       visualFramePositions=[b[1] for b in boxes],
                                       rgbaColors=[[0.80, 0.30, 0.25, 1]] * n, physicsClientId=client)
        self.cup_uid = p.createMultiBody(0, col, vis, [layout.cup_xy[0], layout.cup_xy[1], 0.0], physicsClientId=client)
        for uid in (self.stand_uid, self.cup_uid):
            p.setCollisionFilterGroupMask(uid, -1, rb.STATIC_GROUP, rb.STATIC_MASK, physicsClientId=client)
            p.changeDynamics(uid, -1, lateralFriction=0.6, physicsClientId=client)
        # the spoon: handle and head in one body, its frame at the centre of mass (pybullet reports a
        # body's pose at its inertial frame, so the shapes are placed around it)
        hh, sh = c.handle_half, c.head_half
        self.spoon_com = self.spoon_com_local(layout.head_mass)
        handle_pos = (-self.spoon_com, 0.0, 0.0)
        head_pos = (hh[0] + sh[0] - self.spoon_com, 0.0, sh[2] - hh[2])  # bottoms flush
        col = p.createCollisionShapeArray([p.GEOM_BOX, p.GEOM_BOX], halfExtents=[hh, sh],
                                          collisionFramePositions=[handle_pos, head_pos], physicsClientId=client)
        vis = p.createVisualShapeArray([p.GEOM_BOX, p.GEOM_BOX], halfExtents=[hh, sh],
                                       visualFramePositions=[handle_pos, head_pos],
                                       rgbaColors=[[0.85, 0.85, 0.88, 1], [0.85, 0.85, 0.88, 1]], physicsClientId=client)
        pos, yaw = self.spoon_start(layout)
        self.spoon_uid = p.createMultiBody(c.handle_mass + layout.head_mass, col, vis, pos.tolist(),
                                           p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=client)
        p.setCollisionFilterGroupMask(self.spoon_uid, -1, rb.OBJECT_GROUP, rb.OBJECT_MASK, physicsClientId=client)
        p.changeDynamics(self.spoon_uid, -1, lateralFriction=c.spoon_friction, spinningFriction=0.0,
                         rollingFriction=0.0, linearDamping=0.04, angularDamping=0.8, physicsClientId=client)

    def home_pose(self, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.40, 0.0, self.config.approach_height]), rb.top_down_rotation(0.0)

    # --- state ----------------------------------------------------------------------------------
    def spoon_pose(self, client: int) -> tuple[np.ndarray, np.ndarray]:
        """The spoon frame (centre of mass, x towards the head) in the world: position and rotation matrix."""
        pos, q = p.getBasePositionAndOrientation(self.spoon_uid, physicsClientId=client)
        return np.asarray(pos), rb.matrix_from_quat(q)

    def spoon_axis(self, client: int) -> np.ndarray:
        """Unit vector from the handle's end towards the head."""
        return self.spoon_pose(client)[1][:, 0]

    def head_centre(self, client: int) -> np.ndarray:
        c = self.config
        pos, R = self.spoon_pose(client)
        return pos + R @ np.array([c.handle_half[0] + c.head_half[0] - self.spoon_com, 0.0,
                                   c.head_half[2] - c.handle_half[2]])

    def handle_end(self, client: int) -> np.ndarray:
        """World position of the handle's end (the end away from the head)."""
        pos, R = self.spoon_pose(client)
        return pos + R @ np.array([-self.config.handle_half[0] - self.spoon_com, 0.0, 0.0])

    def head_down_tilt(self, client: int) -> float:
        """Angle between the spoon's axis (towards the head) and straight down, radians."""
        return math.acos(float(np.clip(-self.spoon_axis(client)[2], -1.0, 1.0)))

    def in_cup(self, client: int) -> bool:
        c = self.config
        head = self.head_centre(client)
        local = head[:2] - np.asarray(self.layout.cup_xy)
        return bool(np.all(np.abs(local) < c.cup_inner_half) and head[2] < c.cup_height)

    # --- evaluation -----------------------------------------------------------------------------
    def evaluate(self, env: ManipulationEnv) -> dict[str, bool]:
        c, client = self.config, env.client
        contacts = env.finger_contacts()
        touching = any(self.spoon_uid in s for s in contacts)
        held = env.held_by_both(self.spoon_uid, contacts)
        pos, _ = self.spoon_pose(client)
        tilt = self.head_down_tilt(client)
        placed = self.in_cup(client)
        return {
            "touched": bool(touching),
            "grasped": bool(held and pos[2] > c.stand_height + 0.03),
            "reoriented": bool(held and tilt < c.reoriented_tilt),
            "placed": placed,
            "success": bool(placed and not touching and tilt < c.upright_tilt),
            "in_contact": bool(any(len(s) > 0 for s in contacts)),
        }

    # --- perturbations ----------------------------------------------------------------------------
    def snatch(self, client: int, rng: np.random.Generator) -> str | None:
        """Take the spoon away and lay it on its stand again, stand and spoon at a new pose."""
        if self.in_cup(client):
            return None
        c = self.config
        stand = (float(rng.uniform(*c.stand_x)), float(rng.uniform(*c.stand_y)))
        yaw = float(rng.uniform(*c.spoon_yaw))
        self.layout = self.layout.moved(stand_xy=stand, spoon_yaw=yaw)
        p.resetBasePositionAndOrientation(self.stand_uid, [stand[0], stand[1], c.stand_height / 2],
                                          p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=client)
        pos, yaw = self.spoon_start(self.layout)
        p.resetBasePositionAndOrientation(self.spoon_uid, pos.tolist(), p.getQuaternionFromEuler([0, 0, yaw]),
                                          physicsClientId=client)
        p.resetBaseVelocity(self.spoon_uid, [0, 0, 0], [0, 0, 0], physicsClientId=client)
        return f"snatch spoon to a stand at ({stand[0]:.3f}, {stand[1]:.3f}), yaw {yaw:.2f}"

    def privileged_state(self, client: int) -> dict[str, np.ndarray]:
        """Spoon, stand and cup poses (pos 3 + quat xyzw 4); for analysis only."""
        return body_poses(client, {"spoon_pose": self.spoon_uid, "stand_pose": self.stand_uid,
                                   "cup_pose": self.cup_uid})


class SpoonReorientationEnv(TaskEnv):
    """``consensus/SpoonReorientation-v0``. Keyword arguments override SpoonReorientationConfig / SimConfig fields."""

    label, task_cls, config_cls = "spoon-reorientation", SpoonReorientationTask, SpoonReorientationConfig

    @classmethod
    def default_sim(cls) -> SimConfig:
        # coupled fingers, a force-controlled grip for the pivot, pads that feel a light squeeze. The pivot
        # keeps the arm's old table contact: without it the arm tracks ~2 mm differently and the scripted
        # expert's success on seeds 1000-1099 fell from 100/100 to 93/100 (sim/bench.py's module docstring).
        return SimConfig(robot=rb.RobotConfig(coupled_fingers=True, grip_force_min_n=0.15),
                         tactile=TactileConfig(full_scale_force_n=2.0), robot_table_contact=True)


class SpoonExpert(CartesianScript):
    """Scripted expert: grasp the handle near its end, lift, loosen until the spoon hangs head-down,
    squeeze, carry it over the cup, lower it in, let go.

    Privileged state is used only where a sensing policy has the same information: the spoon's and
    the cup's poses before the grasp (the cameras see them) and, in the hand, the spoon's angle and
    where its head hangs (what the tactile band shows: its angle, and where the handle's end lies on
    the pad). The spoon is squeezed again only once it has stopped turning (its angle changed by less
    than 1.5 degrees in each of two control steps, within 30 degrees of vertical), so a swing is waited
    out; friction may stop it a little short of vertical, and the carry corrects for where the head
    hangs. If it sticks further out than 30 degrees for three steps, the squeeze is loosened a little
    more. Above the cup it waits again until the head has moved less than 2 mm in each of two steps.

    Per seed (``default_rng([seed, 3])``): the travel speed, the grasp point (22-36 mm from the
    handle's end), how light the loosened squeeze is (0.6-1.5 N) and how long it squeezes at the grasp;
    the head's mass varies with the layout. A grasp that does not hold (both fingers on the spoon after
    the squeeze, e.g. after a snatch) is retried.
    """

    task = "spoon_reorientation"

    def reset(self) -> None:
        rng = self._episode_rng()
        env = self.env
        self.speed = float(rng.uniform(0.022, 0.029))  # m per control step (max 0.03)
        self.grasp_from_end = float(rng.uniform(0.022, 0.036))
        self.loose_cmd = float(rng.uniform(0.512, 0.534))  # force-controlled grip: 0.6-1.5 N
        self.hold_steps = int(rng.integers(4, 7))
        self.phase = "approach"
        self.timer = 0
        self.still_steps = 0
        self.stuck_steps = 0
        self.last_tilt: float | None = None
        self.loosen_steps = 0
        self.cmd_pos = env.robot.target_pos.copy()
        self.gripper = 0.0
        self.hang = np.zeros(3)  # head centre relative to the TCP, felt from the squeeze on
        self.regrasps = 0
        self._aim()

    def _aim(self) -> None:
        """Turn the gripper so the pads' columns (tool y) run along the spoon."""
        axis = self.env.task.spoon_axis(self.env.client)
        self.yaw = float(math.atan2(axis[1], axis[0]) + math.pi / 2)

    @property
    def stats(self) -> dict[str, int]:
        """Per-episode counts stored with each demonstration."""
        return {"loosen_steps": int(self.loosen_steps), "regrasps": int(self.regrasps)}

    def _grasp_point(self) -> np.ndarray:
        task = self.env.task
        return task.handle_end(self.env.client) + task.spoon_axis(self.env.client) * self.grasp_from_end

    def _feel(self) -> None:
        """Where the head hangs from the TCP now (what the tactile band's angle and end show)."""
        tcp, _ = self.env.robot.tcp_pose()
        self.hang = self.env.task.head_centre(self.env.client) - tcp

    def _over_cup(self, z: float) -> np.ndarray:
        """The TCP position that puts the hanging head over the cup's centre, the TCP at height z."""
        cup = np.asarray(self.env.layout.cup_xy)
        return np.array([cup[0] - self.hang[0], cup[1] - self.hang[1], z])

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env, task = self.env, self.env.task
        c = task.config
        width = float(obs["robot_state"][9])
        travel_z = task.safe_z
        if self.phase == "approach":
            goal = self._grasp_point()
            goal[2] = c.stand_height + 0.06
            if self._move_towards(goal, self.speed):
                self.phase = "descend"
        elif self.phase == "descend":
            if self._move_towards(self._grasp_point(), 0.6 * self.speed):
                self.phase, self.timer = "close", 0
        elif self.phase == "close":
            self.gripper = 1.0
            self.timer += 1
            if self.timer >= 3 + self.hold_steps:
                if env.held_by_both(task.spoon_uid):
                    self.phase = "lift"
                else:
                    self.phase, self.timer = "regrasp", 0
                    self.regrasps += 1
        elif self.phase == "regrasp":  # the spoon is not between the fingers: open, rise, approach again
            if self._reopen(width, c.stand_height + 0.06):
                self._aim()
                self.phase = "approach"
        elif self.phase == "lift":
            if self._rise_to(travel_z, 0.8 * self.speed):
                self.phase = "loosen"
        elif self.phase == "loosen":  # let the head swing down; squeeze again once it hangs still
            self.gripper = self.loose_cmd
            self.loosen_steps += 1
            tilt = task.head_down_tilt(env.client)
            still = self.last_tilt is not None and abs(tilt - self.last_tilt) < math.radians(1.5)
            self.still_steps = self.still_steps + 1 if still and tilt < math.radians(30) else 0
            self.stuck_steps = self.stuck_steps + 1 if still and tilt >= math.radians(30) else 0
            if self.stuck_steps >= 3:  # stuck short of hanging (not a swing's turning point): loosen more
                self.loose_cmd = max(0.503, self.loose_cmd - 0.008)
                self.stuck_steps = 0
            self.last_tilt = tilt
            if self.still_steps >= 2 or self.loosen_steps >= 40:
                self.phase, self.timer = "squeeze", 0
        elif self.phase == "squeeze":
            self.gripper = 1.0
            self.timer += 1
            if self.timer >= 3:
                self._feel()
                self.phase = "carry"
        elif self.phase == "carry":  # the head may still sway: keep feeling where it hangs
            self._feel()
            if self._move_towards(self._over_cup(travel_z), self.speed):
                self.phase, self.timer, self.still_steps = "settle", 0, 0
        elif self.phase == "settle":  # wait above the cup until the head hangs still
            before = self.hang.copy()
            self._feel()
            self.timer += 1
            self.still_steps = self.still_steps + 1 if np.linalg.norm(self.hang - before) < 0.002 else 0
            self._move_towards(self._over_cup(travel_z), self.speed)
            if self.still_steps >= 2 or self.timer >= 10:
                self.phase = "insert"
        elif self.phase == "insert":  # lower until the head's tip is 12 mm above the cup floor
            self._feel()
            if self._move_towards(self._over_cup(c.cup_wall + 0.012 + c.head_half[0] - self.hang[2]), 0.6 * self.speed):
                self.phase, self.timer = "release", 0
        elif self.phase == "release":
            if self._release(width, 0.04):
                self.phase = "retreat"
        elif self.phase == "retreat":
            if self._rise_to(travel_z, self.speed):
                self.phase = "done"
        self.last_info = {"phase": self.phase}
        return self._action(self.yaw, self.gripper)
