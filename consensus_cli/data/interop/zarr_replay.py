"""Diffusion Policy replay buffers -> our dataset.

The layout (Diffusion Policy's ``ReplayBuffer``, which the paper's datasets use): a zarr group, a folder
(``*.zarr``) or a zip (``*.zarr.zip``), with

    data/<key>          (N, ...) every episode's steps concatenated, e.g. data/img (N, 96, 96, 3),
                        data/state (N, 5), data/action (N, 2)
    meta/episode_ends   (E,) int: the end (exclusive) of each episode in the N steps

Source keys are ``data/<key>`` (``<key>`` alone works too). Defaults: ``action`` -> actions, keys already
canonical as they are, ``img`` / ``image`` -> rgb_image, ``<camera>_image`` -> rgb_<camera>. The robot state
has no default: ``--map state=robot_state`` (or ``a+b=robot_state``). A replay buffer has no split: a seeded
one is drawn. Real-robot buffers that keep their camera streams as separate mp4 files are not read here.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from consensus_cli.data.interop import require
from consensus_cli.data.interop.mapping import build_episode, describe, parse_maps, resolve_maps, write_imported
from consensus_cli.data.keys import key_kind
from consensus_cli.errors import ConsensusError


def default_target(key: str) -> str | None:
    name = key.removeprefix("data/")
    if name in ("action", "actions"):
        return "actions"
    if name in ("reward", "rewards"):
        return "rewards"
    if name in ("done", "dones"):
        return "dones"
    if key_kind(name) != "unknown":
        return name
    if name in ("img", "image"):
        return "rgb_image"
    if name.endswith("_image") and len(name) > len("_image"):
        return "rgb_" + name[: -len("_image")]
    return None


def open_replay_buffer(src: Path):
    """The zarr root group of a replay buffer folder or zip, and its store (to close)."""
    zarr = require("zarr", "reading a Diffusion Policy replay buffer")
    if not src.exists():
        raise ConsensusError(f"replay buffer '{src}' does not exist: give the .zarr folder or the .zarr.zip file")
    store = None
    try:
        if src.is_file():
            store = zarr.storage.ZipStore(str(src), mode="r")
            root = zarr.open_group(store=store, mode="r")
        else:
            root = zarr.open_group(str(src), mode="r")
    except Exception as e:  # zarr raises several types for a folder or zip that is not a zarr group
        raise ConsensusError(f"'{src}' is not a readable zarr group ({e.__class__.__name__}: {e}); "
                             "give a Diffusion Policy replay buffer (.zarr folder or .zarr.zip)") from None
    return root, store


def import_zarr(src: str | os.PathLike, out: str | os.PathLike, maps: Sequence[str] | None = None, *,
                task: str | None = None, valid_fraction: float = 0.1, seed: int = 0,
                name: Callable[[str], str] = str) -> dict:
    """Convert a replay buffer; returns a summary (episodes, frames, maps applied, keys left out).
    An error about a map names the specs as ``name("maps")`` does (the CLI: --map)."""
    src = Path(src)
    root, store = open_replay_buffer(src)
    try:
        if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
            raise ConsensusError(f"'{src}' lacks data/ or meta/episode_ends: it is not a Diffusion Policy replay buffer")
        data = root["data"]
        keys = sorted(f"data/{k}" for k in data.array_keys())
        if not keys:
            raise ConsensusError(f"'{src}': data/ holds no arrays")
        ends = np.asarray(root["meta"]["episode_ends"][:], dtype=np.int64).reshape(-1)
        n = {k: int(data[k.removeprefix("data/")].shape[0]) for k in keys}
        total = max(n.values())
        if ends.size == 0 or ends[0] <= 0 or np.any(np.diff(ends) <= 0) or ends[-1] > total:
            raise ConsensusError(f"'{src}': meta/episode_ends must increase from > 0 up to the {total} steps of data/, "
                                 f"got {ends[:8].tolist()}{'...' if ends.size > 8 else ''}")
        normalize = lambda k: k if k in n else f"data/{k}"
        resolved, left_out = resolve_maps(parse_maps(maps, name), keys, default_target, str(src), normalize, name=name)
        needed = sorted({s for m in resolved for s in m.sources})
        short = [k for k in needed if n[k] < ends[-1]]
        if short:
            raise ConsensusError(f"'{src}': {short} have fewer steps than meta/episode_ends says ({ends[-1]})")
        starts = np.concatenate([[0], ends[:-1]])
        episodes = [build_episode({k: np.asarray(data[k.removeprefix("data/")][s:e]) for k in needed}, resolved,
                                  f"'{src}' episode {i}", attrs={"source_episode": i})
                    for i, (s, e) in enumerate(zip(starts.tolist(), ends.tolist()))]
    finally:
        if store is not None:
            store.close()
    stem = src.name.removesuffix(".zip").removesuffix(".zarr")
    task = task or stem
    env_args = {"env_name": task, "consensus_import": {"format": "diffusion-policy-zarr", "source": src.name,
                                                       "map": describe(resolved), "left_out": left_out}}
    write_imported(out, episodes, task=task, env_args=env_args, valid=None, valid_fraction=valid_fraction, seed=seed)
    return {"episodes": len(episodes), "frames": int(ends[-1]), "maps": describe(resolved), "left_out": left_out,
            "task": task, "split": "seeded"}
