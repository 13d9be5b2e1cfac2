"""Robustness perturbations and their command-line spec syntax.

Spec syntax: ``NAME[:ARG][@STEP]`` (repeatable on the command line, one perturbation each):

=========================  ======================================================================
``snatch[@N]``             after the first finger contact with the object being worked on (at or
                           after step N, default 0) the task moves it elsewhere: the marker to
                           another, free slot of the container; a puzzle piece to another place
                           in the pick area
``occlude-camera:CAM[@N]`` camera CAM (``rgb_left``/``rgb_right``, or ``left``/``right``) returns a
                           black image from step N on (default 0, i.e. from the reset observation);
                           its depth no longer reaches the point cloud (a card in front of the lens)
``reposition``             objects move between consecutive executions while the robot is not
                           reset: each episode starts where the previous one ended (gripper opened,
                           raised to the task's safe height if it was below it); runs serially
``tactile-noise:SIGMA[@N]`` Gaussian noise N(0, SIGMA^2) on both tactile images, clipped to [0, 1]
``camera-noise:SIGMA[@N]``  Gaussian noise N(0, SIGMA^2) on every RGB image, in units of full
                           intensity (SIGMA=0.1 is 25.5 grey levels), clipped to [0, 255]
``camera-nan:CAM[@N]``     sensor fault: camera CAM's stream goes NaN from step N on (a float32
                           image of NaN where the uint8 image was)
``camera-frozen:CAM[@N]``  sensor fault: camera CAM keeps returning its step-N image
``camera-black:CAM[@N]``   sensor fault: camera CAM's image goes black from step N on (the stream
                           only: unlike occlude-camera, its depth still reaches the point cloud)
``tactile-nan:PAD[@N]``    sensor fault: pad PAD (``tactile_left``/``tactile_right``, or
                           ``left``/``right``) reads NaN from step N on
``tactile-frozen:PAD[@N]`` sensor fault: pad PAD keeps returning its step-N reading
``tactile-dead:PAD[@N]``   sensor fault: pad PAD reads zero from step N on, touched or not
=========================  ======================================================================

The sensor faults act on the observation last (after any noise), so a frozen stream repeats its noisy
frame; the optional health check of the composed policy (``rollout --health-check``,
consensus_cli/policy/health.py) is what detects them.

SIGMA must be a number in (0, 1]. The noise is drawn from the env's ``perturb_rng`` (derived from
the episode seed), so perturbed rollouts stay deterministic.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

import gymnasium as gym
import numpy as np

from consensus_cli.errors import ConsensusError

SENSOR_FAULTS = ("camera-nan", "camera-frozen", "camera-black", "tactile-nan", "tactile-frozen", "tactile-dead")
KINDS = ("snatch", "occlude-camera", "reposition", "tactile-noise", "camera-noise") + SENSOR_FAULTS
CAMERA_ALIASES = {"left": "rgb_left", "right": "rgb_right", "rgb_left": "rgb_left", "rgb_right": "rgb_right"}
PAD_ALIASES = {"left": "tactile_left", "right": "tactile_right", "tactile_left": "tactile_left",
               "tactile_right": "tactile_right"}
_SPEC_RE = re.compile(r"^(?P<name>[a-z_-]+)(?::(?P<arg>[^@]+))?(?:@(?P<step>[^@]+))?$")


@dataclass(frozen=True)
class Perturbation:
    kind: str
    camera: str | None = None
    sigma: float | None = None
    start_step: int = 0
    sensor: str | None = None  # the observation key a sensor fault hits

    def __str__(self) -> str:
        arg = f":{self.camera}" if self.camera else (f":{self.sigma:g}" if self.sigma is not None else "")
        arg = f":{self.sensor}" if self.sensor else arg
        at = f"@{self.start_step}" if self.start_step else ""
        return f"{self.kind}{arg}{at}"


def _help() -> str:
    return ("use snatch[@STEP], occlude-camera:rgb_left|rgb_right[@STEP], reposition, "
            "tactile-noise:SIGMA[@STEP], camera-noise:SIGMA[@STEP] (SIGMA in (0, 1]), or a sensor fault "
            "camera-nan|camera-frozen|camera-black:rgb_left|rgb_right[@STEP], "
            "tactile-nan|tactile-frozen|tactile-dead:left|right[@STEP]")


def parse_perturbation(text: str) -> Perturbation:
    """Parse one spec (see module docstring); raises ConsensusError saying what is wrong."""
    raw = (text or "").strip()
    m = _SPEC_RE.match(raw.lower())
    if not m:
        raise ConsensusError(f"cannot parse perturbation {text!r}: {_help()}")
    name = m.group("name").replace("_", "-")
    arg, step_s = m.group("arg"), m.group("step")
    if name not in KINDS:
        raise ConsensusError(f"unknown perturbation {m.group('name')!r}: {_help()}")
    step = 0
    if step_s is not None:
        if name == "reposition":
            raise ConsensusError("perturbation 'reposition' takes no @STEP: it acts between episodes")
        try:
            step = int(step_s)
        except ValueError:
            raise ConsensusError(f"perturbation {text!r}: step after '@' must be a whole number, got {step_s!r}") from None
        if step < 0:
            raise ConsensusError(f"perturbation {text!r}: step must be >= 0, got {step}")
    if name in ("snatch", "reposition"):
        if arg is not None:
            raise ConsensusError(f"perturbation {name!r} takes no argument, got {arg!r}: {_help()}")
        return Perturbation(name, start_step=step)
    if name == "occlude-camera":
        if arg is None:
            raise ConsensusError("perturbation 'occlude-camera' needs a camera, e.g. occlude-camera:rgb_left@20")
        cam = CAMERA_ALIASES.get(arg.strip())
        if cam is None:
            raise ConsensusError(f"unknown camera {arg!r} in {text!r}: use one of rgb_left, rgb_right")
        return Perturbation(name, camera=cam, start_step=step)
    if name in SENSOR_FAULTS:
        camera = name.startswith("camera-")
        aliases = CAMERA_ALIASES if camera else PAD_ALIASES
        if arg is None:
            raise ConsensusError(f"sensor fault {name!r} needs a {'camera' if camera else 'pad'}, e.g. "
                                 f"{name}:{'rgb_left' if camera else 'left'}@20")
        key = aliases.get(arg.strip())
        if key is None:
            raise ConsensusError(f"unknown {'camera' if camera else 'pad'} {arg!r} in {text!r}: use one of "
                                 f"{', '.join(sorted(set(aliases.values())))}")
        return Perturbation(name, start_step=step, sensor=key)
    if arg is None:
        raise ConsensusError(f"perturbation {name!r} needs a sigma, e.g. {name}:0.05")
    try:
        sigma = float(arg)
    except ValueError:
        raise ConsensusError(f"perturbation {text!r}: sigma must be a number in (0, 1], got {arg!r}") from None
    if not math.isfinite(sigma) or not 0.0 < sigma <= 1.0:
        raise ConsensusError(f"perturbation {text!r}: sigma must be in (0, 1], got {sigma}")
    return Perturbation(name, sigma=sigma, start_step=step)


def parse_perturbations(texts: Sequence[str] | None) -> list[Perturbation]:
    """Parse several specs; a kind may appear once (occlude-camera once per camera)."""
    out: list[Perturbation] = []
    seen: set[tuple] = set()
    for t in texts or ():
        pert = parse_perturbation(t)
        key = (pert.kind, pert.camera) if pert.sensor is None else ("sensor-fault", pert.sensor)
        if key in seen:
            if pert.sensor is not None:
                raise ConsensusError(f"sensor {pert.sensor} has two faults ({pert}); give one fault per sensor")
            raise ConsensusError(f"perturbation {pert.kind}{':' + pert.camera if pert.camera else ''} given twice; give it once")
        seen.add(key)
        out.append(pert)
    return out


class PerturbedEnv(gym.Wrapper):
    """Applies perturbations to a ManipulationEnv. ``info["perturbation_events"]`` lists what happened."""

    def __init__(self, env: gym.Env, perturbations: Sequence[Perturbation]):
        super().__init__(env)
        self.perturbations = list(perturbations)
        self._by_kind = {}
        for pz in self.perturbations:
            self._by_kind.setdefault(pz.kind, []).append(pz)
        self._last_tcp = None
        self.events: list[dict] = []

    @property
    def base(self):
        return self.env.unwrapped

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        if "reposition" in self._by_kind and self._last_tcp is not None:
            options.setdefault("start_tcp", self._last_tcp)
        options.setdefault(
            "blacked_out", [pz.camera for pz in self._by_kind.get("occlude-camera", []) if pz.start_step == 0]
        )
        obs, info = self.env.reset(seed=seed, options=options)
        self.events = []
        self._snatched = False
        self._frozen: dict[str, np.ndarray] = {}
        return self._noisy(obs), self._info(info)

    def step(self, action):
        base = self.base
        next_step = base.steps + 1
        for pz in self._by_kind.get("occlude-camera", []):
            if next_step >= pz.start_step and pz.camera not in base.blacked_out:
                base.blacked_out.add(pz.camera)
                self.events.append({"step": next_step, "event": f"occlude {pz.camera}"})
        obs, reward, terminated, truncated, info = self.env.step(action)
        for pz in self._by_kind.get("snatch", []):
            if not self._snatched and info.get("touched") and base.steps >= pz.start_step and not terminated:
                self._snatch()
                obs = base._observe()
                info = base._info()
        if "reposition" in self._by_kind and (terminated or truncated):
            self._remember_robot()
        return self._noisy(obs), reward, terminated, truncated, self._info(info)

    def _remember_robot(self) -> None:
        base = self.base
        pos, R = base.robot.tcp_pose()
        pos = pos.copy()
        pos[2] = max(pos[2], base.task.safe_z)
        from consensus_cli.sim.robot import rot6d_from_matrix

        self._last_tcp = (pos.tolist(), rot6d_from_matrix(R).tolist(), base.robot.joint_positions().tolist())

    def _snatch(self) -> None:
        base = self.base
        event = base.task.snatch(base.client, base.perturb_rng)
        if event is None:
            return
        self._snatched = True
        self.events.append({"step": base.steps, "event": event})

    def _noisy(self, obs: dict) -> dict:
        base = self.base
        rng = base.perturb_rng
        out = dict(obs)
        for pz in self._by_kind.get("tactile-noise", []):
            if base.steps >= pz.start_step:
                for k in ("tactile_left", "tactile_right"):
                    out[k] = np.clip(out[k] + rng.normal(0.0, pz.sigma, out[k].shape), 0.0, 1.0).astype(np.float32)
        for pz in self._by_kind.get("camera-noise", []):
            if base.steps >= pz.start_step:
                for k in base.camera_names:
                    if k in base.blacked_out:  # a covered camera stays black
                        continue
                    noisy = out[k].astype(np.float64) + rng.normal(0.0, 255.0 * pz.sigma, out[k].shape)
                    out[k] = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return self._sensor_faults(out)

    def _sensor_faults(self, out: dict) -> dict:
        """The sensor faults from their step on (see the module docstring), each started once in the events."""
        step = self.base.steps
        for kind in SENSOR_FAULTS:
            for pz in self._by_kind.get(kind, []):
                if step < pz.start_step or pz.sensor not in out:
                    continue
                k = pz.sensor
                if kind.endswith("-frozen"):
                    out[k] = self._frozen.setdefault(k, out[k].copy()).copy()
                elif kind.endswith("-nan"):
                    out[k] = np.full(out[k].shape, np.nan, np.float32)
                else:  # camera-black, tactile-dead: zeros
                    out[k] = np.zeros_like(out[k])
                if not any(e.get("fault") == str(pz) for e in self.events):
                    self.events.append({"step": step, "event": f"{kind} {k}", "fault": str(pz)})
        return out

    def _info(self, info: dict) -> dict:
        info = dict(info)
        info["perturbation_events"] = list(self.events)
        return info


def apply_perturbations(env: gym.Env, specs: Sequence[str | Perturbation] | None) -> gym.Env:
    """Wrap `env` with the given perturbations (strings are parsed); returns env itself when none."""
    perts = [s if isinstance(s, Perturbation) else None for s in (specs or ())]
    if any(pz is None for pz in perts):
        perts = parse_perturbations([str(s) for s in specs])
    if not perts:
        return env
    cams = set(env.unwrapped.camera_names)
    for pz in perts:
        if pz.camera and pz.camera not in cams:
            raise ConsensusError(f"camera {pz.camera!r} is not in this env (cameras: {sorted(cams)})")
        if pz.kind.startswith("camera-") and pz.sensor and pz.sensor not in cams:
            raise ConsensusError(f"sensor fault {pz}: camera {pz.sensor!r} is not in this env (cameras: {sorted(cams)})")
    return PerturbedEnv(env, perts)
