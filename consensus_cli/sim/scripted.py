"""Scripted expert for the occluded-marker task: a fixed probing search that ends when touch says "marker".

The expert uses privileged state only in ways a sensing policy can imitate:

- it knows the container pose (the cameras see the container);
- it probes the container's slots in a fixed cyclic order (0, 1, 2, 0, ...), never going straight to
  the hidden marker: descend with the gripper open, close, feel;
- the "feel" decision is whether both fingers hold the marker, which is exactly what the tactile
  image shows (thin line = marker, full band = distractor, nothing = empty slot; the gripper width
  is the same for marker and distractor). If yes it lifts, otherwise it half-opens while rising just
  enough to clear the objects, moves to the next slot, opens fully and descends.

Per-seed variation (from ``default_rng([seed, 3])``): travel speed, approach height and how long
it squeezes after closing, so demonstrations are not all identical in time.

The squeeze is long on purpose: 4 closing steps, then 7-9 steps closed before the lift-or-open decision.
The fingers touch at the 4th step. A policy that executes 8 actions per chunk must never commit to the
decision in a chunk planned before the touch was sensible. The chunk planned just before the touch
covers steps 3..10 after the close begins, so the decision has to come at step 11 or later. With a
shorter squeeze the demonstrations teach "after closing, open" (most probes hit the distractor or an
empty slot), and the policy drops the marker it has just grasped.

Between probes the fingers stay half open (command 0.45, about 5 cm) and open fully only above the next
slot. The policies see two frames of history and nothing else, so every moment of the search must say by
itself what comes next. With fully open fingers, "at the bottom of slot i (or just above it), fingers
open" happens both before the probe of slot i (close) and after it (leave for slot i + 1); the
only cue was which way the width and height had moved in the last frame. A policy that paused there
closed on the same empty slot again, or went back down into it. The half-open width is a one-bit
memory in robot_state: fully open means "probe here", half open means "this slot is done, go on". The
release also rises while it opens, so no state at the slot bottom follows a failed probe.
"""

from __future__ import annotations


import numpy as np

from consensus_cli.sim import robot as rb

PROBE_TCP_Z = 0.019  # pad centre height when probing: fingertips 1 mm above the container floor
CLEAR_TCP_Z = 0.048  # fingertips clear the 16 mm objects when travelling between slots
RELEASE_CMD = 0.45  # gripper command between probes: fingers about 5 cm apart ("this slot is done")


class CartesianScript:
    """Base of the scripted experts: a policy-like object (``attach_env(env)``, ``reset()``,
    ``act(obs) -> (10,)`` float32) that steers a commanded TCP position at a bounded speed."""

    obs_keys = ["robot_state"]

    def __init__(self, env=None):
        self.env = env
        self.last_info: dict = {}

    def attach_env(self, env) -> None:
        self.env = env.unwrapped

    def _episode_rng(self) -> np.random.Generator:
        """The per-episode generator of the expert's own variation, ``default_rng([seed, 3])``."""
        if self.env is None:
            raise RuntimeError(f"{type(self).__name__} needs the env: call attach_env(env) before reset()")
        seed = self.env.episode_seed if self.env.episode_seed is not None else 0
        return np.random.default_rng([seed, 3])

    def _move_towards(self, goal: np.ndarray, speed: float) -> bool:
        """Step the commanded position towards `goal` by at most `speed`; True once it is there."""
        d = goal - self.cmd_pos
        n = float(np.linalg.norm(d))
        if n <= speed:
            self.cmd_pos = goal.copy()
            return True
        self.cmd_pos = self.cmd_pos + d * (speed / n)
        return False

    def _rise_to(self, z: float, speed: float) -> bool:
        """Move the commanded position straight up (or down) to height z; True once it is there."""
        return self._move_towards(np.array([self.cmd_pos[0], self.cmd_pos[1], z]), speed)

    def _release(self, width: float, open_width: float) -> bool:
        """Open the gripper (counting steps in ``timer``); True after 3 steps once it is wider than open_width."""
        self.gripper = 0.0
        self.timer += 1
        return self.timer >= 3 and width > open_width

    def _reopen(self, width: float, z: float) -> bool:
        """After a grasp that did not hold: open while rising to height z (counting steps in ``timer``);
        True after 4 steps once the fingers are more than 6 cm apart, ready to approach again."""
        self.gripper = 0.0
        self.timer += 1
        self._rise_to(z, 0.5 * self.speed)
        return self.timer >= 4 and width > 0.06

    def _action(self, yaw: float, gripper: float) -> np.ndarray:
        R = rb.top_down_rotation(yaw)
        return np.concatenate([self.cmd_pos, rb.rot6d_from_matrix(R), [gripper]]).astype(np.float32)


