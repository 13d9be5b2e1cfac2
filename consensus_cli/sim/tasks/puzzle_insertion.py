"""Puzzle insertion: pick two puzzle pieces, the goat and then the cow, and insert each into its hole.

Scene. A static puzzle board (24 x 12 cm, 25 mm thick) lies on the table at a random position and
yaw on the +y side of the workspace. It has two through-holes 11 cm apart: a 30 x 46 mm rectangle for
the goat (a 24 x 40 x 70 mm block) and a 32 x 32 mm square for the cow (a 26 mm cylinder, 70 mm
tall), i.e. 3 mm of clearance on each side. The pieces stand upright on the -y side at random
positions; the goat also at a random yaw. A piece counts as inserted when it stands upright inside
its hole, its bottom within 6 mm of the table (19 mm or more below the board's top face).

Why each modality is needed (the paper's "precise manipulation" task):

- Vision (the two side cameras / point cloud) locates the pieces and the board, and the board's yaw:
  where to grasp, where to carry and how to turn the goat all come from the cameras.
- Touch says where the piece sits in the hand. Grasps are never centred exactly: the demonstrations
  grasp each piece up to 10 mm off the pad centre across the fingers and at a varying height (and a
  learned policy's own grasps are off by its own error). With 3 mm of clearance, the carry target
  must be corrected by that in-hand offset to the millimetre. The 12 x 32 tactile image (2 mm pitch)
  shows it directly: the contact patch (a 20-column band for the goat's flat face, a 2-4 column line
  for the cow's side) moves across the pad with the offset. From the side cameras at 96 x 128 a
  pixel is 4-5 mm on the pieces and the fingers hide the grasped part, so vision sees the offset
  coarsely at best; robot_state does not see it at all (the gripper width is the same 24 mm for
  every grasp of a piece, whatever the offset).
- Tactile alone (with robot state) cannot know where the pieces or the board are.

Success: both pieces inserted. Sub-task flags in ``info`` (each "achieved so far in this episode"),
the paper's decomposition per piece: ``goat_picked`` / ``cow_picked`` (held by both fingers, 3 cm
off the table), ``goat_placed`` / ``cow_placed`` (the piece's bottom went below the board's top face
inside its hole), ``goat_inserted`` / ``cow_inserted``; and ``touched`` (a finger touched the piece
being worked on: the goat until it is inserted, then the cow), which the ``snatch`` perturbation uses.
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

PIECES = ("goat", "cow")


@dataclass(frozen=True)
class PuzzleInsertionConfig:
    """Geometry and randomisation of the task (metres, radians, seconds)."""

    board_x: tuple[float, float] = (0.50, 0.58)
    board_y: tuple[float, float] = (0.10, 0.15)
    board_yaw: tuple[float, float] = (-0.25, 0.25)
    board_half: tuple[float, float] = (0.12, 0.06)  # along the board's x (hole axis) and y
    board_thickness: float = 0.025
    hole_spacing: float = 0.11  # goat hole at -spacing/2, cow hole at +spacing/2 (board x)
    clearance: float = 0.003  # per side
    goat_half: tuple[float, float] = (0.012, 0.020)  # block cross-section half extents (piece x, y)
    cow_radius: float = 0.013
    piece_height: float = 0.070
    piece_mass: float = 0.04
    pick_x: tuple[float, float] = (0.44, 0.60)
    pick_y: tuple[float, float] = (-0.20, -0.06)
    pick_min_gap: float = 0.09  # between the two pieces' centres
    goat_yaw: tuple[float, float] = (-0.40, 0.40)
    inserted_height: float = 0.006  # piece bottom at most this far above the table
    upright_tilt: float = 0.20  # rad
    time_limit_s: float = 25.0  # scripted expert: 100/100 on seeds 0..99, mean 10.4 s, max 12.4 s -> 2x its slowest
    approach_height: float = 0.22  # TCP height of the home pose


@dataclass(frozen=True)
class Layout:
    """One episode's scene: board pose and the pieces' start poses (world x, y, yaw)."""

    board_xy: tuple[float, float]
    board_yaw: float
    goat: tuple[float, float, float]
    cow: tuple[float, float, float]

    def moved(self, **changes) -> "Layout":
        return dataclasses.replace(self, **changes)


def _rot2(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def wrap_half_turn(angle: float) -> float:
    """Angle modulo pi, in [-pi/2, pi/2): a block and a parallel gripper look the same turned by pi."""
    return float((angle + math.pi / 2) % math.pi - math.pi / 2)


class PuzzleInsertionTask:
    name = "puzzle_insertion"
    subtask_keys = ("touched", "goat_picked", "goat_placed", "goat_inserted", "cow_picked", "cow_placed",
                    "cow_inserted")

    def __init__(self, config: PuzzleInsertionConfig | None = None):
        self.config = config or PuzzleInsertionConfig()
        c = self.config
        self.time_limit_s = c.time_limit_s
        self.workspace_min = (0.20, -0.40, 0.0)
        self.workspace_max = (0.85, 0.40, 0.50)
        self.board_uid = -1
        self.piece_uids: dict[str, int] = {}
        self.layout: Layout | None = None

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)

    # --- geometry -------------------------------------------------------------------------------
    @property
    def board_top_z(self) -> float:
        return self.config.board_thickness

    @property
    def safe_z(self) -> float:
        """A TCP height at which a held piece clears the board and the other piece."""
        return self.config.piece_height + 0.09

    def hole_half(self, piece: str) -> tuple[float, float]:
        c = self.config
        if piece == "goat":
            return (c.goat_half[0] + c.clearance, c.goat_half[1] + c.clearance)
        return (c.cow_radius + c.clearance, c.cow_radius + c.clearance)

    def hole_local_x(self, piece: str) -> float:
        return (-0.5 if piece == "goat" else 0.5) * self.config.hole_spacing

    def hole_xy(self, layout: Layout, piece: str) -> np.ndarray:
        return np.asarray(layout.board_xy) + _rot2(layout.board_yaw) @ np.array([self.hole_local_x(piece), 0.0])

    def to_board(self, layout: Layout, world_xy) -> np.ndarray:
        return _rot2(layout.board_yaw).T @ (np.asarray(world_xy[:2], dtype=np.float64) - np.asarray(layout.board_xy))

    # --- layout ---------------------------------------------------------------------------------
    def sample_pick_poses(self, rng: np.random.Generator) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        c = self.config
        while True:  # rejection sampling: a handful of draws at most for these ranges
            g = np.array([rng.uniform(*c.pick_x), rng.uniform(*c.pick_y)])
            w = np.array([rng.uniform(*c.pick_x), rng.uniform(*c.pick_y)])
            if np.linalg.norm(g - w) >= c.pick_min_gap:
                break
        gy = float(rng.uniform(*c.goat_yaw))
        return (float(g[0]), float(g[1]), gy), (float(w[0]), float(w[1]), 0.0)

    def sample_layout(self, rng: np.random.Generator) -> Layout:
        c = self.config
        xy = (float(rng.uniform(*c.board_x)), float(rng.uniform(*c.board_y)))
        yaw = float(rng.uniform(*c.board_yaw))
        goat, cow = self.sample_pick_poses(rng)
        return Layout(xy, yaw, goat, cow)

    # --- building -----------------------------------------------------------------------------
    def _board_boxes(self) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
        """The board as boxes (half extents, centre) in its own frame, leaving the two holes open."""
        c = self.config
        L, W, T = c.board_half[0], c.board_half[1], c.board_thickness
        holes = sorted((self.hole_local_x(pc) - self.hole_half(pc)[0], self.hole_local_x(pc) + self.hole_half(pc)[0],
                        self.hole_half(pc)[1]) for pc in PIECES)
        boxes = []
        x = -L
        for x0, x1, hy in holes:
            if x0 > x:  # solid strip before the hole, across the full width
                boxes.append((((x0 - x) / 2, W, T / 2), ((x0 + x) / 2, 0.0, T / 2)))
            half = ((x1 - x0) / 2, (W - hy) / 2, T / 2)  # beside the hole, on both sides
            boxes.append((half, ((x0 + x1) / 2, (W + hy) / 2, T / 2)))
            boxes.append((half, ((x0 + x1) / 2, -(W + hy) / 2, T / 2)))
            x = x1
        boxes.append((((L - x) / 2, W, T / 2), ((L + x) / 2, 0.0, T / 2)))
        return boxes

    def build(self, client: int, layout: Layout) -> None:
        c = self.config
        self.layout = layout
        boxes = self._board_boxes()
        n = len(boxes)
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * n, halfExtents=[b[0] for b in boxes], collisionFramePositions=[b[1] for b in boxes],
            physicsClientId=client,
        )
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * n, halfExtents=[b[0] for b in boxes], visualFramePositions=[b[1] for b in boxes],
            rgbaColors=[[0.30, 0.50, 0.32, 1]] * n, physicsClientId=client,
        )
        bx, by = layout.board_xy
        self.board_uid = p.createMultiBody(
            0, col, vis, [bx, by, 0.0], p.getQuaternionFromEuler([0, 0, layout.board_yaw]), physicsClientId=client,
        )
        p.setCollisionFilterGroupMask(self.board_uid, -1, rb.STATIC_GROUP, rb.STATIC_MASK, physicsClientId=client)
        p.changeDynamics(self.board_uid, -1, lateralFriction=0.5, physicsClientId=client)
        h = c.piece_height
        gx, gy = c.goat_half
        goat_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[gx, gy, h / 2], physicsClientId=client)
        goat_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[gx, gy, h / 2], rgbaColor=[0.90, 0.60, 0.15, 1],
                                       physicsClientId=client)
        cow_col = p.createCollisionShape(p.GEOM_CYLINDER, radius=c.cow_radius, height=h, physicsClientId=client)
        cow_vis = p.createVisualShape(p.GEOM_CYLINDER, radius=c.cow_radius, length=h, rgbaColor=[0.92, 0.92, 0.95, 1],
                                      physicsClientId=client)
        self.piece_uids = {}
        for name, (pc, pv), pose in (("goat", (goat_col, goat_vis), layout.goat), ("cow", (cow_col, cow_vis), layout.cow)):
            uid = p.createMultiBody(c.piece_mass, pc, pv, [pose[0], pose[1], h / 2 + 1e-4],
                                    p.getQuaternionFromEuler([0, 0, pose[2]]), physicsClientId=client)
            p.setCollisionFilterGroupMask(uid, -1, rb.OBJECT_GROUP, rb.OBJECT_MASK, physicsClientId=client)
            p.changeDynamics(uid, -1, lateralFriction=1.0, spinningFriction=0.003, rollingFriction=0.0005,
                             linearDamping=0.04, angularDamping=0.04, physicsClientId=client)
            self.piece_uids[name] = uid

    def home_pose(self, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.40, 0.0, self.config.approach_height]), rb.top_down_rotation(0.0)

    # --- state ----------------------------------------------------------------------------------
    def piece_pose(self, client: int, piece: str) -> tuple[np.ndarray, np.ndarray]:
        pos, q = p.getBasePositionAndOrientation(self.piece_uids[piece], physicsClientId=client)
        return np.asarray(pos), rb.matrix_from_quat(q)

    def piece_status(self, client: int, piece: str) -> dict[str, bool]:
        """Geometric state of one piece: inside its hole's footprint, below the board top, inserted; its bottom's
        height and its centre's offset from its hole (board frame, metres)."""
        c = self.config
        pos, R = self.piece_pose(client, piece)
        tilt = math.acos(float(np.clip(R[2, 2], -1.0, 1.0)))
        bottom = pos[2] - c.piece_height / 2 * math.cos(tilt)
        local = self.to_board(self.layout, pos) - np.array([self.hole_local_x(piece), 0.0])
        hx, hy = self.hole_half(piece)
        in_hole = abs(local[0]) < hx and abs(local[1]) < hy
        placed = in_hole and bottom < self.board_top_z
        return {
            "placed": bool(placed),
            "inserted": bool(placed and bottom < c.inserted_height and tilt < c.upright_tilt),
            "bottom_z": float(bottom),
            "hole_offset": local,
        }

    def current_piece(self, client: int) -> str | None:
        """The piece being worked on: the first one not inserted yet (None when both are)."""
        for piece in PIECES:
            if not self.piece_status(client, piece)["inserted"]:
                return piece
        return None

    # --- evaluation -----------------------------------------------------------------------------
    def evaluate(self, env: ManipulationEnv) -> dict[str, bool]:
        client = env.client
        contacts = env.finger_contacts()
        flags: dict[str, bool] = {}
        inserted = []
        for piece in PIECES:
            uid = self.piece_uids[piece]
            st = self.piece_status(client, piece)
            held = env.held_by_both(uid, contacts)
            flags[f"{piece}_picked"] = bool(held and st["bottom_z"] > 0.03)
            flags[f"{piece}_placed"] = st["placed"]
            flags[f"{piece}_inserted"] = st["inserted"]
            inserted.append(st["inserted"])
        current = next((pc for pc, done in zip(PIECES, inserted) if not done), None)
        flags["touched"] = bool(current is not None and any(self.piece_uids[current] in s for s in contacts))
        flags["success"] = bool(all(inserted))
        flags["in_contact"] = bool(any(len(s) > 0 for s in contacts))
        return flags

    # --- perturbations ----------------------------------------------------------------------------
    def snatch(self, client: int, rng: np.random.Generator) -> str | None:
        """Take the piece being worked on away and put it down upright elsewhere in the pick area."""
        piece = self.current_piece(client)
        if piece is None:
            return None
        other = PIECES[1 - PIECES.index(piece)]
        other_pos, _ = self.piece_pose(client, other)
        c = self.config
        for _ in range(100):
            xy = np.array([rng.uniform(*c.pick_x), rng.uniform(*c.pick_y)])
            if np.linalg.norm(xy - other_pos[:2]) >= c.pick_min_gap:
                break
        yaw = float(rng.uniform(*c.goat_yaw)) if piece == "goat" else 0.0
        uid = self.piece_uids[piece]
        p.resetBasePositionAndOrientation(uid, [float(xy[0]), float(xy[1]), c.piece_height / 2 + 1e-4],
                                          p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=client)
        p.resetBaseVelocity(uid, [0, 0, 0], [0, 0, 0], physicsClientId=client)
        return f"snatch {piece} to ({xy[0]:.3f}, {xy[1]:.3f})"

    def privileged_state(self, client: int) -> dict[str, np.ndarray]:
        """Piece poses and the board pose (pos 3 + quat xyzw 4); for analysis only."""
        return body_poses(client, {"goat_pose": self.piece_uids.get("goat", -1),
                                   "cow_pose": self.piece_uids.get("cow", -1), "board_pose": self.board_uid})


