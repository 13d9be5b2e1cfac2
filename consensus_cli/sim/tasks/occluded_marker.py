"""Occluded marker picking: find a marker hidden in an opaque container by touch, pick it out.

Scene. An opaque, open-top container (a trough, 30 x 12 cm inside, walls 9 cm high) stands on the
table at a random position and yaw. Its floor is divided, invisibly, into three slots along its
long axis. One slot holds the marker (a 16 mm cylinder, 9 cm long, lying across the trough), one
holds a distractor of exactly the same width (a 16 mm square bar), one is empty; which slot holds
what, and each object's offset and yaw inside its slot, are random.

Why each modality is needed (the sparsity the paper's experiment relies on):

- Vision (the two side cameras / point cloud) sees the container, so it is what tells the policy
  where the container is and how it is turned: the approach and the search pattern live in the
  container's frame, which varies from episode to episode. The cameras sit ~22 degrees above the
  table, so the 9 cm walls hide the container floor from both views: once an object is inside,
  no pixel of it is visible (tests check this with segmentation masks). Vision cannot say which
  slot holds the marker.
- Touch tells marker from not-marker. The search probes the slots in a fixed order: descend, close,
  feel. Closing on the empty slot leaves the fingers shut; closing on the marker or on the
  distractor both stop the fingers at the same 16 mm, so the gripper width in robot_state cannot
  tell them apart (the gripper-width leak is closed on purpose). The 12 x 32 tactile image can:
  the cylinder presses a thin line (2-4 taxel rows), the flat bar a full band (8 rows). Whether to
  lift or to open and move on is therefore decided by the tactile image.
- Tactile alone (with robot state) cannot know where the container is, so it cannot approach.

Success: the marker is held by both fingers with its lowest point above the container rim.
Sub-task flags in ``info`` (each "achieved so far in this episode"): ``reached`` (TCP inside the
container below the rim), ``touched`` (a finger touched the marker), ``grasped`` (both fingers on
the marker), ``lifted`` (grasped and raised 3 cm off the floor).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from consensus_cli.sim import robot as rb
from consensus_cli.sim.env import ManipulationEnv, TaskEnv, body_poses


@dataclass(frozen=True)
class OccludedMarkerConfig:
    """Geometry and randomisation of the task (metres, radians, seconds)."""

    container_x: tuple[float, float] = (0.47, 0.60)
    container_y: tuple[float, float] = (-0.12, 0.12)
    container_yaw: tuple[float, float] = (-0.30, 0.30)
    inner_length: float = 0.30  # along the container's x axis (the probing axis)
    inner_width: float = 0.12
    wall_height: float = 0.09  # above the table
    wall_thickness: float = 0.01
    floor_thickness: float = 0.004
    n_slots: int = 3
    slot_pitch: float = 0.095
    jitter_along: float = 0.012
    jitter_across: float = 0.010
    jitter_yaw: float = 0.15
    marker_radius: float = 0.008
    marker_length: float = 0.09
    marker_mass: float = 0.015
    block_size: float = 0.016  # same width as the marker: the gripper width cannot tell them apart
    block_length: float = 0.07
    block_mass: float = 0.02
    distractor: bool = True
    time_limit_s: float = 14.0  # scripted expert: mean 5.8 s, max 8.5 s on seeds 0..59 -> ~2.4x the mean
    approach_height: float = 0.22  # TCP height of the home pose


@dataclass(frozen=True)
class Layout:
    """One episode's scene: container pose, slot contents and per-object offsets (container frame)."""

    container_xy: tuple[float, float]
    container_yaw: float
    marker_slot: int
    block_slot: int  # -1 when there is no distractor
    marker_offset: tuple[float, float, float]  # along, across, yaw
    block_offset: tuple[float, float, float]

    def moved(self, **changes) -> "Layout":
        return dataclasses.replace(self, **changes)


def _yaw_quat(yaw: float, lying: bool) -> tuple[float, ...]:
    """Object long axis along the container's y axis (across the trough)."""
    if lying:  # cylinder: its z axis -> container y
        return p.getQuaternionFromEuler([math.pi / 2, 0.0, yaw])
    return p.getQuaternionFromEuler([0.0, 0.0, yaw])


