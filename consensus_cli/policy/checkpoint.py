"""Safetensors files of the toolkit: expert files (`.st`) and router files, with JSON metadata.

Loading reads tensors and JSON only; nothing is ever unpickled. Every problem with a file is one
ConsensusError that names the file and says what to do.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import atomic_path
from consensus_cli.policy.config import CONFIG_SCHEMA, MAX_SUBPOLICIES, SCHEDULE_SCHEMA
from consensus_cli.schema import SHA256, Anything, Int, List, Map, Nullable, Obj, Str, validate

FORMAT_VERSION = 1
EXPERT_KIND = "consensus-expert"
ROUTER_KIND = "consensus-router"
TRAIN_STATE_KIND = "consensus-train-state"


META_KEY = "consensus"  # one metadata entry: safetensors stores a hash map, whose order varies between saves

# --- the schema of each kind's metadata (docs/file-formats.md) ----------------------------------------
MAX_EXPERTS = 16  # experts in one composition (manifest, router)
MAX_OBS_ELEMENTS = 1 << 22  # elements of one observation per step (a 1024 x 1024 x 3 image is 3.1 M)
MAX_OBS_KEYS = 32
ROUTER_VARIANTS = ("modality", "subpolicy", "timestep")
_KIND_VERSION = {"kind": Anything(), "format_version": Int(1, FORMAT_VERSION)}  # checked first by check_meta

_OBS_KEY = Str(max_len=64, nonempty=True)


def _expert_rules(m: dict):
    cfg = m["config"]
    if m["modality"] != cfg["modality"]:
        return "modality", f"{m['modality']!r} differs from config.modality {cfg['modality']!r}"
    if m["obs_keys"] != cfg["obs_keys"] + ["robot_state"]:
        return "obs_keys", f"must be config.obs_keys + ['robot_state'] = {cfg['obs_keys'] + ['robot_state']}"
    missing = [k for k in m["obs_keys"] if k not in m["obs_shapes"]]
    if missing:
        return f"obs_shapes.{missing[0]}", "is missing: every observation key needs its shape"
    for k, shape in m["obs_shapes"].items():
        n = 1
        for d in shape:
            n *= d
        if n > MAX_OBS_ELEMENTS:
            return f"obs_shapes.{k}", f"{shape} has {n} elements per step, at most {MAX_OBS_ELEMENTS} allowed"
    if m["action_shape"] != [cfg["horizon"], cfg["action_dim"]]:
        return "action_shape", f"must be [config.horizon, config.action_dim] = {[cfg['horizon'], cfg['action_dim']]}"
    return None


# provenance is a free-form record of the training run; the fields the toolkit reads back are typed
PROVENANCE_SCHEMA = Obj({"task": Nullable(Str(max_len=64)), "collection_seeds": List(Int(), max_len=1_000_000)},
                        unknown="allow")

EXPERT_META_SCHEMA = Obj({
    **_KIND_VERSION, "modality": Str(max_len=64, nonempty=True), "obs_keys": List(_OBS_KEY, 1, MAX_OBS_KEYS + 1),
    "config": CONFIG_SCHEMA, "schedule": SCHEDULE_SCHEMA,
    "obs_shapes": Map(List(Int(1, 4096), 1, 4), key=_OBS_KEY, max_len=MAX_OBS_KEYS + 1),
    "action_shape": List(Int(1, 4096), 2, 2), "provenance": PROVENANCE_SCHEMA,
}, required=("modality", "obs_keys", "config", "schedule", "obs_shapes", "action_shape"), unknown="warn",
    checks=(_expert_rules,))


def _router_rules(m: dict):
    rc = m["router_config"]
    if rc["variant"] != m["variant"]:
        return "router_config.variant", f"{rc['variant']!r} differs from variant {m['variant']!r}"
    n = len(m["experts"])
    for name in ("embedding_dims", "num_subpolicies"):
        if len(rc[name]) != n:
            return f"router_config.{name}", f"has {len(rc[name])} entries for {n} experts"
    for i, (e, k) in enumerate(zip(m["experts"], rc["num_subpolicies"])):
        if "num_subpolicies" in e and e["num_subpolicies"] != k:
            return f"experts[{i}].num_subpolicies", f"{e['num_subpolicies']} differs from router_config.num_subpolicies[{i}] = {k}"
    return None


ROUTER_META_SCHEMA = Obj({
    **_KIND_VERSION, "variant": Str(choices=ROUTER_VARIANTS),
    "router_config": Obj({"variant": Str(choices=ROUTER_VARIANTS),
                          "embedding_dims": List(Int(1, 1 << 16), 1, MAX_EXPERTS),
                          "num_subpolicies": List(Int(1, MAX_SUBPOLICIES), 1, MAX_EXPERTS),
                          "hidden": Int(1, 4096), "step_embed_dim": Int(2, 1024)},
                         required=("variant", "embedding_dims", "num_subpolicies", "hidden", "step_embed_dim"),
                         unknown="refuse"),
    "experts": List(Obj({"sha256": SHA256, "modality": Str(max_len=64), "path": Str(max_len=4096),
                         "num_subpolicies": Int(1, MAX_SUBPOLICIES)}, required=("sha256",), unknown="warn"),
                    1, MAX_EXPERTS),
    "provenance": Obj({}, unknown="allow"),
}, required=("variant", "router_config", "experts"), unknown="warn", checks=(_router_rules,))

META_SCHEMAS = {EXPERT_KIND: EXPERT_META_SCHEMA, ROUTER_KIND: ROUTER_META_SCHEMA}
_FIX = {EXPERT_KIND: "re-train it (`consensus train-expert`)",
        ROUTER_KIND: "retrain the router (`consensus compose ... --router learned`)"}


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], kind: str, meta: dict) -> None:
    """Write tensors + one JSON metadata entry {kind, format_version, **meta} atomically; same input, same bytes."""
    full = {"kind": kind, "format_version": FORMAT_VERSION, **meta}
    check_meta(path, json.loads(json.dumps(full)), kind, "file to write")  # never write what a reader refuses
    metadata = {META_KEY: json.dumps(full, sort_keys=True)}
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def load_tensors(path: str | os.PathLike, kind: str, what: str = "file") -> tuple[dict[str, torch.Tensor], dict]:
    """Read a file written by save_tensors; check its kind and version."""
    path = Path(path)
    if not path.is_file():
        raise ConsensusError(f"{what} '{path}' does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw_meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ConsensusError(f"'{path}' is not a readable safetensors {what} (truncated or foreign: {str(e).splitlines()[0][:80]}); "
                             "re-create it") from None
    meta = _parse_meta(raw_meta)
    if meta is None:
        raise ConsensusError(f"'{path}' has corrupt consensus metadata; re-create it")
    meta = check_meta(path, meta, kind, what)
    meta.pop("kind")
    meta.pop("format_version")
    return tensors, meta


def check_meta(path: str | os.PathLike, meta: dict, kind: str, what: str = "file") -> dict:
    """The metadata of a file of ``kind`` checked against the kind's schema (META_SCHEMAS) before any field is
    used: its kind, an integer format version this consensus reads, and every field's type and bound."""
    found = meta.get("kind")
    if found != kind:
        hint = f"it is a {found}" if isinstance(found, str) and found else "it has no consensus metadata"
        raise ConsensusError(f"'{path}' is not a {kind} file ({hint}); pass the right file")
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ConsensusError(f"{what} '{path}': format_version must be an integer >= 1, got {version!r}; re-create it")
    if version > FORMAT_VERSION:
        raise ConsensusError(f"'{path}' has format version {version}, newer than this consensus ({FORMAT_VERSION}); upgrade")
    schema = META_SCHEMAS.get(kind)
    if schema is None:
        return dict(meta)
    return validate(meta, schema, source=f"{what} '{path}'", fix=_FIX.get(kind, "re-create it"))


def read_meta(path: str | os.PathLike, kind: str, what: str = "file") -> dict:
    """The metadata of a file written by save_tensors, from its header alone (no tensor is read)."""
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw_meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ConsensusError(f"'{path}' is not a readable safetensors {what} ({str(e).splitlines()[0][:80]}); "
                             "re-create it") from None
    meta = _parse_meta(raw_meta)
    if meta is None or meta.get("kind") != kind:
        raise ConsensusError(f"'{path}' is not a {kind} file; pass the right file")
    return check_meta(path, meta, kind, what)


def _parse_meta(raw_meta: dict) -> dict | None:
    if META_KEY not in raw_meta:
        return {}
    try:
        meta = json.loads(raw_meta[META_KEY])
    except json.JSONDecodeError:
        return None
    return meta if isinstance(meta, dict) else None


def file_kind(path: str | os.PathLike) -> str | None:
    """The consensus kind of a safetensors file, or None if it is not one."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return (_parse_meta(f.metadata() or {}) or {}).get("kind")
    except Exception:
        return None
