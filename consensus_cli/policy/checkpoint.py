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

FORMAT_VERSION = 1
EXPERT_KIND = "consensus-expert"
ROUTER_KIND = "consensus-router"
TRAIN_STATE_KIND = "consensus-train-state"


META_KEY = "consensus"  # one metadata entry: safetensors stores a hash map, whose order varies between saves


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], kind: str, meta: dict) -> None:
    """Write tensors + one JSON metadata entry {kind, format_version, **meta} atomically; same input, same bytes."""
    metadata = {META_KEY: json.dumps({"kind": kind, "format_version": FORMAT_VERSION, **meta}, sort_keys=True)}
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
    found = meta.pop("kind", None)
    if found != kind:
        hint = f"it is a {found}" if found else "it has no consensus metadata"
        raise ConsensusError(f"'{path}' is not a {kind} file ({hint}); pass the right file")
    version = int(meta.pop("format_version", 0))
    if version > FORMAT_VERSION:
        raise ConsensusError(f"'{path}' has format version {version}, newer than this consensus ({FORMAT_VERSION}); upgrade")
    return tensors, meta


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
    return meta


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