class OccludedMarkerTask:
    name = "occluded_marker"
    subtask_keys = ("reached", "touched", "grasped", "lifted")

    def __init__(self, config: OccludedMarkerConfig | None = None):
        self.config = config or OccludedMarkerConfig()
        c = self.config
        self.time_limit_s = c.time_limit_s
        self.workspace_min = (0.20, -0.40, 0.0)
        self.workspace_max = (0.85, 0.40, 0.50)
        self.container_uid = self.marker_uid = self.block_uid = -1
        self.layout: Layout | None = None

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)

    # --- geometry -------------------------------------------------------------------------------
    @property
    def floor_z(self) -> float:
        return self.config.floor_thickness

    @property
    def rim_z(self) -> float:
        return self.config.wall_height

    @property
    def safe_z(self) -> float:
        """A TCP height from which the gripper clears the container walls."""
        return self.rim_z + 0.04

    def slot_centers(self) -> np.ndarray:
        c = self.config
        return (np.arange(c.n_slots) - (c.n_slots - 1) / 2) * c.slot_pitch

    def to_world(self, layout: Layout, local_xy: tuple[float, float]) -> np.ndarray:
        cx, cy = layout.container_xy
        cyaw, syaw = math.cos(layout.container_yaw), math.sin(layout.container_yaw)
        x, y = local_xy
        return np.array([cx + cyaw * x - syaw * y, cy + syaw * x + cyaw * y])

    def to_local(self, layout: Layout, world_xy) -> np.ndarray:
        cx, cy = layout.container_xy
        dx, dy = world_xy[0] - cx, world_xy[1] - cy
        c, s = math.cos(layout.container_yaw), math.sin(layout.container_yaw)
        return np.array([c * dx + s * dy, -s * dx + c * dy])

    # --- layout ---------------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator) -> Layout:
        c = self.config
        xy = (float(rng.uniform(*c.container_x)), float(rng.uniform(*c.container_y)))
        yaw = float(rng.uniform(*c.container_yaw))
        slots = rng.permutation(c.n_slots)
        offs = [
            (float(rng.uniform(-c.jitter_along, c.jitter_along)), float(rng.uniform(-c.jitter_across, c.jitter_across)),
             float(rng.uniform(-c.jitter_yaw, c.jitter_yaw)))
            for _ in range(2)
        ]
        return Layout(xy, yaw, int(slots[0]), int(slots[1]) if c.distractor else -1, offs[0], offs[1])

    def object_pose(self, layout: Layout, slot: int, offset, height: float) -> tuple[list[float], float]:
        along = self.slot_centers()[slot] + offset[0]
        xy = self.to_world(layout, (along, offset[1]))
        return [float(xy[0]), float(xy[1]), self.floor_z + height / 2 + 1e-4], layout.container_yaw + offset[2]

    # --- building -----------------------------------------------------------------------------
    def build(self, client: int, layout: Layout) -> None:
        c = self.config
        self.layout = layout
        L, W, H, t, ft = c.inner_length, c.inner_width, c.wall_height, c.wall_thickness, c.floor_thickness
        boxes = [  # (half extents, centre) in the container frame
            ((L / 2 + t, W / 2 + t, ft / 2), (0, 0, ft / 2)),
            ((L / 2 + t, t / 2, H / 2), (0, W / 2 + t / 2, H / 2)),
            ((L / 2 + t, t / 2, H / 2), (0, -W / 2 - t / 2, H / 2)),
            ((t / 2, W / 2, H / 2), (L / 2 + t / 2, 0, H / 2)),
            ((t / 2, W / 2, H / 2), (-L / 2 - t / 2, 0, H / 2)),
        ]
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * 5, halfExtents=[b[0] for b in boxes], collisionFramePositions=[b[1] for b in boxes],
            physicsClientId=client,
        )
        colors = [[0.35, 0.27, 0.2, 1]] + [[0.55, 0.4, 0.25, 1]] * 4
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * 5, halfExtents=[b[0] for b in boxes], visualFramePositions=[b[1] for b in boxes],
            rgbaColors=colors, physicsClientId=client,
        )
        cxy = layout.container_xy
        self.container_uid = p.createMultiBody(
            0, col, vis, [cxy[0], cxy[1], 0.0], p.getQuaternionFromEuler([0, 0, layout.container_yaw]),
            physicsClientId=client,
        )
        # marker: cylinder lying across the trough
        r, ml = c.marker_radius, c.marker_length
        mcol = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=ml, physicsClientId=client)
        mvis = p.createVisualShape(p.GEOM_CYLINDER, radius=r, length=ml, rgbaColor=[0.85, 0.1, 0.1, 1], physicsClientId=client)
        pos, yaw = self.object_pose(layout, layout.marker_slot, layout.marker_offset, 2 * r)
        self.marker_uid = p.createMultiBody(c.marker_mass, mcol, mvis, pos, _yaw_quat(yaw, True), physicsClientId=client)
        self.block_uid = -1
        if layout.block_slot >= 0:
            b = c.block_size / 2
            he = [b, c.block_length / 2, b]
            bcol = p.createCollisionShape(p.GEOM_BOX, halfExtents=he, physicsClientId=client)
            bvis = p.createVisualShape(p.GEOM_BOX, halfExtents=he, rgbaColor=[0.2, 0.45, 0.75, 1], physicsClientId=client)
            pos, yaw = self.object_pose(layout, layout.block_slot, layout.block_offset, c.block_size)
            self.block_uid = p.createMultiBody(c.block_mass, bcol, bvis, pos, _yaw_quat(yaw, False), physicsClientId=client)
        p.setCollisionFilterGroupMask(self.container_uid, -1, rb.STATIC_GROUP, rb.STATIC_MASK, physicsClientId=client)
        for uid in (self.marker_uid, self.block_uid):
            if uid >= 0:
                p.setCollisionFilterGroupMask(uid, -1, rb.OBJECT_GROUP, rb.OBJECT_MASK, physicsClientId=client)
        for uid in (self.marker_uid, self.block_uid):
            if uid >= 0:
                p.changeDynamics(
                    uid, -1, lateralFriction=1.0, spinningFriction=0.002, rollingFriction=0.0005,
                    linearDamping=0.04, angularDamping=0.04, physicsClientId=client,
                )

    def move_marker(self, client: int, slot: int, offset: tuple[float, float, float]) -> None:
        """Teleport the marker to another slot (the 'snatch' perturbation)."""
        pos, yaw = self.object_pose(self.layout, slot, offset, 2 * self.config.marker_radius)
        p.resetBasePositionAndOrientation(self.marker_uid, pos, _yaw_quat(yaw, True), physicsClientId=client)
        p.resetBaseVelocity(self.marker_uid, [0, 0, 0], [0, 0, 0], physicsClientId=client)
        self.layout = self.layout.moved(marker_slot=slot, marker_offset=offset)

    def snatch(self, client: int, rng: np.random.Generator) -> str | None:
        """Move the marker to another, free slot (the 'snatch' perturbation); None when none is free."""
        occupied = {self.marker_slot_now(client), self.layout.block_slot}
        free = [s for s in range(self.config.n_slots) if s not in occupied]
        if not free:
            return None
        slot = int(free[int(rng.integers(len(free)))])
        c = self.config
        off = (float(rng.uniform(-c.jitter_along, c.jitter_along)), float(rng.uniform(-c.jitter_across, c.jitter_across)),
               float(rng.uniform(-c.jitter_yaw, c.jitter_yaw)))
        self.move_marker(client, slot, off)
        return f"snatch marker to slot {slot}"

    def marker_slot_now(self, client: int) -> int:
        """Which slot the marker's centre lies in now (-1 when outside all slots)."""
        pos, _ = p.getBasePositionAndOrientation(self.marker_uid, physicsClientId=client)
        x = self.to_local(self.layout, pos)[0]
        d = np.abs(self.slot_centers() - x)
        k = int(np.argmin(d))
        return k if d[k] < self.config.slot_pitch / 2 else -1

    def home_pose(self, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.40, 0.0, self.config.approach_height]), rb.top_down_rotation(0.0)

    # --- evaluation -----------------------------------------------------------------------------
    def evaluate(self, env: ManipulationEnv) -> dict[str, bool]:
        c, client = self.config, env.client
        contacts = env.finger_contacts()
        on_marker = [self.marker_uid in s for s in contacts]
        mpos, _ = p.getBasePositionAndOrientation(self.marker_uid, physicsClientId=client)
        tcp, _ = env.robot.tcp_pose()
        local = self.to_local(self.layout, tcp[:2])
        inside = abs(local[0]) < c.inner_length / 2 and abs(local[1]) < c.inner_width / 2 and tcp[2] < self.rim_z
        grasped = all(on_marker)
        lowest = mpos[2] - c.marker_radius
        return {
            "reached": bool(inside),
            "touched": bool(any(on_marker)),
            "grasped": bool(grasped),
            "lifted": bool(grasped and lowest > self.floor_z + 0.03),
            "success": bool(grasped and lowest > self.rim_z),
            "in_contact": bool(any(len(s) > 0 for s in contacts)),
        }

    def privileged_state(self, client: int) -> dict[str, np.ndarray]:
        """Object poses (pos 3 + quat xyzw 4) and the container pose; for analysis only."""
        return body_poses(client, {"marker_pose": self.marker_uid, "block_pose": self.block_uid,
                                   "container_pose": self.container_uid})


class OccludedMarkerEnv(TaskEnv):
    """``consensus/OccludedMarker-v0``. Keyword arguments override OccludedMarkerConfig / SimConfig fields."""

    label, task_cls, config_cls = "occluded-marker", OccludedMarkerTask, OccludedMarkerConfig