class ScriptedExpert(CartesianScript):
    """The occluded marker's scripted expert (see the module docstring)."""

    task = "occluded_marker"

    def reset(self) -> None:
        rng = self._episode_rng()
        env = self.env
        self.speed = float(rng.uniform(0.022, 0.029))  # m per control step (max 0.03)
        self.approach_z = float(env.task.rim_z + rng.uniform(0.05, 0.08))
        self.hold_steps = int(rng.integers(7, 10))  # see the module docstring
        self.phase = "approach"
        self.slot = 0
        self.timer = 0
        self.probes = 0
        self.cmd_pos = env.robot.target_pos.copy()
        self.gripper = 0.0
        self.yaw = self._grip_yaw()

    @property
    def stats(self) -> dict[str, int]:
        """Per-episode counts stored with each demonstration."""
        return {"probes": int(self.probes)}

    def _grip_yaw(self) -> float:
        return float(self.env.layout.container_yaw)

    def _slot_xy(self, slot: int) -> np.ndarray:
        task = self.env.task
        return task.to_world(self.env.layout, (task.slot_centers()[slot], 0.0))

    def _holding_marker(self) -> bool:
        return self.env.held_by_both(self.env.task.marker_uid)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        task = self.env.task
        width = float(obs["robot_state"][9])
        sxy = self._slot_xy(self.slot)
        if self.phase == "approach":
            if self._move_towards(np.array([sxy[0], sxy[1], self.approach_z]), self.speed):
                self.phase = "descend"
        elif self.phase == "descend":
            goal = np.array([sxy[0], sxy[1], PROBE_TCP_Z])
            slow = 0.6 * self.speed if self.cmd_pos[2] < task.rim_z else self.speed
            if self._move_towards(goal, slow):
                self.phase, self.timer = "close", 0
        elif self.phase == "close":
            self.gripper = 1.0
            self.timer += 1
            if self.timer >= 4 + self.hold_steps:
                if self._holding_marker():
                    self.phase = "lift"
                else:
                    self.phase, self.timer = "open", 0
                    self.probes += 1
        elif self.phase == "lift":
            if not self._holding_marker() and self.cmd_pos[2] > PROBE_TCP_Z + 0.01:
                # slipped: feel again where it fell
                self.phase, self.timer = "open", 0
            else:
                self._move_towards(np.array([sxy[0], sxy[1], task.rim_z + 0.12]), 0.8 * self.speed)
        elif self.phase == "open":  # release: half open while rising to the travel height
            self.gripper = RELEASE_CMD
            self.timer += 1
            up = self._rise_to(CLEAR_TCP_Z, 0.4 * self.speed)
            if self.timer >= 3 and width > 0.035 and up:
                self.slot = (self.slot + 1) % task.config.n_slots
                self.phase = "traverse"
        elif self.phase == "traverse":  # half open: nothing to probe until above the next slot
            if self._move_towards(np.array([sxy[0], sxy[1], CLEAR_TCP_Z]), self.speed):
                self.phase, self.timer = "spread", 0
        elif self.phase == "spread":  # open fully above the slot, then probe it
            self.gripper = 0.0
            self.timer += 1
            if width > 0.07:
                self.phase = "descend"
        self.last_info = {"phase": self.phase, "slot": self.slot}
        return self._action(self.yaw, self.gripper)


def run_expert_episode(env, seed: int, record: bool = False, options: dict | None = None) -> dict:
    """Run the task's scripted expert on one seed; with ``record`` keep obs/actions/states for a dataset."""
    from consensus_cli.sim.registry import scripted_expert

    expert = scripted_expert(env.unwrapped.task.name)
    expert.attach_env(env)
    obs, info = env.reset(seed=seed, options=options)
    expert.reset()
    keys = list(obs)
    buf = {k: [] for k in keys} if record else None
    actions, rewards, dones, states = [], [], [], {}
    u = env.unwrapped
    while True:
        a = expert.act(obs)
        if record:
            for k in keys:
                buf[k].append(obs[k])
            for k, v in u.privileged_state().items():
                states.setdefault(k, []).append(v)
        obs, r, term, trunc, info = env.step(a)
        actions.append(a)
        rewards.append(r)
        dones.append(term or trunc)
        if term or trunc:
            break
    out = {"seed": seed, "success": bool(info["success"]), "steps": len(actions), "info": info,
           "completion_time_s": float(info["sim_time_s"]), "expert_stats": dict(expert.stats)}
    if record:
        out["obs"] = {k: np.stack(v) for k, v in buf.items()}
        out["actions"] = np.stack(actions).astype(np.float32)
        out["rewards"] = np.asarray(rewards, dtype=np.float32)
        out["dones"] = np.asarray(dones, dtype=bool)
        out["states"] = {k: np.stack(v) for k, v in states.items()}
    return out
