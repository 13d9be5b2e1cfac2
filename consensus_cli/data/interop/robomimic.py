"""robomimic HDF5 files from elsewhere (``data/demo_<i>/{actions, rewards, dones, obs/<key>}``, ``mask/``)
-> our dataset, with any key names.

Source keys are ``actions``, ``rewards``, ``dones`` and ``obs/<key>`` (``<key>`` alone works too).
Defaults: actions, rewards and dones as they are; ``obs/<key>`` already canonical (``robot_state``,
``rgb_*``, ...) as it is; robomimic's camera keys ``obs/<camera>_image`` -> ``rgb_<camera>``. The robot
state has no default: name it, e.g. ``--map obs/robot0_eef_pos+obs/robot0_gripper_qpos=robot_state``.
The file's ``mask/train`` and ``mask/valid`` are kept; without them a seeded split is drawn. The source's
``env_args`` (robomimic's env_name, type, env_kwargs) are kept, with what the import did under
``consensus_import``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Sequence


from consensus_cli.data.dataset import sorted_demo_names
from consensus_cli.data.interop.mapping import build_episode, describe, parse_maps, resolve_maps, write_imported
from consensus_cli.data.keys import key_kind
from consensus_cli.errors import ConsensusError

TOP_KEYS = ("actions", "rewards", "dones")


def default_target(key: str) -> str | None:
    if key in TOP_KEYS:
        return key
    name = key.removeprefix("obs/")
    if key_kind(name) != "unknown":
        return name
    if name.endswith("_image") and len(name) > len("_image"):
        return "rgb_" + name[: -len("_image")]
    return None


def import_robomimic(src: str | os.PathLike, out: str | os.PathLike, maps: Sequence[str] | None = None, *,
                     task: str | None = None, valid_fraction: float = 0.1, seed: int = 0,
                     name: Callable[[str], str] = str) -> dict:
    """Convert a robomimic HDF5 file; returns a summary (episodes, frames, maps applied, keys left out).
    An error about a map names the specs as ``name("maps")`` does (the CLI: --map)."""
    import h5py

    src = Path(src)
    if not src.is_file():
        raise ConsensusError(f"robomimic file '{src}' does not exist")
    try:
        f = h5py.File(src, "r")
    except OSError as e:
        raise ConsensusError(f"'{src}' is not a readable HDF5 file ({e.__class__.__name__}): give a robomimic .hdf5") from None
    with f:
        if "data" not in f:
            raise ConsensusError(f"'{src}' has no data/ group: it is not a robomimic dataset")
        names = sorted_demo_names(f["data"].keys())
        if not names:
            raise ConsensusError(f"'{src}': data/ holds no demo_<i> groups")
        first = f["data"][names[0]]
        keys = [k for k in TOP_KEYS if k in first] + [f"obs/{k}" for k in (first["obs"].keys() if "obs" in first else [])]
        normalize = lambda k: k if k in keys else (f"obs/{k}" if f"obs/{k}" in keys else k)
        resolved, left_out = resolve_maps(parse_maps(maps, name), keys, default_target, str(src), normalize, name=name)
        needed = sorted({s for m in resolved for s in m.sources})
        episodes = []
        for n in names:
            g = f["data"][n]
            missing = [k for k in needed if k not in g]
            if missing:
                raise ConsensusError(f"'{src}': {n} lacks {missing}, which {names[0]} has: every demo needs the mapped keys")
            episodes.append(build_episode({k: g[k][()] for k in needed}, resolved, f"'{src}' {n}",
                                          attrs={"source_demo": n}))
        valid = None
        if "mask" in f and "valid" in f["mask"]:
            vnames = {v.decode() if isinstance(v, bytes) else str(v) for v in f["mask/valid"][()]}
            valid = [n in vnames for n in names]
        try:
            src_env = json.loads(f["data"].attrs.get("env_args", "{}"))
        except (TypeError, json.JSONDecodeError):
            src_env = {}
    src_env = src_env if isinstance(src_env, dict) else {}
    task = task or str(src_env.get("env_name") or src.stem)
    env_args = {**src_env, "consensus_import": {"format": "robomimic", "source": src.name, "map": describe(resolved),
                                                "left_out": left_out}}
    write_imported(out, episodes, task=task, env_args=env_args, valid=valid, valid_fraction=valid_fraction, seed=seed)
    return {"episodes": len(episodes), "frames": int(sum(len(e) for e in episodes)), "maps": describe(resolved),
            "left_out": left_out, "task": task, "split": "source mask" if valid is not None else "seeded"}
