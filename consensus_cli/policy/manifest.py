"""Manifests: JSON files that bind expert files (by relative path and SHA-256) with consensus weights
(manual values or a router file) and a sampler. Loading verifies every hash.

    {"kind": "consensus-manifest", "format_version": 1,
     "experts": [{"path": "rgb.st", "sha256": "...", "modality": "rgb"}, ...],
     "weights": {"mode": "manual", "values": [0.5, 0.5]}
              | {"mode": "router", "path": "policy.router.st", "sha256": "...", "variant": "modality"},
     "sampler": {"kind": "ddim", "steps": 16}, "n_action_steps": 8,
     "action_stats": null | {"source": "demos.h5", "min": [...], "max": [...]},
     "prior": absent | {"path": "state.st", "sha256": "...", "strength": 1.0},
     "gate_silent": absent | true, "gate_threshold": absent | number > 0,
     "gate_closed_width": absent | number > 0, "gate_dead_camera": absent | true}

`prior` (an extension, see composed.py) names a state-only expert whose prediction is divided out of
the product of the experts. `gate_silent` (an extension, see composed.py) leaves an expert out of a
chunk while all its own inputs are exactly zero (with `gate_threshold`: no larger in magnitude than it;
with `gate_closed_width`, a tactile expert stays in while the gripper is closed below that width; with
`gate_dead_camera`, a camera expert sits out while any one of its cameras is black).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from consensus_cli.diffusion import SamplerConfig
from consensus_cli.diffusion.samplers import SAMPLERS
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import sha256_file, write_json_atomic
from consensus_cli.policy.checkpoint import MAX_EXPERTS, ROUTER_VARIANTS
from consensus_cli.policy.config import MAX_ACTION_DIM, MAX_DIFFUSION_STEPS, MAX_HORIZON
from consensus_cli.policy.expert_file import ExpertFile, load_expert
from consensus_cli.policy.gate import SilenceGate, gate_options
from consensus_cli.schema import (MAX_PATH_LEN, SHA256, Anything, Bool, Const, Float, Int, List, Nullable, Obj, Str,
                                  Tagged, validate)

MANIFEST_KIND = "consensus-manifest"
FORMAT_VERSION = 1
STATS_TOL = 1e-3  # action stats must agree to this fraction of each dimension's range
SHARED_STATS_MAX_DEVIATION = 0.25  # with --action-stats: refuse experts whose own stats are this far off
MAX_MANIFEST_BYTES = 16 << 20  # a manifest is a few kB; anything this large is not one
FIX = "recompose it with `consensus compose`"

# --- the manifest's schema (docs/file-formats.md): checked on every read, and before every write ----------
_PATH = Str(max_len=MAX_PATH_LEN, nonempty=True, pattern="[^\x00]+", what="a path (no NUL character)")
_FILE = {"path": _PATH, "sha256": SHA256}


def _some_weight(w: dict):
    return None if sum(w["values"]) > 0 else ("values", "are all zero: at least one expert needs a positive weight")


def _stats_rule(s: dict):
    if len(s["min"]) != len(s["max"]):
        return "max", f"has {len(s['max'])} entries, min has {len(s['min'])}"
    low = [i for i, (a, b) in enumerate(zip(s["min"], s["max"])) if a > b]
    return None if not low else (f"min[{low[0]}]", f"{s['min'][low[0]]} is above max[{low[0]}] = {s['max'][low[0]]}")


def _manifest_rules(m: dict):
    w = m["weights"]
    if w["mode"] == "manual" and len(w["values"]) != len(m["experts"]):
        return "weights.values", f"has {len(w['values'])} weights for {len(m['experts'])} experts: give one per expert"
    return None


MANIFEST_SCHEMA = Obj({
    "kind": Const(MANIFEST_KIND), "format_version": Int(1, FORMAT_VERSION),
    "experts": List(Obj({**_FILE, "modality": Str(max_len=64)}, required=("path", "sha256"), unknown="warn"),
                    1, MAX_EXPERTS),
    "weights": Tagged("mode", {
        "manual": Obj({"mode": Anything(), "values": List(Float(0.0), 1, MAX_EXPERTS)}, required=("values",),
                      unknown="warn", checks=(_some_weight,)),
        "router": Obj({"mode": Anything(), **_FILE, "variant": Nullable(Str(choices=ROUTER_VARIANTS))},
                      required=("path", "sha256"), unknown="warn")}),
    "sampler": Obj({"kind": Str(choices=SAMPLERS), "steps": Int(1, MAX_DIFFUSION_STEPS), "eta": Float(0.0, 1.0)},
                   required=("kind", "steps"), unknown="refuse"),
    "n_action_steps": Int(1, MAX_HORIZON),
    "action_stats": Nullable(Obj({"source": Str(max_len=MAX_PATH_LEN), "min": List(Float(), 1, MAX_ACTION_DIM),
                                  "max": List(Float(), 1, MAX_ACTION_DIM)}, required=("min", "max"), unknown="warn",
                                 checks=(_stats_rule,))),
    "prior": Obj({**_FILE, "strength": Float(0.0, 1.0)}, required=("path", "sha256"), unknown="warn"),
    "gate_silent": Bool(), "gate_threshold": Float(0.0), "gate_closed_width": Float(0.0), "gate_dead_camera": Bool(),
}, required=("kind", "format_version", "experts", "weights", "sampler"), unknown="warn", checks=(_manifest_rules,))


def check_manifest(path: str | os.PathLike, m, fix: str = FIX) -> dict:
    """A parsed manifest checked against MANIFEST_SCHEMA before any field is used: its kind, a format version
    this consensus reads, every field's type and bound (at most MAX_EXPERTS experts). Returns it normalized."""
    if not isinstance(m, dict) or m.get("kind") != MANIFEST_KIND:
        raise ConsensusError(f"'{path}' is not a consensus manifest (no kind '{MANIFEST_KIND}')")
    v = m.get("format_version")
    if isinstance(v, int) and not isinstance(v, bool) and v > FORMAT_VERSION:
        raise ConsensusError(f"manifest '{path}' is format {v}, newer than this consensus ({FORMAT_VERSION}); upgrade")
    return validate(m, MANIFEST_SCHEMA, source=f"manifest '{path}'", fix=fix)


