"""Demonstration datasets in the robomimic HDF5 layout.

    data/                     attrs: total, task, env_args (JSON), format_version
      demo_<i>/               attrs: num_samples, episode_attrs (JSON)
        actions   (T, A) float32
        rewards   (T,)   float32
        dones     (T,)   bool
        obs/<key> (T, ...)    images uint8 channel-last, everything else float32
        states/<key> (T, ...) privileged simulator state (analysis only, never a policy input)
    mask/train, mask/valid    demo names
    mask/train_router         optional: training demos held out from the experts, for fitting a router on
                              windows its frozen experts never trained on (collect --router-fraction)
    stats/<key>/{min,max,mean,std}   normalization stats of actions and non-image observations

Reading checks the file once per load, with one vectorised numpy pass per array (never per sample), and
refuses what would train to nonsense with one ConsensusError naming the file, the demo, the key and the fix:
the groups and attributes above with their types (text, JSON objects, integers; a newer format_version),
stats that are finite with one value per dimension, splits that name existing demos, and for every demo
that is read: T >= 1 steps, actions, rewards, dones and observations with T rows, finite numbers, the
shape each kind of key needs (rgb (H, W, 3), tactile (H, W), pointcloud (P, 3), features (D,) or (P, D),
robot_state (D,)) and the same shape in every demo. Images must be uint8 in 0..255: float images are
refused, never converted, since [0, 1] and [0, 255] floats cannot be told apart for sure; the message
says how to convert them. Numbers stored as other numeric types are read as float32 (dones as bool).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import h5py
import numpy as np

from consensus_cli.data.keys import is_image_key, key_kind
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import atomic_path, sha256_file

FORMAT_VERSION = 1
ROBOMIMIC_ENV_TYPE_GYM = 2  # robomimic.envs.env_base.EnvType.GYM_TYPE
ACTIONS = "actions"


@dataclass
class Episode:
    """One demonstration: per-step observations, actions, rewards and done flags."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    states: dict[str, np.ndarray] = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def _demo_index(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


def sorted_demo_names(names: Iterable[str]) -> list[str]:
    """Demo names in numeric order (demo_2 before demo_10), not string order."""
    return sorted((n for n in names if _demo_index(n) >= 0), key=_demo_index)


def image_dtype_problem(x: np.ndarray) -> tuple[str, str]:
    """(what is wrong, what to do) for rgb frames that are not uint8: the conversion depends on their range."""
    if x.dtype.kind not in "biuf":
        return f"images are {x.dtype} values, not uint8 0..255", "store the frames as uint8 arrays"
    finite = x[np.isfinite(x)] if x.dtype.kind == "f" else x
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    how = ("(np.clip(x, 0, 1) * 255).round().astype(np.uint8)" if hi <= 1.0
           else "np.clip(x, 0, 255).round().astype(np.uint8)")
    return (f"images are {x.dtype} (values {lo:g}..{hi:g}), but rgb images must be uint8 0..255",
            f"convert them with {how} and write the dataset again")


def _validate_episodes(episodes: Sequence[Episode]) -> None:
    if len(episodes) == 0:
        raise ConsensusError("no episodes to write: collect at least one successful demonstration")
    ref = episodes[0]
    keys = sorted(ref.obs)
    for i, ep in enumerate(episodes):
        T = len(ep)
        if ep.actions.ndim != 2 or T == 0:
            raise ConsensusError(f"episode {i}: actions must have shape (T, A) with T > 0, got {ep.actions.shape}")
        if ep.actions.shape[1] != ref.actions.shape[1]:
            raise ConsensusError(f"episode {i}: action dim {ep.actions.shape[1]} differs from episode 0's {ref.actions.shape[1]}")
        if not np.all(np.isfinite(ep.actions)):
            raise ConsensusError(f"episode {i}: actions contain NaN or inf")
        if sorted(ep.obs) != keys:
            raise ConsensusError(f"episode {i}: observation keys {sorted(ep.obs)} differ from episode 0's {keys}")
        for k, v in ep.obs.items():
            if is_image_key(k) and v.dtype != np.uint8:
                what, fix = image_dtype_problem(np.asarray(v[:1]))
                raise ConsensusError(f"episode {i}: obs '{k}': {what}; {fix}")
            if v.shape[0] != T or v.shape[1:] != ref.obs[k].shape[1:]:
                raise ConsensusError(f"episode {i}: obs '{k}' has shape {v.shape}, expected ({T}, *{ref.obs[k].shape[1:]})")
            if v.dtype != np.uint8 and not np.all(np.isfinite(v)):
                raise ConsensusError(f"episode {i}: obs '{k}' contains NaN or inf")
        if ep.rewards.shape != (T,) or ep.dones.shape != (T,):
            raise ConsensusError(f"episode {i}: rewards and dones must have shape ({T},)")


