"""Packing policies to share: one or more manifests and every file they name (experts, router, prior) copied
into one self-contained folder, with the experts' weights optionally stored as float16.

    pack(["runs/x/policies/learned.json", "runs/x/policies/concat.json"], "checkpoints/occluded_marker",
         storage="fp16")

Files named by several manifests are written once (by SHA-256 of the source). A float16 expert keeps its
normalization statistics and every non-parameter buffer in float32 and is upcast to float32 on load, so the
policy runs exactly as the fp32 one with rounded weights; its provenance records `storage` and the SHA-256 of
the file it was packed from. A router is tied to its experts' hashes, so it is re-saved for the packed ones.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch

from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import sha256_file, write_json_atomic
from consensus_cli.policy.checkpoint import EXPERT_KIND, ROUTER_KIND, load_tensors, save_tensors
from consensus_cli.policy.manifest import check_manifest, read_manifest

STORAGES = ("fp32", "fp16")


@dataclass
class PackResult:
    manifests: list[Path] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)  # source sha256 -> packed file

    @property
    def total_bytes(self) -> int:
        return sum(p.stat().st_size for p in [*self.manifests, *self.files.values()])


def pack(manifests: Sequence[str | os.PathLike], out_dir: str | os.PathLike, storage: str = "fp16") -> PackResult:
    """Copy `manifests` and the files they name into `out_dir` (see the module docstring); returns what was written.
    Every manifest is read and checked (hashes included) before anything is written."""
    if storage not in STORAGES:
        raise ConsensusError(f"unknown storage '{storage}': use {' or '.join(STORAGES)}")
    out_dir = Path(out_dir)
    names = [Path(m).name for m in manifests]
    if len(set(names)) != len(names):
        raise ConsensusError("two manifests to pack have the same file name; rename one (the packed folder holds both)")
    docs = []
    params: dict[str, set[str]] = {}  # an expert file's sha256 -> the names of its parameters (not buffers)
    from consensus_cli.policy.composed import load_policy  # every hash and shape checked before writing anything

    for m in manifests:
        policy, doc = load_policy(m), read_manifest(m)
        for e, module in zip(doc["experts"] + ([doc["prior"]] if doc.get("prior") else []),
                             policy.experts + ([policy.prior] if policy.prior is not None else [])):
            params[e["sha256"]] = {n for n, _ in module.named_parameters()}
        docs.append((Path(m), doc))
    result, taken = PackResult(), set(names)
    for src, m in docs:
        base = src.parent
        new = json.loads(json.dumps(m))
        for e, ne in zip(m["experts"], new["experts"]):
            ne["path"], ne["sha256"] = _pack_expert(base / e["path"], e["sha256"], params[e["sha256"]], out_dir,
                                                    storage, result, taken)
        if m.get("prior") is not None:
            pr = m["prior"]
            new["prior"]["path"], new["prior"]["sha256"] = _pack_expert(base / pr["path"], pr["sha256"],
                                                                        params[pr["sha256"]], out_dir, storage,
                                                                        result, taken)
        if m["weights"]["mode"] == "router":
            w = m["weights"]
            new["weights"]["path"], new["weights"]["sha256"] = _pack_router(
                base / w["path"], w["sha256"], [out_dir / ne["path"] for ne in new["experts"]], out_dir, result, taken)
        out = out_dir / src.name
        check_manifest(out, json.loads(json.dumps(new)), fix="report this: a packed manifest should be valid")
        write_json_atomic(out, new)
        result.manifests.append(out)
    return result


def _name(src: Path, taken: set[str]) -> str:
    stem, suffix, i = src.stem, src.suffix, 1
    name = src.name
    while name in taken:
        i += 1
        name = f"{stem}-{i}{suffix}"
    taken.add(name)
    return name


def _pack_expert(src: Path, sha: str, params: set[str], out_dir: Path, storage: str, result: PackResult,
                 taken: set[str]):
    if sha not in result.files:
        tensors, meta = load_tensors(src, EXPERT_KIND, "expert file")
        if storage == "fp16":
            tensors = {k: v.half() if k in params and v.dtype == torch.float32 else v for k, v in tensors.items()}
        meta["provenance"] = {**meta.get("provenance", {}), "storage": storage, "packed_from": sha}
        dst = out_dir / _name(src, taken)
        save_tensors(dst, tensors, EXPERT_KIND, meta)
        result.files[sha] = dst
    dst = result.files[sha]
    return dst.name, sha256_file(dst)


def _pack_router(src: Path, sha: str, experts: Sequence[Path], out_dir: Path, result: PackResult, taken: set[str]):
    key = f"{sha}:" + ",".join(p.name for p in experts)  # one router, re-tied to each set of packed experts
    if key not in result.files:
        tensors, meta = load_tensors(src, ROUTER_KIND, "router file")
        for entry, p in zip(meta["experts"], experts):
            entry["sha256"], entry["path"] = sha256_file(p), p.name
        meta["provenance"] = {**meta.get("provenance", {}), "packed_from": sha}
        dst = out_dir / _name(src, taken)
        save_tensors(dst, tensors, ROUTER_KIND, meta)
        result.files[key] = dst
    dst = result.files[key]
    return dst.name, sha256_file(dst)