def check_n_action_steps(n_action_steps, experts: Sequence[ExpertFile], name: Callable[[str], str] = str) -> None:
    """Actions executed per chunk: 1 .. horizon - n_obs_steps + 1 of the experts (the composed policy's range);
    an error names the option as ``name("n_action_steps")`` does (the CLI: its flag)."""
    ref = experts[0].expert.cfg
    hi = ref.horizon - ref.n_obs_steps + 1
    if isinstance(n_action_steps, bool) or not isinstance(n_action_steps, int) or not 1 <= n_action_steps <= hi:
        raise ConsensusError(f"{name('n_action_steps')} {n_action_steps!r} is out of range: the experts (horizon {ref.horizon}, "
                             f"n_obs_steps {ref.n_obs_steps}) execute 1 to {hi} actions per chunk")


def check_compose_options(n_experts: int, sampler: SamplerConfig | None = None, name: Callable[[str], str] = str) -> None:
    """What compose can refuse before it reads a file: the number of experts and the sampler's bounds (errors
    spell an option as ``name`` does: the CLI passes its flags)."""
    if n_experts > MAX_EXPERTS:
        raise ConsensusError(f"{n_experts} experts given: a composition holds at most {MAX_EXPERTS}")
    if sampler is not None and not 1 <= sampler.steps <= MAX_DIFFUSION_STEPS:
        raise ConsensusError(f"{name('sampler_steps')} {sampler.steps} is out of range: give 1 to {MAX_DIFFUSION_STEPS}")


def _rel(path: Path, base: Path) -> str:
    return os.path.relpath(Path(path).resolve(), base.resolve())


