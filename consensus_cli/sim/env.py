"""Gymnasium base environment: a UR5e + gripper on a table, two side cameras, two tactile pads.

Every reset rebuilds the world from scratch (``resetSimulation``) in the env's own ``p.DIRECT``
client, so the same seed gives the same episode bit for bit, in any process: saveState/restoreState
is not deterministic in pybullet, a rebuilt world is. No wall clock, threads or unseeded noise are
used; every random draw comes from generators derived from the episode seed:

- ``task_rng = default_rng([seed, 0])`` draws the scene layout,
- ``sensor_rng = default_rng([seed, 1])`` sub-samples the point cloud,
- ``perturb_rng = default_rng([seed, 2])`` is reserved for perturbations (see perturbations.py).

Control runs at 10 Hz: each ``step`` takes an absolute TCP pose (position + 6-D rotation, the first
two columns of the rotation matrix) and a gripper command in [0, 1] (0 = open, 1 = closed), then
runs 24 physics steps at 240 Hz while the controller interpolates the pose (robot.py).

Speed: the robot's base and shoulder no longer touch the table (``SimConfig.robot_table_contact``, a
permanent contact that cost a third of the physics), and the sensors skip work whose result is known
exactly (``cache_static_render``, ``skip_unloaded_pads``; blacked-out cameras are not rendered).
``SimConfig.reference()`` turns all of that off again: the simulator as it was before, which
tests/test_sim_fast.py compares against.
``env.phase_s`` (None, or a dict the caller sets) accumulates seconds per phase of ``step``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import pybullet as p

from consensus_cli.data.keys import ACTION_DIM, IMAGE_SHAPE, ROBOT_STATE_DIM, TACTILE_SHAPE
from consensus_cli.errors import ConsensusError
from consensus_cli.sim import robot as rb
from consensus_cli.sim.cameras import THIRD_PERSON, CameraConfig, CameraRig
from consensus_cli.sim.tactile import TactileConfig, TactileSensor

TACTILE_KEYS = ("tactile_left", "tactile_right")


@dataclass(frozen=True)
class SimConfig:
    """Physics and sensor settings shared by every task."""

    time_step_s: float = 1.0 / 240.0
    physics_steps: int = 24  # per 10 Hz control step
    solver_iterations: int = 150
    settle_steps: int = 48  # physics steps after a rebuild so objects come to rest
    robot: rb.RobotConfig = field(default_factory=rb.RobotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    render_size: tuple[int, int] = (240, 320)  # (H, W) of render()
    # The UR5e's base and shoulder-pan link stand on the table top (their cylinders start at z = 0), which
    # gave a permanent, penetrating contact that every solver iteration carried through the whole arm (a
    # third of the step's time). A bolted base does not rub the table: off, those two links ignore the table.
    robot_table_contact: bool = False
    # Work skipped because its result is known exactly (bit-for-bit the same observations either way):
    cache_static_render: bool = True  # cameras: static bodies rendered once, moving ones composited (cameras.py)
    skip_unloaded_pads: bool = True  # tactile: no rays for a pad that carries no contact force (tactile.py)

    def reference(self) -> "SimConfig":
        """These settings with every speed-up off: the simulator as it was before them."""
        return dataclasses.replace(self, **REFERENCE_SPEED_SETTINGS)

    @property
    def control_dt_s(self) -> float:
        return self.time_step_s * self.physics_steps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def observation_keys(self) -> tuple[str, ...]:
        """The observation keys an env with these settings returns (and a collection writes)."""
        return tuple(self.observation_shapes())

    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """{observation key: per-step shape} an env with these settings returns (and a collection writes)."""
        cam, tac = self.camera, self.tactile
        shapes: dict[str, tuple[int, ...]] = {c.name: (cam.height, cam.width, 3) for c in cam.cameras}
        shapes.update({k: (tac.rows, tac.cols) for k in TACTILE_KEYS})
        shapes["pointcloud"] = (cam.num_points, 3)
        shapes["robot_state"] = (ROBOT_STATE_DIM,)
        return shapes


# The SimConfig values of the simulator before the speed-ups (SimConfig.reference() applies them).
REFERENCE_SPEED_SETTINGS = {"robot_table_contact": True, "cache_static_render": False, "skip_unloaded_pads": False}


def split_overrides(task_label: str, config: Any, sim: "SimConfig | None", renderer: str | None,
                    overrides: dict) -> tuple[Any, "SimConfig"]:
    """Apply keyword overrides to a task config (a dataclass) and the SimConfig; unknown names are refused.

    ``renderer="egl"`` renders the cameras with the EGL plugin instead of TinyRenderer (CPU)."""
    if renderer is not None:
        base = sim or SimConfig()
        sim = dataclasses.replace(base, camera=dataclasses.replace(base.camera, renderer=renderer))
    task_fields = {f.name for f in dataclasses.fields(config)}
    sim_fields = {f.name for f in dataclasses.fields(SimConfig)}
    unknown = set(overrides) - task_fields - sim_fields
    if unknown:
        raise ConsensusError(f"unknown {task_label} option(s) {sorted(unknown)}; valid: {sorted(task_fields | sim_fields)}")
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if k in task_fields})
    sim = dataclasses.replace(sim or SimConfig(), **{k: v for k, v in overrides.items() if k in sim_fields})
    return config, sim


def body_poses(client: int, bodies: dict[str, int]) -> dict[str, np.ndarray]:
    """Each body's pose as float32 (pos 3 + quat xyzw 4); zeros for a body that is absent (uid < 0)."""
    out = {}
    for name, uid in bodies.items():
        if uid < 0:
            out[name] = np.zeros(7, dtype=np.float32)
            continue
        pos, q = p.getBasePositionAndOrientation(uid, physicsClientId=client)
        out[name] = np.asarray(list(pos) + list(q), dtype=np.float32)
    return out