def compute_stats(arrays: Iterable[np.ndarray]) -> dict[str, np.ndarray]:
    """min, max, mean, std over every axis but the last (per dimension), in float64 then stored float32."""
    mins, maxs, s, ss, n = None, None, None, None, 0
    for a in arrays:
        x = np.asarray(a, dtype=np.float64).reshape(-1, a.shape[-1])
        mn, mx = x.min(0), x.max(0)
        mins = mn if mins is None else np.minimum(mins, mn)
        maxs = mx if maxs is None else np.maximum(maxs, mx)
        s = x.sum(0) if s is None else s + x.sum(0)
        ss = (x * x).sum(0) if ss is None else ss + (x * x).sum(0)
        n += x.shape[0]
    mean = s / n
    std = np.sqrt(np.maximum(ss / n - mean * mean, 0.0))
    return {k: v.astype(np.float32) for k, v in dict(min=mins, max=maxs, mean=mean, std=std).items()}


# Images are deflated at level 1: deterministic (the same frames give the same bytes; LZF, used before, hashes
# through an uninitialized table, so its output varied from write to write), 40% smaller than LZF on the
# simulator's frames, and as fast to write and read.
IMAGE_COMPRESSION = {"compression": "gzip", "compression_opts": 1}


def write_dataset(
    path: str | os.PathLike,
    episodes: Sequence[Episode],
    *,
    task: str,
    env_args: dict,
    valid_fraction: float = 0.1,
    seed: int = 0,
    router_fraction: float = 0.0,
) -> None:
    """Write episodes as one HDF5 file (atomically), with the train/valid split and normalization stats.

    ``router_fraction`` > 0 also writes mask/train_router: that fraction of the training demos (at least one,
    and at least one left to the experts), drawn with ``seed`` after the validation demos, which expert
    training leaves out and a learned router fits on."""
    _validate_episodes(episodes)
    if not 0.0 <= valid_fraction < 1.0:
        raise ConsensusError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    if not 0.0 <= router_fraction < 1.0:
        raise ConsensusError(f"router_fraction must be in [0, 1), got {router_fraction}")
    names = [f"demo_{i}" for i in range(len(episodes))]
    rng = np.random.default_rng(seed)
    n_valid = int(round(valid_fraction * len(names))) if len(names) > 1 else 0
    n_valid = min(max(n_valid, 1 if valid_fraction > 0 and len(names) > 1 else 0), len(names) - 1)
    order = rng.permutation(len(names))
    valid = set(order[:n_valid].tolist())
    router: set[int] = set()
    if router_fraction > 0:  # drawn from what is left after the validation demos (the same valid split as without)
        rest = order[n_valid:].tolist()
        if len(rest) < 2:
            raise ConsensusError(f"router_fraction {router_fraction} needs at least 2 training demos (one for the "
                                 f"experts, one for the router), got {len(rest)}: collect more episodes")
        n_router = min(max(1, int(round(router_fraction * len(rest)))), len(rest) - 1)
        router = set(rest[-n_router:])
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            data.attrs["total"] = int(sum(len(ep) for ep in episodes))
            data.attrs["task"] = task
            # robomimic reads env_args["type"], its EnvType (1 robosuite, 2 gym, 3 ig_momart): ours is a Gymnasium env
            data.attrs["env_args"] = json.dumps({"type": ROBOMIMIC_ENV_TYPE_GYM, **env_args}, sort_keys=True)
            data.attrs["format_version"] = FORMAT_VERSION
            for name, ep in zip(names, episodes):
                g = data.create_group(name)
                g.attrs["num_samples"] = len(ep)
                g.attrs["episode_attrs"] = json.dumps(ep.attrs, sort_keys=True)
                g.create_dataset(ACTIONS, data=ep.actions.astype(np.float32))
                g.create_dataset("rewards", data=ep.rewards.astype(np.float32))
                g.create_dataset("dones", data=ep.dones.astype(bool))
                for k, v in ep.obs.items():
                    v = v.astype(np.uint8) if is_image_key(k) else v.astype(np.float32)
                    g.create_dataset(f"obs/{k}", data=v, **(IMAGE_COMPRESSION if is_image_key(k) else {}))
                for k, v in ep.states.items():
                    g.create_dataset(f"states/{k}", data=np.asarray(v))
            f.create_dataset("mask/train", data=np.array([n for i, n in enumerate(names) if i not in valid], dtype="S"))
            f.create_dataset("mask/valid", data=np.array([n for i, n in enumerate(names) if i in valid], dtype="S"))
            if router:
                f.create_dataset("mask/train_router", data=np.array([n for i, n in enumerate(names) if i in router],
                                                                     dtype="S"))
            keys = [ACTIONS] + [k for k in sorted(episodes[0].obs) if not is_image_key(k)]
            for k in keys:
                st = compute_stats(ep.actions if k == ACTIONS else ep.obs[k] for ep in episodes)
                for sk, sv in st.items():
                    f.create_dataset(f"stats/{k}/{sk}", data=sv)