class PuzzleInsertionEnv(TaskEnv):
    """``consensus/PuzzleInsertion-v0``. Keyword arguments override PuzzleInsertionConfig / SimConfig fields."""

    label, task_cls, config_cls = "puzzle-insertion", PuzzleInsertionTask, PuzzleInsertionConfig

    @classmethod
    def default_sim(cls) -> SimConfig:
        return SimConfig(robot=rb.RobotConfig(coupled_fingers=True))  # a held piece stays centred between the fingers


class PuzzleExpert(CartesianScript):
    """Scripted expert: for the goat, then the cow: grasp (off centre), lift, carry to the hole corrected
    by the in-hand offset, insert, release.

    Privileged state is used only where a sensing policy has the same information: the pieces' and
    the board's poses (the cameras see them) and, after the grasp, where the piece sits in the hand
    (what the tactile images show; measured once, when the lift starts). The grasp itself is made off
    centre on purpose, by a per-seed amount (``default_rng([seed, 3])``): up to 10 mm across the pads
    and a grasp height 14-22 mm below the piece's top, together with the travel speed and how long it
    squeezes. So the demonstrations show in-hand offsets of every size, each corrected at the hole.
    A grasp that does not hold (both fingers on the piece after the squeeze) is retried.
    """

    task = "puzzle_insertion"

    def reset(self) -> None:
        rng = self._episode_rng()
        env = self.env
        self.speed = float(rng.uniform(0.022, 0.029))  # m per control step (max 0.03)
        self.offsets = {pc: float(rng.uniform(-0.010, 0.010)) for pc in PIECES}  # across the pads (tool y)
        self.depths = {pc: float(rng.uniform(0.014, 0.022)) for pc in PIECES}  # TCP below the piece's top
        self.hold_steps = int(rng.integers(5, 8))
        self.piece_index = 0
        self.phase = "approach"
        self.timer = 0
        self.retries = 0
        self.cmd_pos = env.robot.target_pos.copy()
        self.gripper = 0.0
        self.in_hand: np.ndarray | None = None  # piece centre in the tool frame, measured at the lift
        self.in_hand_yaw = 0.0
        self._grasp_yaw()

    @property
    def stats(self) -> dict[str, int]:
        """Per-episode counts stored with each demonstration."""
        return {"regrasps": int(self.retries)}

    @property
    def piece(self) -> str:
        return PIECES[min(self.piece_index, len(PIECES) - 1)]

    def _grasp_yaw(self) -> None:
        task, layout = self.env.task, self.env.layout
        if self.piece == "goat":  # close across the block's 24 mm side
            _, R = task.piece_pose(self.env.client, "goat")
            self.yaw = wrap_half_turn(math.atan2(R[1, 0], R[0, 0]))
        else:  # a cylinder: any yaw holds; take the board's so no turn is needed at the hole
            self.yaw = wrap_half_turn(layout.board_yaw)

    def _holding(self) -> bool:
        return self.env.held_by_both(self.env.task.piece_uids[self.piece])

    def _grasp_point(self) -> np.ndarray:
        task, c = self.env.task, self.env.task.config
        pos, _ = task.piece_pose(self.env.client, self.piece)
        R = rb.top_down_rotation(self.yaw)
        tcp = pos - R[:, 1] * self.offsets[self.piece]  # the piece's centre lands off the pad centre
        tcp[2] = c.piece_height - self.depths[self.piece]
        return tcp

    def _feel(self) -> None:
        """Where the held piece sits in the hand now (the tactile images' information)."""
        env = self.env
        tcp, R = env.robot.tcp_pose()
        pos, Rp = env.task.piece_pose(env.client, self.piece)
        self.in_hand = R.T @ (pos - tcp)
        tool_yaw = math.atan2(R[1, 0], R[0, 0])
        self.in_hand_yaw = wrap_half_turn(math.atan2(Rp[1, 0], Rp[0, 0]) - tool_yaw)

    def _hole_target(self, z_bottom: float) -> np.ndarray:
        """TCP position that puts the held piece's centre over its hole with its bottom at z_bottom."""
        task, c = self.env.task, self.env.task.config
        R = rb.top_down_rotation(self.yaw)
        off = R @ self.in_hand
        hole = task.hole_xy(self.env.layout, self.piece)
        return np.array([hole[0] - off[0], hole[1] - off[1], z_bottom + c.piece_height / 2 - off[2]])

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env, task = self.env, self.env.task
        c = task.config
        width = float(obs["robot_state"][9])
        travel_z = task.safe_z
        if self.phase == "approach":
            goal = self._grasp_point()
            goal[2] = travel_z
            if self._move_towards(goal, self.speed):
                self.phase = "descend"
        elif self.phase == "descend":
            slow = 0.7 * self.speed if self.cmd_pos[2] < c.piece_height + 0.02 else self.speed
            if self._move_towards(self._grasp_point(), slow):
                self.phase, self.timer = "close", 0
        elif self.phase == "close":
            self.gripper = 1.0
            self.timer += 1
            if self.timer >= 4 + self.hold_steps:
                if self._holding():
                    self._feel()
                    self.phase = "lift"
                else:
                    self.phase, self.timer = "regrasp", 0
                    self.retries += 1
        elif self.phase == "regrasp":  # open and rise a little, then approach again
            if self._reopen(width, c.piece_height + 0.03):
                self._grasp_yaw()
                self.phase = "approach"
        elif self.phase == "lift":
            if not self._holding():
                self.phase, self.timer = "regrasp", 0
                self.retries += 1
            else:
                self._feel()
                if self._rise_to(travel_z, 0.8 * self.speed):
                    if self.piece == "goat":  # turn the block so it lines up with its hole
                        self.yaw = wrap_half_turn(env.layout.board_yaw - self.in_hand_yaw)
                    self.phase = "carry"
        elif self.phase == "carry":
            if self._holding():
                self._feel()
            goal = self._hole_target(0.0)
            goal[2] = travel_z
            if self._move_towards(goal, self.speed):
                self.phase = "insert"
        elif self.phase == "insert":
            goal = self._hole_target(0.004)
            slow = 0.5 * self.speed if self.cmd_pos[2] < travel_z - 0.03 else self.speed
            if self._move_towards(goal, slow):
                self.phase, self.timer = "release", 0
        elif self.phase == "release":
            if self._release(width, 0.05):
                self.phase = "retreat"
        elif self.phase == "retreat":
            if self._rise_to(travel_z, self.speed):
                self.piece_index += 1
                if self.piece_index < len(PIECES):
                    self._grasp_yaw()
                    self.phase = "approach"
                else:
                    self.phase = "done"
        self.last_info = {"phase": self.phase, "piece": self.piece}
        return self._action(self.yaw, self.gripper)
