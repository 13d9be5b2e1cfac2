"""``--map SRC=OUR``: which source keys become which of this package's canonical keys at import time.

A spec is ``SRC=OUR`` or ``SRC1+SRC2+...=OUR[:HxW]``:

- ``OUR`` is a canonical key: ``actions``, ``rewards``, ``dones``, ``robot_state``, ``rgb_<camera>``,
  ``tactile_<pad>``, ``features_<name>`` or ``pointcloud`` (consensus_cli/data/keys.py).
- Several sources joined by ``+`` are concatenated along their last axis, in the order given; only
  per-step vectors (or scalars) can be joined, e.g. ``obs/robot0_eef_pos+obs/robot0_gripper_qpos=robot_state``.
  The robot state is whatever the map puts there, of any width.
- ``:HxW`` reshapes each step, e.g. a flat tactile vector ``observation.tactile=tactile_left:12x32``.

Each format proposes defaults (its own names for actions, images, state); a ``--map`` that names a source
key, or writes a target key, replaces the default for it. Source keys that no map names are left out, and the import says which.
Conversions: images become (H, W, 3) uint8 (channel-first, grey or float in [0, 1] or [0, 255] accepted),
tactile pads (H, W) float32 pressure (a video frame's grey level / 255), everything else float32.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from consensus_cli.data.dataset import Episode, write_dataset
from consensus_cli.data.keys import ROBOT_STATE_KEY, key_kind
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import atomic_path

SPECIAL = ("actions", "rewards", "dones")
TARGETS_HELP = ("actions, rewards, dones, robot_state, rgb_<camera>, tactile_<pad>, features_<name> or pointcloud")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class KeyMap:
    sources: tuple[str, ...]
    target: str
    shape: tuple[int, ...] | None = None  # per-step reshape (":HxW")
    explicit: bool = True

    @property
    def spec(self) -> str:
        shape = "" if self.shape is None else ":" + "x".join(map(str, self.shape))
        return "+".join(self.sources) + "=" + self.target + shape


def target_kind(target: str) -> str:
    """actions / rewards / dones, or the observation kind (rgb, tactile, ...); 'unknown' for anything else."""
    return target if target in SPECIAL else key_kind(target)


def check_target(target: str, where: str) -> None:
    kind = target_kind(target)
    if kind == "unknown" or target.endswith("_") or "/" in target or not _NAME.fullmatch(target):
        raise ConsensusError(f"{where}: '{target}' is not a key this package reads: map to {TARGETS_HELP}")


def parse_map(spec: str, name: Callable[[str], str] = str) -> KeyMap:
    """One ``--map`` value (an entry of an importer's ``maps``) -> KeyMap, or a ConsensusError saying what is
    wrong with it; the error names the spec as ``name("maps")`` does (the CLI: --map)."""
    where = f"{name('maps')} '{spec}'"
    if spec.count("=") != 1:
        raise ConsensusError(f"{where}: write SRC=OUR (e.g. obs/agentview_image=rgb_front, or a+b=robot_state "
                             "to join low-dim keys)")
    src, target = (s.strip() for s in spec.split("="))
    shape = None
    if ":" in target:
        target, dims = target.split(":", 1)
        try:
            shape = tuple(int(d) for d in dims.lower().split("x"))
        except ValueError:
            shape = ()
        if not shape or any(d < 1 for d in shape):
            raise ConsensusError(f"{where}: the reshape after ':' must be sizes joined by 'x', e.g. tactile_left:12x32")
    sources = tuple(s.strip() for s in src.split("+"))
    if not src or any(not s for s in sources):
        raise ConsensusError(f"{where}: name the source key(s) before '=' (join several with '+')")
    if len(set(sources)) != len(sources):
        raise ConsensusError(f"{where}: a source key is named twice")
    check_target(target, where)
    return KeyMap(sources, target, shape)


def parse_maps(specs: Sequence[str] | None, name: Callable[[str], str] = str) -> list[KeyMap]:
    maps = [parse_map(s, name) for s in specs or ()]
    seen: dict[str, str] = {}
    for m in maps:
        if m.target in seen:
            raise ConsensusError(f"{name('maps')} '{seen[m.target]}' and {name('maps')} '{m.spec}' both write "
                                 f"'{m.target}': keep one")
        seen[m.target] = m.spec
    return maps


def resolve_maps(explicit: Sequence[KeyMap], available: Sequence[str], default_target: Callable[[str], str | None],
                 source: str, normalize: Callable[[str], str] = lambda k: k,
                 name: Callable[[str], str] = str) -> tuple[list[KeyMap], list[str]]:
    """The maps to apply: the explicit ones, then the format's default for each source key no explicit map
    names, unless an explicit map already writes its target.

    ``normalize`` turns a user's spelling of a source key into the reader's (e.g. 'img' -> 'data/img').
    An error names the maps as ``name("maps")`` does (the importers' parameter; the CLI: --map).
    Returns (maps, source keys left out).
    """
    flag = name("maps")
    avail = set(available)
    maps = []
    for m in explicit:
        srcs = tuple(normalize(s) for s in m.sources)
        missing = [s for s, n in zip(m.sources, srcs) if n not in avail]
        if missing:
            raise ConsensusError(f"{flag} '{m.spec}': '{source}' has no key {', '.join(repr(s) for s in missing)} "
                                 f"(it has: {', '.join(sorted(available))})")
        maps.append(KeyMap(srcs, m.target, m.shape))
    taken = {m.target: m for m in maps}
    named = {s for m in maps for s in m.sources}
    for key in sorted(available):
        t = None if key in named else default_target(key)
        if t is None or t in taken:
            continue
        check_target(t, f"'{source}' key '{key}'")
        maps.append(KeyMap((key,), t, None, explicit=False))
        taken[t] = maps[-1]
    by_target: dict[str, list[str]] = {}
    for m in maps:
        by_target.setdefault(m.target, []).append("+".join(m.sources))
    for t, srcs in by_target.items():
        if len(srcs) > 1:
            raise ConsensusError(f"'{source}': keys {srcs} would all become '{t}': pick one with {flag} SRC={t}")
    for need, example in (("actions", "action"), (ROBOT_STATE_KEY, "observation.state")):
        if need not in taken:
            raise ConsensusError(f"'{source}': no key becomes '{need}', which training needs: pass {flag} SRC={need} "
                                 f"(e.g. {flag} {example}={need}; join low-dim keys with '+'); it has: "
                                 f"{', '.join(sorted(available))}")
    used = {s for m in maps for s in m.sources}
    return maps, sorted(avail - used)


def _as_image(x: np.ndarray, name: str) -> np.ndarray:
    """(T, H, W, 3) uint8 from channel-last or channel-first colour, grey, uint8 or float images."""
    if x.ndim == 4 and x.shape[1] in (1, 3) and x.shape[-1] not in (1, 3):
        x = np.moveaxis(x, 1, -1)
    if x.ndim == 3:
        x = x[..., None]
    if x.ndim != 4 or x.shape[-1] not in (1, 3):
        raise ConsensusError(f"{name}: an rgb key needs (H, W, 3) images per step, got {x.shape[1:]}; "
                             "map image keys only to rgb_<camera>")
    if x.dtype != np.uint8:
        xf = np.asarray(x, dtype=np.float64)
        if not np.all(np.isfinite(xf)) or xf.min(initial=0) < 0 or xf.max(initial=0) > 255:
            raise ConsensusError(f"{name}: image values must lie in [0, 1] or [0, 255], got "
                                 f"[{np.nanmin(xf):.3g}, {np.nanmax(xf):.3g}]")
        x = np.rint(xf * 255.0 if xf.max(initial=0) <= 1.0 else xf).astype(np.uint8)
    if x.shape[-1] == 1:
        x = np.repeat(x, 3, axis=-1)
    return np.ascontiguousarray(x)


def _as_tactile(x: np.ndarray, name: str) -> np.ndarray:
    """(T, H, W) float32 pressure from pads, or from video frames (grey level / 255)."""
    if x.ndim == 4 and x.shape[-1] in (1, 3):
        x = x.astype(np.float32).mean(-1) / (255.0 if x.dtype == np.uint8 else 1.0)
    if x.ndim != 3:
        raise ConsensusError(f"{name}: a tactile key needs (H, W) pads per step, got {x.shape[1:]}: add the pad's "
                             "shape to the map (e.g. =tactile_left:12x32) or map the vector to features_<name>")
    return x.astype(np.float32)


def convert(arrays: list[np.ndarray], m: KeyMap, T: int, where: str) -> np.ndarray:
    """The sources of one map (each (T, ...)) -> the target's array in our conventions."""
    name = f"{where}: '{'+'.join(m.sources)}' -> '{m.target}'"
    for s, a in zip(m.sources, arrays):
        if a.shape[:1] != (T,):
            raise ConsensusError(f"{where}: key '{s}' has {a.shape[0] if a.ndim else 0} steps, the actions {T}: "
                                 "every key of an episode needs one row per step")
    if len(arrays) > 1:
        bad = [s for s, a in zip(m.sources, arrays) if a.ndim > 2]
        if bad:
            raise ConsensusError(f"{name}: only per-step vectors can be joined with '+', {bad} are not")
        x = np.concatenate([a.reshape(T, -1).astype(np.float32) for a in arrays], axis=-1)
    else:
        x = np.asarray(arrays[0])
    if m.shape is not None:
        n = int(np.prod(x.shape[1:]))
        if n != int(np.prod(m.shape)):
            raise ConsensusError(f"{name}: a step has {n} values, which cannot be reshaped to {'x'.join(map(str, m.shape))}")
        x = x.reshape((T,) + m.shape)
    kind = target_kind(m.target)
    if kind == "rgb":
        return _as_image(x, name)
    if kind == "tactile":
        return _as_tactile(x, name)
    if kind == "dones":
        return x.reshape(T, -1)[:, 0].astype(bool) if x.ndim > 1 else x.astype(bool)
    if not np.issubdtype(x.dtype, np.number) and x.dtype != bool:
        raise ConsensusError(f"{name}: values of dtype {x.dtype} are not numbers")
    x = x.astype(np.float32)
    if kind == "rewards":
        if x.ndim > 1 and int(np.prod(x.shape[1:])) != 1:
            raise ConsensusError(f"{name}: rewards need one number per step, got {x.shape[1:]}")
        return x.reshape(T)
    if kind in ("actions", "robot_state") or (kind == "features" and x.ndim == 1):
        x = x.reshape(T, -1) if x.ndim != 2 else x
        if kind != "features" and x.ndim != 2:
            raise ConsensusError(f"{name}: needs a vector per step, got {x.shape[1:]}")
        return x
    if kind == "pointcloud" and (x.ndim != 3 or x.shape[-1] != 3):
        raise ConsensusError(f"{name}: a point cloud needs (P, 3) points per step, got {x.shape[1:]}")
    if kind == "features" and x.ndim not in (2, 3):
        raise ConsensusError(f"{name}: features need (D,) or (P, D) per step, got {x.shape[1:]}")
    return x


def build_episode(source: Mapping[str, np.ndarray], maps: Sequence[KeyMap], where: str,
                  attrs: dict | None = None) -> Episode:
    """One source episode ({source key: (T, ...)}) -> an Episode with canonical keys."""
    act = next(m for m in maps if m.target == "actions")
    first = np.asarray(source[act.sources[0]])
    if first.ndim == 0 or first.shape[0] == 0:
        raise ConsensusError(f"{where}: the episode has no steps")
    T = int(first.shape[0])
    out: dict[str, np.ndarray] = {}
    for m in maps:
        out[m.target] = convert([np.asarray(source[s]) for s in m.sources], m, T, where)
    rewards = out.pop("rewards", np.zeros(T, np.float32))
    dones = out.pop("dones", np.arange(T) == T - 1)
    actions = out.pop("actions")
    for k, v in out.items():
        if v.dtype != np.uint8 and not np.all(np.isfinite(v)):
            raise ConsensusError(f"{where}: '{k}' holds NaN or inf values; clean the source data first")
    return Episode(obs=out, actions=actions, rewards=rewards, dones=dones, attrs=dict(attrs or {}))


def write_imported(out: str | os.PathLike, episodes: Sequence[Episode], *, task: str, env_args: dict,
                   valid: Sequence[bool] | None = None, valid_fraction: float = 0.1, seed: int = 0) -> None:
    """Write imported episodes as our dataset, atomically. ``valid``: the source's own split (one flag per
    episode), kept as it is; None: a seeded split of ``valid_fraction`` as ``consensus collect`` draws it."""
    import h5py

    with atomic_path(out) as tmp:
        write_dataset(tmp, episodes, task=task, env_args=env_args, valid_fraction=valid_fraction, seed=seed)
        if valid is not None:
            names = [f"demo_{i}" for i in range(len(episodes))]
            with h5py.File(tmp, "r+") as f:
                for split, keep in (("train", False), ("valid", True)):
                    del f[f"mask/{split}"]
                    f.create_dataset(f"mask/{split}", data=np.array([n for n, v in zip(names, valid) if bool(v) == keep],
                                                                     dtype="S"))


def describe(maps: Sequence[KeyMap]) -> list[str]:
    """The maps applied, as SRC=OUR specs (recorded in the dataset's env_args)."""
    return [m.spec for m in maps]