def check_compatible(experts: Sequence[ExpertFile], action_stats: dict | None = None,
                     name: Callable[[str], str] = str) -> list[str]:
    """Refuse experts that cannot share one denoising chain; returns notes for the user."""
    ref = experts[0]
    notes = []
    for ef in experts[1:]:
        for field, a, b in [
            ("noise schedule", ref.expert.schedule.to_dict(), ef.expert.schedule.to_dict()),
            ("action dim", ref.expert.cfg.action_dim, ef.expert.cfg.action_dim),
            ("horizon", ref.expert.cfg.horizon, ef.expert.cfg.horizon),
            ("n_obs_steps", ref.expert.cfg.n_obs_steps, ef.expert.cfg.n_obs_steps),
        ]:
            if a != b:
                raise ConsensusError(f"cannot compose: {field} differs between '{ref.path}' ({a}) and '{ef.path}' ({b}); "
                                     "retrain one so they match")
    if action_stats is None:
        rmin, rmax = (ref.expert.normalizers["actions"].min, ref.expert.normalizers["actions"].max)
        scale = (rmax - rmin).clamp_min(1e-6)
        for ef in experts[1:]:
            n = ef.expert.normalizers["actions"]
            dev = float(torch.max(torch.maximum((n.min - rmin).abs(), (n.max - rmax).abs()) / scale))
            if dev > STATS_TOL:
                raise ConsensusError(
                    f"cannot compose: action normalization differs between '{ref.path}' and '{ef.path}' "
                    f"(up to {dev:.1%} of the range); give {name('action_stats')} (a dataset) to share one, or train both on the same data")
    else:
        smin, smax = torch.as_tensor(action_stats["min"]), torch.as_tensor(action_stats["max"])
        scale = (smax - smin).clamp_min(1e-6)
        for ef in experts:
            n = ef.expert.normalizers["actions"]
            if n.min.shape != smin.shape:
                raise ConsensusError(f"{name('action_stats')} has {smin.numel()} action dims, '{ef.path}' has {n.min.numel()}")
            dev = float(torch.max(torch.maximum((n.min - smin).abs(), (n.max - smax).abs()) / scale))
            if dev > SHARED_STATS_MAX_DEVIATION:
                raise ConsensusError(f"'{ef.path}' was trained with action stats {dev:.0%} of the range away from {name('action_stats')}; "
                                     "retrain it with `consensus train-expert --action-stats` on the shared file")
            if dev > STATS_TOL:
                notes.append(f"{ef.path.name}: own action stats differ from the shared ones by up to {dev:.1%} of the range")
    return notes


def normalize_weights(values: Sequence[float], n: int) -> tuple[list[float], bool]:
    """Validate manual weights (one per expert, >= 0, not all zero) and scale them to sum to one."""
    if len(values) != n:
        raise ConsensusError(f"{len(values)} weights for {n} experts: give one weight per expert (or 'equal')")
    w = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ConsensusError(f"weights must be finite and non-negative, got {list(values)}")
    if w.sum() <= 0:
        raise ConsensusError("weights are all zero: at least one expert needs a positive weight")
    changed = abs(w.sum() - 1.0) > 1e-9
    return (w / w.sum()).tolist(), changed


def parse_weights(text: str, n: int, name: Callable[[str], str] = str) -> list[float]:
    if text.strip().lower() == "equal":
        return [1.0 / n] * n
    try:
        return [float(t) for t in text.split(",")]
    except ValueError:
        raise ConsensusError(f"{name('weights')} '{text}' is not a comma-separated list of numbers (e.g. 0.5,0.5) or 'equal'") from None


def write_manifest(path: str | os.PathLike, experts: Sequence[ExpertFile], *, weights: Sequence[float] | None = None,
                   router_path: str | os.PathLike | None = None, router_variant: str | None = None,
                   sampler: SamplerConfig = SamplerConfig("ddim", 16), n_action_steps: int = 8,
                   action_stats: dict | None = None, prior: ExpertFile | None = None,
                   prior_strength: float = 1.0, gate: SilenceGate | None = None) -> dict:
    if gate is not None:
        gate.check_experts([ef.expert for ef in experts])
    path = Path(path)
    base = path.parent if str(path.parent) else Path(".")
    if (weights is None) == (router_path is None):
        raise ConsensusError("a manifest needs manual weights or a router file")
    if router_path is not None:
        w = {"mode": "router", "path": _rel(Path(router_path), base), "sha256": sha256_file(router_path),
             "variant": router_variant}
    else:
        w = {"mode": "manual", "values": [round(float(x), 8) for x in weights]}
    manifest = {
        "kind": MANIFEST_KIND, "format_version": FORMAT_VERSION,
        "experts": [{"path": _rel(ef.path, base), "sha256": ef.sha256, "modality": ef.modality} for ef in experts],
        "weights": w, "sampler": sampler.to_dict(), "n_action_steps": int(n_action_steps),
        "action_stats": action_stats,
    }
    if prior is not None:
        manifest["prior"] = {"path": _rel(prior.path, base), "sha256": prior.sha256, "strength": float(prior_strength)}
    manifest.update(gate_options(gate))
    check_n_action_steps(manifest["n_action_steps"], experts)
    check_manifest(path, json.loads(json.dumps(manifest)), fix="fix the composition's options")  # never write what read_manifest refuses
    write_json_atomic(path, manifest)
    return manifest


