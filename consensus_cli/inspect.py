"""Readable tables of any file the toolkit writes: expert files, router files, manifests, datasets."""

from __future__ import annotations

import json
from pathlib import Path

from rich.console import Group
from rich.table import Table

from consensus_cli.errors import ConsensusError
from consensus_cli.policy.checkpoint import EXPERT_KIND, ROUTER_KIND, TRAIN_STATE_KIND, file_kind, load_tensors


def _table(title: str, rows: list[tuple[str, object]]) -> Table:
    t = Table(title=title, show_header=False, title_justify="left")
    t.add_column("field", style="bold")
    t.add_column("value", overflow="fold")
    for k, v in rows:
        t.add_row(k, v if isinstance(v, str) else json.dumps(v))
    return t


def _fmt(v) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def inspect_expert(path: Path):
    tensors, meta = load_tensors(path, EXPERT_KIND, "expert file")
    n_params = sum(v.numel() for k, v in tensors.items() if not k.startswith("normalizers."))
    cfg, prov = meta.get("config", {}), meta.get("provenance", {})
    rows = [("kind", "expert"), ("modality", meta.get("modality")), ("obs keys", ", ".join(meta.get("obs_keys", []))),
            ("sub-policies K", str(cfg.get("num_subpolicies"))), ("views", cfg.get("views", "")),
            ("fusion", cfg.get("fusion", "")), ("robot state", ", ".join(cfg.get("state_fields") or ["all fields"])),
            ("parameters", f"{n_params:,}"),
            ("action shape", meta.get("action_shape")), ("obs shapes", meta.get("obs_shapes")),
            ("schedule", meta.get("schedule"))]
    net = {k: cfg[k] for k in ("size", "down_dims", "embed_dim", "n_obs_steps", "horizon", "n_action_steps") if k in cfg}
    rows.append(("network", net))
    a_min, a_max = tensors.get("normalizers.actions.min"), tensors.get("normalizers.actions.max")
    if a_min is not None:
        rows.append(("action range", f"min {[round(x, 3) for x in a_min.tolist()]} max {[round(x, 3) for x in a_max.tolist()]}"))
    prov_t = _table("training provenance", [(k, _fmt(v)) for k, v in prov.items() if k not in ("env_args", "collection_seeds")])
    return Group(_table(f"{path}", rows), prov_t)


def inspect_router(path: Path):
    tensors, meta = load_tensors(path, ROUTER_KIND, "router file")
    n_params = sum(v.numel() for v in tensors.values())
    rows = [("kind", "router"), ("variant", meta.get("variant")), ("parameters", f"{n_params:,}")]
    for i, e in enumerate(meta.get("experts", [])):
        rows.append((f"expert {i}", f"{e.get('modality')}  K={e.get('num_subpolicies')}  sha256 {e.get('sha256', '')[:16]}…"))
    rows += [(k, _fmt(v)) for k, v in meta.get("provenance", {}).items()]
    return _table(f"{path}", rows)


def inspect_manifest(path: Path):
    from consensus_cli.policy.manifest import read_manifest

    m = read_manifest(path)
    rows = [("kind", "manifest"), ("weights", m["weights"]), ("sampler", m["sampler"]),
            ("n_action_steps", str(m.get("n_action_steps")))]
    for i, e in enumerate(m["experts"]):
        rows.append((f"expert {i}", f"{e['modality']}  {e['path']}  sha256 {e['sha256'][:16]}…"))
    if isinstance(m.get("prior"), dict):
        pr = m["prior"]
        rows.append(("prior", f"state  {pr.get('path')}  strength {pr.get('strength', 1.0)}  sha256 {str(pr.get('sha256', ''))[:16]}…"))
    if m.get("gate_silent"):
        t = m.get("gate_threshold")
        quiet = f"no own input above {t:g} in magnitude" if t else "all own inputs exactly zero"
        closed = m.get("gate_closed_width")
        keep = f"; tactile kept in while the gripper is closed below {closed:g} m" if closed else ""
        keep += "; a camera expert out while any of its cameras is black" if m.get("gate_dead_camera") else ""
        rows.append(("gate", f"silent experts ({quiet}) left out of the chunk{keep}"))
    if m.get("action_stats"):
        rows.append(("action stats", m["action_stats"]))
    return _table(f"{path}", rows)


def inspect_dataset(path: Path):
    from consensus_cli.data.dataset import DemoDataset

    with DemoDataset(path) as ds:
        lengths = [int(ds._f["data"][n].attrs["num_samples"]) for n in ds.demo_names]
        rows = [("kind", "dataset"), ("task", ds.task), ("demos", str(len(ds.demo_names))),
                ("train / valid", f"{len(ds.split('train'))} / {len(ds.split('valid'))}"),
                ("steps", f"{sum(lengths)} total, {min(lengths)}-{max(lengths)} per demo"),
                ("action dim", str(ds.action_dim))]
        rows += [(f"obs {k}", str(v)) for k, v in ds.obs_shapes.items()]
        rec = ds.env_args.get("recovery_perturbations") if isinstance(ds.env_args, dict) else None
        if rec:
            rows.append(("recovery demos", f"{rec['kept_perturbed']} of {len(ds.demo_names)} ran under "
                                           f"{', '.join(rec['specs'])} (fraction {rec['fraction']:g} of the seeds)"))
        rows.append(("env args", ds.env_args))
        return _table(f"{path}", rows)


def inspect_path(path: str | Path):
    path = Path(path)
    if not path.exists():
        raise ConsensusError(f"'{path}' does not exist")
    if path.suffix == ".json":
        return inspect_manifest(path)
    if path.suffix in (".h5", ".hdf5"):
        return inspect_dataset(path)
    kind = file_kind(path)
    if kind == EXPERT_KIND:
        return inspect_expert(path)
    if kind == ROUTER_KIND:
        return inspect_router(path)
    if kind == TRAIN_STATE_KIND:
        _, meta = load_tensors(path, TRAIN_STATE_KIND, "training state")
        return _table(f"{path}", [("kind", "training state"), ("step", str(meta.get("step"))), ("config", meta.get("config"))])
    load_tensors(path, EXPERT_KIND, "file")  # raises the precise reason: unreadable, or foreign metadata
    raise ConsensusError(f"'{path}' is not an expert file, router file, manifest or dataset of consensus")