_REPAIR = "re-collect it (or re-import it) or repair that field"
_SHAPES = {"rgb": ((3,), "(H, W, 3) channel-last images"), "tactile": ((2,), "(H, W) pressure pads"),
           "pointcloud": ((2,), "(P, 3) points"), "features": ((1, 2), "(D,) vectors or (P, D) sets"),
           "robot_state": ((1,), "(D,) vectors")}


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _numeric(dtype: np.dtype) -> bool:
    return dtype.kind in "biuf"


class DemoDataset:
    """Read access to a dataset file; every layout problem is a ConsensusError naming the file.

    Opening checks the file's groups, attributes, splits and stats; each demo is checked when it is read
    (see the module docstring): once per load, vectorised per array."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise ConsensusError(f"dataset '{self.path}' does not exist: collect one with `consensus collect`, or give an existing dataset's path")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as e:
            raise ConsensusError(f"'{self.path}' is not a readable HDF5 dataset ({e.__class__.__name__}); re-collect it") from None
        try:
            self._open()
        except BaseException:
            self._f.close()
            raise

    # --- what every problem message starts with --------------------------------------------------------
    def _where(self, demo: str | None = None, key: str | None = None) -> str:
        return f"dataset '{self.path}'" + (f", {demo}" if demo else "") + (f", {key}" if key else "")

    def _fail(self, demo: str | None, key: str | None, what: str, fix: str = _REPAIR) -> ConsensusError:
        return ConsensusError(f"{self._where(demo, key)}: {what}; {fix}")

    def _node(self, parent, name: str, kind, demo: str | None, key: str):
        node = parent.get(name) if isinstance(parent, h5py.Group) else None
        if node is None:
            raise self._fail(demo, key, "is missing")
        if not isinstance(node, kind):
            want = "an array" if kind is h5py.Dataset else "a group"
            raise self._fail(demo, key, f"is {'a group' if isinstance(node, h5py.Group) else 'not a group'}, "
                                        f"not {want}")
        return node

    def _read(self, node: h5py.Dataset, demo: str | None, key: str) -> np.ndarray:
        try:
            return np.asarray(node[()])
        except (OSError, ValueError, TypeError) as e:
            raise self._fail(demo, key, f"cannot be read ({e.__class__.__name__}: {e})") from None

    def _text_attr(self, attrs, name: str, default: str | None, demo: str | None, key: str) -> str | None:
        if name not in attrs:
            return default
        v, label = attrs[name], f"{key} attribute '{name}'".strip()
        if isinstance(v, (bytes, np.bytes_)):
            try:
                v = bytes(v).decode("utf-8")
            except UnicodeDecodeError:
                raise self._fail(demo, label, "is not UTF-8 text") from None
        if not isinstance(v, str):
            raise self._fail(demo, label, f"is a {type(v).__name__}, not text")
        return v

    def _json_attr(self, attrs, name: str, demo: str | None, key: str) -> dict:
        text = self._text_attr(attrs, name, "{}", demo, key)
        label = f"{key} attribute '{name}'".strip()
        try:
            obj = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as e:
            raise self._fail(demo, label, f"is not JSON ({getattr(e, 'msg', e)})") from None
        if not isinstance(obj, dict):
            raise self._fail(demo, label, f"holds a JSON {type(obj).__name__}, not an object")
        return obj

    def _int_attr(self, attrs, name: str, demo: str | None, key: str, low: int = 0) -> int | None:
        if name not in attrs:
            return None
        v = attrs[name]
        if isinstance(v, np.ndarray) and v.shape in ((), (1,)):
            v = v.reshape(-1)[0]
        if not _is_int(v) or int(v) < low:
            raise self._fail(demo, f"{key} attribute '{name}'".strip(), f"is {v!r}, not an integer >= {low}")
        return int(v)

    # --- the file's layout ------------------------------------------------------------------------------
    def _open(self) -> None:
        f = self._f
        if not all(isinstance(f.get(g), h5py.Group) for g in ("data", "mask", "stats")):
            raise ConsensusError(f"'{self.path}' lacks the data/, mask/ or stats/ group of a consensus dataset; re-collect it")
        data = f["data"]
        self.demo_names = sorted_demo_names(data.keys())
        self._demo_set = set(self.demo_names)
        if not self.demo_names:
            raise ConsensusError(f"'{self.path}' holds no demo_<i> groups")
        a = data.attrs
        version = self._int_attr(a, "format_version", None, "data/", low=1)
        if version is not None and version > FORMAT_VERSION:
            raise self._fail(None, "data/ attribute 'format_version'",
                             f"is {version}, newer than this consensus reads ({FORMAT_VERSION})",
                             "upgrade consensus to read it")
        self._int_attr(a, "total", None, "data/")
        self.task = self._text_attr(a, "task", "unknown", None, "data/")
        self.env_args = self._json_attr(a, "env_args", None, "data/")
        for name in self.demo_names:
            g = self._node(data, name, h5py.Group, name, None)
            self._int_attr(g.attrs, "num_samples", name, "")
            self._json_attr(g.attrs, "episode_attrs", name, "")
        first_name = self.demo_names[0]
        first = data[first_name]
        actions = self._node(first, ACTIONS, h5py.Dataset, first_name, ACTIONS)
        if actions.ndim != 2 or actions.shape[1] < 1:
            raise self._fail(first_name, ACTIONS, f"has shape {actions.shape}, not (T, A) with A >= 1")
        self.action_dim = int(actions.shape[1])
        obs = self._node(first, "obs", h5py.Group, first_name, "obs")
        self.obs_shapes = {k: tuple(self._node(obs, k, h5py.Dataset, first_name, f"obs/{k}").shape[1:]) for k in obs.keys()}
        self.stats = self._read_stats()

    def _read_stats(self) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        fix = "recompute the stats (write the dataset again) or re-collect it"
        for key in self._f["stats"].keys():
            g = self._node(self._f["stats"], key, h5py.Group, None, f"stats/{key}")
            st = {}
            for sk in ("min", "max", "mean", "std"):
                where = f"stats/{key}/{sk}"
                x = self._read(self._node(g, sk, h5py.Dataset, None, where), None, where)
                if not _numeric(x.dtype) or x.ndim != 1:
                    raise self._fail(None, where, f"is a {x.dtype} array of shape {x.shape}, not a vector of numbers", fix)
                x = x.astype(np.float32)
                if not np.isfinite(x).all():
                    raise self._fail(None, where, "holds NaN or inf", fix)
                st[sk] = x
            dims = {v.shape[0] for v in st.values()}
            want = self.action_dim if key == ACTIONS else (self.obs_shapes[key][-1] if self.obs_shapes.get(key) else None)
            if len(dims) != 1 or (want is not None and dims != {want}):
                raise self._fail(None, f"stats/{key}", f"has {sorted(dims)} values per stat, expected "
                                                       f"{want if want is not None else 'one length'}", fix)
            if (st["min"] > st["max"]).any():
                raise self._fail(None, f"stats/{key}", "has a min above its max", fix)
            out[key] = st
        return out

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def obs_keys(self) -> list[str]:
        return sorted(self.obs_shapes)

    @property
    def has_router_split(self) -> bool:
        return "train_router" in self._f["mask"]

    def training_demos(self, windows: str = "experts") -> list[str]:
        """The training demos for ``windows``: "experts" (mask/train less mask/train_router, when the dataset
        holds one out), "router" (mask/train_router, else all of mask/train), or "all" (mask/train)."""
        train = self.split("train")
        if windows == "all" or not self.has_router_split:
            return train
        held = self.split("train_router")
        outside = sorted(set(held) - set(train))
        if outside:
            raise self._fail(None, "mask/train_router", f"names {outside[0]!r}, which is not a training demo",
                             "the router's demos are a subset of mask/train")
        if windows == "router":
            return held
        if windows != "experts":
            raise ConsensusError(f"unknown training windows {windows!r}: experts, router or all")
        kept = [n for n in train if n not in set(held)]
        if not kept:
            raise self._fail(None, "mask/train_router", "holds every training demo out, leaving none to the experts")
        return kept

    def split(self, name: str) -> list[str]:
        """Demo names of mask/<name> (train, valid or train_router), numerically sorted."""
        node = self._f.get(f"mask/{name}")
        if node is None:
            raise ConsensusError(f"'{self.path}' has no mask/{name} split")
        where = f"mask/{name}"
        if not isinstance(node, h5py.Dataset):
            raise self._fail(None, where, "is a group, not an array of demo names")
        x = self._read(node, None, where)
        if x.dtype.kind not in "SUO" or x.ndim > 1:
            raise self._fail(None, where, f"is a {x.dtype} array of shape {x.shape}, not a list of demo names")
        names = []
        for n in x.reshape(-1):
            if isinstance(n, (bytes, np.bytes_)):
                n = bytes(n).decode("utf-8", "replace")
            if not isinstance(n, str) or n not in self._demo_set:
                raise self._fail(None, where, f"names {n!r}, which is not a demo_<i> group of data/")
            names.append(n)
        return sorted_demo_names(names)

    def episode_attrs(self, name: str) -> dict:
        return self._json_attr(self._f["data"][name].attrs, "episode_attrs", name, "")

    # --- one demo -----------------------------------------------------------------------------------------
    def _numbers(self, node: h5py.Dataset, name: str, key: str, ndims: Sequence[int], T: int | None,
                 shape_desc: str, shape: tuple | None = None) -> np.ndarray:
        """A numeric array of one demo as float32, checked: ndim, T rows, finite."""
        shape, dtype = node.shape if shape is None else shape, node.dtype
        if not _numeric(dtype):
            raise self._fail(name, key, f"holds {dtype} values, not numbers")
        if len(shape) not in ndims:
            raise self._fail(name, key, f"has shape {shape}, not {shape_desc}")
        if T is not None and shape[0] != T:
            raise self._fail(name, key, f"has {shape[0]} steps, but the demo's actions have {T}",
                             "every array of a demo needs one row per step")
        x = self._read(node, name, key).astype(np.float32, copy=False)
        if not np.isfinite(x).all():  # one vectorised pass per array
            bad = ~np.isfinite(x.reshape(x.shape[0], -1))
            steps = np.flatnonzero(bad.any(1))
            raise self._fail(name, key, f"holds {int(bad.sum())} NaN or inf values (first at step {int(steps[0])})",
                             "clean or drop that demo and write the dataset again")
        return x

    def _obs(self, obs: h5py.Group, name: str, key: str, T: int) -> np.ndarray:
        where = f"obs/{key}"
        node = self._node(obs, key, h5py.Dataset, name, where)
        shape, kind, want = node.shape, key_kind(key), self.obs_shapes.get(key)
        if len(shape) >= 1 and want is not None and shape[1:] != want and shape[0] == T:
            raise self._fail(name, where, f"has shape {shape[1:]} per step, but {self.demo_names[0]}'s is {want}",
                             "every demo needs the same sensor shapes")
        ndims, desc = _SHAPES.get(kind, ((max(len(shape), 1) - 1,), "(...)"))
        if len(shape) >= 2 and 0 in shape[1:]:
            raise self._fail(name, where, f"has shape {shape}: no values per step")
        if kind == "rgb":
            if len(shape) == 4 and shape[1] == 3 and shape[-1] != 3:
                raise self._fail(name, where, f"has shape {shape}: channel-first images",
                                 "store them channel-last, (T, H, W, 3): x.transpose(0, 2, 3, 1)")
            if len(shape) != 4 or shape[-1] != 3:
                raise self._fail(name, where, f"has shape {shape}, not (T, H, W, 3) channel-last images")
            if shape[0] != T:
                raise self._fail(name, where, f"has {shape[0]} steps, but the demo's actions have {T}",
                                 "every array of a demo needs one row per step")
            dtype = node.dtype
            if dtype != np.uint8:
                if not _numeric(dtype):
                    raise self._fail(name, where, f"holds {dtype} values, not uint8 images")
                try:
                    frame = np.asarray(node[:1])
                except (OSError, ValueError, TypeError):
                    frame = np.zeros(0)
                raise self._fail(name, where, *image_dtype_problem(frame))
            return self._read(node, name, where)
        if kind == "pointcloud" and len(shape) == 3 and shape[-1] != 3:
            raise self._fail(name, where, f"has shape {shape}, not (T, P, 3) points")
        return self._numbers(node, name, where, tuple(n + 1 for n in ndims), T, f"(T, ...) with {desc} per step",
                             shape)

    def read_episode(self, name: str, obs_keys: Sequence[str] | None = None, with_states: bool = False) -> Episode:
        data = self._f["data"]
        if name not in self._demo_set:
            raise ConsensusError(f"{self._where()} has no demo '{name}' (it has {len(self.demo_names)} demos)")
        g = data[name]
        keys = self.obs_keys if obs_keys is None else list(obs_keys)
        obs_group = self._node(g, "obs", h5py.Group, name, "obs")
        missing = [k for k in keys if k not in obs_group]
        if missing:
            raise ConsensusError(
                f"{self._where(name)} has no observation {missing} (it has {sorted(obs_group.keys())}); "
                "choose a modality the data carries or re-collect with that sensor")
        actions = self._node(g, ACTIONS, h5py.Dataset, name, ACTIONS)
        if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] != self.action_dim:
            what = ("has no steps (T = 0)" if actions.ndim == 2 and actions.shape[0] == 0
                    else f"has shape {actions.shape}, not (T, {self.action_dim}) with T >= 1")
            raise self._fail(name, ACTIONS, what, "drop that demo (or re-collect it) and write the dataset again")
        T = int(actions.shape[0])
        n = self._int_attr(g.attrs, "num_samples", name, "")
        if n is not None and n != T:
            raise self._fail(name, "attribute 'num_samples'", f"is {n}, but the demo has {T} steps")
        act = self._numbers(actions, name, ACTIONS, (2,), T, f"(T, {self.action_dim})")
        rewards = self._numbers(self._node(g, "rewards", h5py.Dataset, name, "rewards"), name, "rewards", (1,), T, "(T,)")
        dones_node = self._node(g, "dones", h5py.Dataset, name, "dones")
        dones = self._numbers(dones_node, name, "dones", (1,), T, "(T,)").astype(bool)
        obs = {k: self._obs(obs_group, name, k, T) for k in keys}
        states = {}
        if with_states and "states" in g:
            sg = self._node(g, "states", h5py.Group, name, "states")
            states = {k: self._read(self._node(sg, k, h5py.Dataset, name, f"states/{k}"), name, f"states/{k}")
                      for k in sg.keys()}
        return Episode(obs=obs, actions=act, rewards=rewards, dones=dones, states=states, attrs=self.episode_attrs(name))

    def read_episodes(self, split: str | None, obs_keys: Sequence[str] | None = None, with_states: bool = False) -> list[Episode]:
        names = self.demo_names if split is None else self.split(split)
        return [self.read_episode(n, obs_keys, with_states) for n in names]

    def sha256(self) -> str:
        return sha256_file(self.path)

    @property
    def collection_seeds(self) -> list[int]:
        """Seeds the demonstrations were collected from, when the collector recorded them."""
        seeds = []
        for n in self.demo_names:
            s = self.episode_attrs(n).get("seed")
            if s is None:
                continue
            if not (_is_int(s) or (isinstance(s, float) and s.is_integer())):
                raise self._fail(n, "attribute 'episode_attrs'", f"records the seed {s!r}, not an integer")
            seeds.append(int(s))
        return sorted(seeds)
