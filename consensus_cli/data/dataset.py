"""Demonstration datasets in the robomimic HDF5 layout.

    data/                     attrs: total, task, env_args (JSON), format_version
      demo_<i>/               attrs: num_samples, episode_attrs (JSON)
        actions   (T, A) float32
        rewards   (T,)   float32
        dones     (T,)   bool
        obs/<key> (T, ...)    images uint8 channel-last, everything else float32
        states/<key> (T, ...) privileged simulator state (analysis only, never a policy input)
    mask/train, mask/valid    demo names
    stats/<key>/{min,max,mean,std}   normalization stats of actions and non-image observations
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

from consensus_cli.data.keys import is_image_key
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


def write_dataset(
    path: str | os.PathLike,
    episodes: Sequence[Episode],
    *,
    task: str,
    env_args: dict,
    valid_fraction: float = 0.1,
    seed: int = 0,
) -> None:
    """Write episodes as one HDF5 file (atomically), with the train/valid split and normalization stats."""
    _validate_episodes(episodes)
    if not 0.0 <= valid_fraction < 1.0:
        raise ConsensusError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    names = [f"demo_{i}" for i in range(len(episodes))]
    rng = np.random.default_rng(seed)
    n_valid = int(round(valid_fraction * len(names))) if len(names) > 1 else 0
    n_valid = min(max(n_valid, 1 if valid_fraction > 0 and len(names) > 1 else 0), len(names) - 1)
    valid = set(rng.permutation(len(names))[:n_valid].tolist())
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
                    g.create_dataset(f"obs/{k}", data=v, compression="lzf" if is_image_key(k) else None)
                for k, v in ep.states.items():
                    g.create_dataset(f"states/{k}", data=np.asarray(v))
            f.create_dataset("mask/train", data=np.array([n for i, n in enumerate(names) if i not in valid], dtype="S"))
            f.create_dataset("mask/valid", data=np.array([n for i, n in enumerate(names) if i in valid], dtype="S"))
            keys = [ACTIONS] + [k for k in sorted(episodes[0].obs) if not is_image_key(k)]
            for k in keys:
                st = compute_stats(ep.actions if k == ACTIONS else ep.obs[k] for ep in episodes)
                for sk, sv in st.items():
                    f.create_dataset(f"stats/{k}/{sk}", data=sv)


class DemoDataset:
    """Read access to a dataset file; every layout problem is a ConsensusError naming the file."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise ConsensusError(f"dataset '{self.path}' does not exist: collect one with `consensus collect` or pass --data")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as e:
            raise ConsensusError(f"'{self.path}' is not a readable HDF5 dataset ({e.__class__.__name__}); re-collect it") from None
        f = self._f
        if "data" not in f or "mask" not in f or "stats" not in f:
            raise ConsensusError(f"'{self.path}' lacks the data/, mask/ or stats/ group of a consensus dataset; re-collect it")
        self.demo_names = sorted_demo_names(f["data"].keys())
        if not self.demo_names:
            raise ConsensusError(f"'{self.path}' holds no demo_<i> groups")
        a = f["data"].attrs
        self.task = str(a.get("task", "unknown"))
        self.env_args = json.loads(a.get("env_args", "{}"))
        first = f["data"][self.demo_names[0]]
        if ACTIONS not in first or "obs" not in first:
            raise ConsensusError(f"'{self.path}': {self.demo_names[0]} lacks actions or obs; the file is not a consensus dataset")
        self.obs_shapes = {k: tuple(first["obs"][k].shape[1:]) for k in first["obs"].keys()}
        self.action_dim = int(first[ACTIONS].shape[1])
        self.stats = {k: {sk: np.asarray(f["stats"][k][sk]) for sk in f["stats"][k]} for k in f["stats"].keys()}

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def obs_keys(self) -> list[str]:
        return sorted(self.obs_shapes)

    def split(self, name: str) -> list[str]:
        """Demo names of mask/<name> (train or valid), numerically sorted."""
        if f"mask/{name}" not in self._f:
            raise ConsensusError(f"'{self.path}' has no mask/{name} split")
        return sorted_demo_names(n.decode() if isinstance(n, bytes) else str(n) for n in self._f[f"mask/{name}"][()])

    def episode_attrs(self, name: str) -> dict:
        return json.loads(self._f["data"][name].attrs.get("episode_attrs", "{}"))

    def read_episode(self, name: str, obs_keys: Sequence[str] | None = None, with_states: bool = False) -> Episode:
        g = self._f["data"][name]
        keys = self.obs_keys if obs_keys is None else list(obs_keys)
        missing = [k for k in keys if k not in g["obs"]]
        if missing:
            raise ConsensusError(
                f"dataset '{self.path}' has no observation {missing} (it has {self.obs_keys}); "
                "choose a modality the data carries or re-collect with that sensor")
        obs = {k: g["obs"][k][()] for k in keys}
        states = {k: g["states"][k][()] for k in g["states"].keys()} if with_states and "states" in g else {}
        return Episode(obs=obs, actions=g[ACTIONS][()], rewards=g["rewards"][()], dones=g["dones"][()],
                       states=states, attrs=self.episode_attrs(name))

    def read_episodes(self, split: str | None, obs_keys: Sequence[str] | None = None, with_states: bool = False) -> list[Episode]:
        names = self.demo_names if split is None else self.split(split)
        return [self.read_episode(n, obs_keys, with_states) for n in names]

    def sha256(self) -> str:
        return sha256_file(self.path)

    @property
    def collection_seeds(self) -> list[int]:
        """Seeds the demonstrations were collected from, when the collector recorded them."""
        seeds = [self.episode_attrs(n).get("seed") for n in self.demo_names]
        return sorted(int(s) for s in seeds if s is not None)