class Task(Protocol):
    """What a task supplies to :class:`ManipulationEnv`."""

    name: str
    time_limit_s: float
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    subtask_keys: tuple[str, ...]  # the sub-task flags evaluate() reports, in the order tables show them
    safe_z: float  # a TCP height from which the gripper can move anywhere without hitting the scene

    def sample_layout(self, rng: np.random.Generator) -> Any: ...

    def build(self, client: int, layout: Any) -> None: ...

    def home_pose(self, layout: Any) -> tuple[np.ndarray, np.ndarray]: ...

    def evaluate(self, env: "ManipulationEnv") -> dict[str, bool]: ...

    def privileged_state(self, client: int) -> dict[str, np.ndarray]: ...

    def snatch(self, client: int, rng: np.random.Generator) -> str | None:
        """Move the object being worked on elsewhere (the 'snatch' perturbation); describe the move,
        or return None when there is nothing to snatch."""

    def config_dict(self) -> dict: ...


class ManipulationEnv(gym.Env):
    """The robot, its sensors and one task. Observations follow consensus_cli.data.keys."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: Task, sim: SimConfig | None = None, render_mode: str | None = "rgb_array"):
        super().__init__()
        self.task = task
        self.sim = sim or SimConfig()
        if render_mode not in (None, "rgb_array"):
            raise ConsensusError(f"render_mode {render_mode!r} is not supported: use 'rgb_array'")
        self.render_mode = render_mode
        self.client = p.connect(p.DIRECT)
        self.max_steps = int(round(task.time_limit_s / self.sim.control_dt_s))
        cam = self.sim.camera
        self.camera_names = tuple(s.name for s in cam.cameras)
        shapes = self.sim.observation_shapes()
        spaces: dict[str, gym.Space] = {n: gym.spaces.Box(0, 255, shapes[n], np.uint8) for n in self.camera_names}
        for n in TACTILE_KEYS:
            spaces[n] = gym.spaces.Box(0.0, 1.0, shapes[n], np.float32)
        spaces["pointcloud"] = gym.spaces.Box(-5.0, 5.0, shapes["pointcloud"], np.float32)
        spaces["robot_state"] = gym.spaces.Box(-10.0, 10.0, shapes["robot_state"], np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        lo = np.array(list(task.workspace_min) + [-1.0] * 6 + [0.0], dtype=np.float32)
        hi = np.array(list(task.workspace_max) + [1.0] * 6 + [1.0], dtype=np.float32)
        self.action_space = gym.spaces.Box(lo, hi, (ACTION_DIM,), np.float32)
        assert (cam.height, cam.width, 3) == IMAGE_SHAPE or True  # other sizes are allowed, 96x128 is the default
        assert (self.sim.tactile.rows, self.sim.tactile.cols) == TACTILE_SHAPE
        # sensor corruption state, set by perturbation wrappers
        self.blacked_out: set[str] = set()
        self.robot: rb.Robot | None = None
        self.layout: Any = None
        self.steps = 0
        self.episode_seed: int | None = None
        self.flags: dict[str, bool] = {}
        self._last_frames = None
        self.phase_s: dict[str, float] | None = None  # set to {} to time step()'s phases (bench.py)

    # --- world ----------------------------------------------------------------------------------
    def _build_world(self, layout: Any, start_tcp: tuple | None) -> None:
        c, s = self.client, self.sim
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=s.time_step_s, numSolverIterations=s.solver_iterations, numSubSteps=0,
            deterministicOverlappingPairs=1, physicsClientId=c,
        )
        table_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.75, 0.65, 0.025], physicsClientId=c)
        table_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.75, 0.65, 0.025], rgbaColor=[0.82, 0.8, 0.76, 1], physicsClientId=c)
        self.table_uid = p.createMultiBody(0, table_col, table_vis, [0.35, 0.0, -0.025], physicsClientId=c)
        p.setCollisionFilterGroupMask(self.table_uid, -1, rb.STATIC_GROUP, rb.STATIC_MASK, physicsClientId=c)
        p.changeDynamics(self.table_uid, -1, lateralFriction=0.8, physicsClientId=c)
        self.task.build(c, layout)
        self.robot = rb.Robot(c, s.robot)
        if not s.robot_table_contact:
            for link in (-1, self.robot.arm_joints[0]):  # the base and the shoulder-pan link
                p.setCollisionFilterPair(self.robot.uid, self.table_uid, link, -1, 0, physicsClientId=c)
        pos, R = self.task.home_pose(layout)
        seed_q = np.array(rb.HOME_SEED_JOINTS)
        if start_tcp is not None:  # (pos, rot6d[, seed joints]): start where a previous execution ended
            pos = np.asarray(start_tcp[0], dtype=np.float64)
            R0 = rb.matrix_from_rot6d(np.asarray(start_tcp[1]))
            R = R if R0 is None else R0
            if len(start_tcp) > 2:
                seed_q = np.asarray(start_tcp[2], dtype=np.float64)
        q = self.robot.reset_to_pose(pos, R, seed_q)
        self.robot._drive_arm(q)
        self.tactile = TactileSensor(self.robot, s.tactile, skip_unloaded=s.skip_unloaded_pads)
        self.cameras = CameraRig(c, s.camera, cache_static=s.cache_static_render)
        for _ in range(s.settle_steps):
            p.stepSimulation(physicsClientId=c)

    # --- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Rebuild the world for `seed`. Options: ``layout`` (a task Layout to use instead of sampling),
        ``start_tcp`` ((pos, rot6d[, seed joints]) to start from instead of home), ``blacked_out``
        (camera names that return black images)."""
        super().reset(seed=seed)
        options = dict(options or {})
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        self.episode_seed = int(seed)
        self.task_rng = np.random.default_rng([self.episode_seed, 0])
        self.sensor_rng = np.random.default_rng([self.episode_seed, 1])
        self.perturb_rng = np.random.default_rng([self.episode_seed, 2])
        self.layout = options.get("layout") or self.task.sample_layout(self.task_rng)
        self._build_world(self.layout, options.get("start_tcp"))
        self.steps = 0
        self.flags = {}
        self.blacked_out = set(options.get("blacked_out", ()))
        obs = self._observe()
        info = self._info()
        return obs, info

    def step(self, action):
        if self.robot is None:
            raise ConsensusError("step() called before reset(): call env.reset(seed=...) first")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ConsensusError(f"action must have {ACTION_DIM} values (pos 3, rot6d 6, gripper 1), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ConsensusError(f"action contains NaN or inf: {a.tolist()}")
        lo, hi = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
        pos = np.clip(a[:3], lo[:3], hi[:3])
        R = rb.matrix_from_rot6d(a[3:9])  # None (keep orientation) when degenerate
        self.robot.control_step(pos, R, float(np.clip(a[9], 0.0, 1.0)), self.sim.physics_steps, self.phase_s)
        self.steps += 1
        obs = self._observe()
        t0 = time.perf_counter() if self.phase_s is not None else 0.0
        info = self._info()
        if self.phase_s is not None:
            self._add_phase("evaluate", t0)
        reward = 1.0 if info["success"] else 0.0
        terminated = bool(info["success"])
        truncated = bool(self.steps >= self.max_steps and not terminated)
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.robot is None:
            raise ConsensusError("render() called before reset(): call env.reset(seed=...) first")
        h, w = self.sim.render_size
        return self.cameras.render(THIRD_PERSON, w, h).rgb

    def close(self):
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    # --- observations ---------------------------------------------------------------------------
    def _add_phase(self, name: str, t0: float) -> float:
        t = time.perf_counter()
        self.phase_s[name] = self.phase_s.get(name, 0.0) + (t - t0)
        return t

    def _observe(self) -> dict[str, np.ndarray]:
        timed = self.phase_s is not None
        t = time.perf_counter() if timed else 0.0
        frames = self.cameras.capture(skip=self.blacked_out)  # a blacked-out camera is black: not rendered
        self._last_frames = frames
        t = self._add_phase("cameras", t) if timed else t
        obs: dict[str, np.ndarray] = {}
        for name, f in frames.items():
            obs[name] = np.zeros_like(f.rgb) if name in self.blacked_out else f.rgb
        obs.update(self.tactile.read())
        t = self._add_phase("tactile", t) if timed else t
        obs["pointcloud"] = self.cameras.pointcloud(frames, self.sensor_rng, exclude=tuple(self.blacked_out))
        t = self._add_phase("pointcloud", t) if timed else t
        obs["robot_state"] = self.robot.state_vector()
        if timed:
            self._add_phase("state", t)
        return obs

    def finger_contacts(self) -> list[set[int]]:
        """Bodies each finger touches now (robot excluded)."""
        out = []
        for link in self.robot.finger_links:
            cps = p.getContactPoints(bodyA=self.robot.uid, linkIndexA=link, physicsClientId=self.client)
            out.append({cp[2] for cp in cps if cp[2] != self.robot.uid})
        return out

    def held_by_both(self, uid: int, contacts: list[set[int]] | None = None) -> bool:
        """Whether both fingers touch body `uid` (pass `contacts` from finger_contacts() to reuse them)."""
        return all(uid in s for s in (contacts if contacts is not None else self.finger_contacts()))

    def _info(self) -> dict[str, Any]:
        flags = self.task.evaluate(self)
        for k, v in flags.items():
            if k in ("success", "in_contact"):
                continue
            self.flags[k] = bool(self.flags.get(k, False) or v)  # sub-task flags: achieved so far
        info: dict[str, Any] = dict(self.flags)
        info["success"] = bool(flags.get("success", False))
        info["in_contact"] = bool(flags.get("in_contact", False))
        info["sim_time_s"] = float(self.steps * self.sim.control_dt_s)
        info["step"] = int(self.steps)
        return info

    def privileged_state(self) -> dict[str, np.ndarray]:
        return self.task.privileged_state(self.client)

    def env_args(self) -> dict:
        """Everything needed to rebuild this env (goes into the dataset's env_args)."""
        return {"task": self.task.name, "sim": self.sim.to_dict(), "task_config": self.task.config_dict()}


class TaskEnv(ManipulationEnv):
    """The env of one task. Keyword arguments override fields of the task's config or of SimConfig;
    ``renderer="egl"`` renders the cameras with the EGL plugin instead of TinyRenderer (CPU)."""

    label: str  # the task's name as users type it, for messages
    task_cls: type
    config_cls: type

    @classmethod
    def default_sim(cls) -> SimConfig:
        """The simulator settings of this task when none are given."""
        return SimConfig()

    @classmethod
    def configs(cls, sim: SimConfig | None = None, config: Any = None, renderer: str | None = None,
                **overrides) -> tuple[Any, SimConfig]:
        """The task and simulator settings an env built with these arguments has, without building it."""
        return split_overrides(cls.label, config or cls.config_cls(), sim or cls.default_sim(), renderer, overrides)

    def __init__(self, render_mode: str | None = "rgb_array", sim: SimConfig | None = None, config: Any = None,
                 renderer: str | None = None, **overrides):
        cfg, sim = self.configs(sim, config, renderer, **overrides)
        super().__init__(self.task_cls(cfg), sim, render_mode)