def read_manifest(path: str | os.PathLike) -> dict:
    """A manifest file, checked against MANIFEST_SCHEMA before any of its fields is used."""
    path = Path(path)
    if not path.is_file():
        raise ConsensusError(f"manifest '{path}' does not exist: make one with `consensus compose`")
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise ConsensusError(f"'{path}' is {path.stat().st_size} bytes, too large for a manifest "
                             f"(at most {MAX_MANIFEST_BYTES}); {FIX}")
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError, OSError):
        raise ConsensusError(f"'{path}' is not valid JSON; recreate it with `consensus compose`") from None
    return check_manifest(path, m)


def load_manifest_experts(path: str | os.PathLike, m: dict, device: str = "cpu") -> list[ExpertFile]:
    return [_load_listed_expert(path, e, f"expert {i}", device) for i, e in enumerate(m["experts"])]


def load_manifest_prior(path: str | os.PathLike, m: dict, device: str = "cpu") -> tuple[ExpertFile | None, float]:
    """The manifest's prior expert and its strength, or (None, 0.0) when it names none."""
    pr = m.get("prior")
    if pr is None:
        return None, 0.0
    if not isinstance(pr, dict) or "path" not in pr or "sha256" not in pr:
        raise ConsensusError(f"manifest '{path}': 'prior' needs a path and a sha256; recompose with `consensus compose --prior`")
    return _load_listed_expert(path, pr, "prior", device), float(pr.get("strength", 1.0))


def _is_file(p: Path) -> bool:
    try:
        return p.is_file()
    except (OSError, ValueError):  # a name too long for the file system
        return False


def _load_listed_expert(path: str | os.PathLike, e: dict, what: str, device: str) -> ExpertFile:
    p = Path(path).parent / e["path"]
    if not _is_file(p):
        raise ConsensusError(f"manifest '{path}': {what} '{e['path']}' not found (looked at {p}); "
                             "keep expert files beside the manifest or recompose")
    ef = load_expert(p, device)
    if ef.sha256 != e["sha256"]:
        raise ConsensusError(f"manifest '{path}': {what} '{e['path']}' changed since composing (sha256 "
                             f"{ef.sha256[:12]}… != {e['sha256'][:12]}…); recompose with `consensus compose`")
    return ef


def apply_action_stats(experts: Sequence[ExpertFile], stats: dict) -> None:
    """Make every expert read and write actions in one shared normalization."""
    for ef in experts:
        n = ef.expert.normalizers["actions"]
        n.min.copy_(torch.as_tensor(stats["min"], dtype=torch.float32))
        n.max.copy_(torch.as_tensor(stats["max"], dtype=torch.float32))


def read_gate(path: str | os.PathLike, m: dict) -> "SilenceGate | None":
    """The manifest's silence gate (None without "gate_silent"), its fields checked by the gate itself."""
    try:
        return SilenceGate.from_options(m.get("gate_silent", False), m.get("gate_threshold", 0.0),
                                        m.get("gate_closed_width", 0.0), m.get("gate_dead_camera", False))
    except ConsensusError as e:
        raise ConsensusError(f"manifest '{path}': {e}; {FIX}") from None


def read_sampler(path: str | os.PathLike, m: dict) -> SamplerConfig:
    try:
        return SamplerConfig(**m["sampler"])
    except (TypeError, ValueError) as e:
        raise ConsensusError(f"manifest '{path}': bad sampler {m['sampler']} ({e})") from None


def load_manifest_router(path: str | os.PathLike, m: dict, experts: Sequence[ExpertFile], device: str = "cpu"):
    """The router file a manifest names (checked against its hash and its experts), or None for manual weights."""
    from consensus_cli.policy.router import load_router

    w = m["weights"]
    if w.get("mode") == "manual":
        return None
    if w.get("mode") != "router":
        raise ConsensusError(f"manifest '{path}': unknown weights mode '{w.get('mode')}' (manual or router)")
    rp = Path(path).parent / w["path"]
    if not _is_file(rp):
        raise ConsensusError(f"manifest '{path}': router file '{w['path']}' not found")
    if sha256_file(rp) != w["sha256"]:
        raise ConsensusError(f"manifest '{path}': router '{w['path']}' changed since composing; recompose")
    router, _ = load_router(rp, experts, device)
    return router
