"""Modality probe: which modality can predict the next gripper command, in which phase of the task.

This is a design check on the demonstrations, run before any policy is trained. A task that is meant to
need touch must not let vision (or the robot state's gripper width) stand in for it. So a small
classifier is trained on each group of observations alone: robot state only, each modality plus robot
state, and everything. It learns to predict the demonstrated gripper command ``lookahead`` steps
ahead, open or closed. The default lookahead is 8, a chunk's executed actions. Balanced accuracy on the
valid split is reported separately for two kinds of window:

- *grasp decisions*: the gripper is closed, the demonstration has not yet acted on what it felt, and
  the lookahead reaches that decision: it either keeps the grasp and moves (e.g. lifts) or opens
  again (see ``offline.closed_runs``);
- *other*: every other window (approach, descent, travel, closing).

On the occluded marker the intended sparsity is tactile decisive at grasp decisions, while RGB and the
state sit near chance there; everything is easy elsewhere. Inputs are deliberately small and fixed:
per-pad 4x4-pooled tactile maps, per-camera 12x16 colour thumbnails, the 16-d robot state, each
standardized with train-split statistics. The classifier is a seeded one-hidden-layer MLP, trained
full-batch with Adam.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from consensus_cli.data.dataset import DemoDataset, Episode
from consensus_cli.data.keys import ACTION_LAYOUT, ROBOT_STATE_KEY, key_kind
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.offline import closed_runs


@dataclass
class ProbeConfig:
    lookahead: int = 8
    hidden: int = 64
    steps: int = 400
    lr: float = 3e-3
    weight_decay: float = 1e-3
    seed: int = 0

    def check(self, name: Callable[[str], str] = str) -> "ProbeConfig":
        """Each size >= 1; an error names the fields as ``name`` does (the CLI: its flags)."""
        if self.lookahead < 1 or self.steps < 1 or self.hidden < 1:
            raise ConsensusError(f"{name('lookahead')}, {name('steps')} and {name('hidden')} must be >= 1, got "
                                 f"{self.lookahead}, {self.steps}, {self.hidden}")
        return self


def _features(ep: Episode, key: str) -> np.ndarray:
    """(T, D) float32 summary of one observation key."""
    x = ep.obs[key]
    kind = key_kind(key)
    if kind == "rgb":
        import cv2

        return np.stack([cv2.resize(f, (16, 12), interpolation=cv2.INTER_AREA) for f in x]).reshape(len(x), -1) / 255.0
    if kind == "tactile":
        T, H, W = x.shape
        return x[:, : H // 4 * 4, : W // 4 * 4].reshape(T, H // 4, 4, W // 4, 4).mean((2, 4)).reshape(T, -1)
    if kind == "pointcloud":  # centroid and spread: a coarse but honest summary
        return np.concatenate([x.mean(1), x.std(1)], axis=1)
    return x.reshape(len(x), -1)


def _labels(ep: Episode, lookahead: int) -> tuple[np.ndarray, np.ndarray]:
    """Gripper command `lookahead` steps ahead (1 = closed) and the grasp-decision mask, per frame."""
    g = ep.actions[:, ACTION_LAYOUT["gripper"][0]]
    T = len(g)
    future = (g[np.minimum(np.arange(T) + lookahead, T - 1)] > 0.5).astype(np.int64)
    decision = np.zeros(T, bool)
    for a, d, _, _ in closed_runs(ep.actions):
        decision[max(a, d - lookahead):d] = True
    return future, decision


def _balanced_accuracy(pred: np.ndarray, y: np.ndarray) -> float | None:
    classes = np.unique(y)
    if len(classes) < 2:
        return None  # one class only: accuracy would say nothing about the input
    return float(np.mean([(pred[y == c] == c).mean() for c in classes]))


def _fit_predict(xtr, ytr, xva, cfg: ProbeConfig) -> np.ndarray:
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    xtr_t = torch.from_numpy(((xtr - mu) / sd).astype(np.float32))
    xva_t = torch.from_numpy(((xva - mu) / sd).astype(np.float32))
    y = torch.from_numpy(ytr)
    g = torch.Generator().manual_seed(cfg.seed)
    D = xtr_t.shape[1]
    w1 = (torch.randn(D, cfg.hidden, generator=g) / D ** 0.5).requires_grad_()
    b1 = torch.zeros(cfg.hidden, requires_grad=True)
    w2 = (torch.randn(cfg.hidden, 2, generator=g) / cfg.hidden ** 0.5).requires_grad_()
    b2 = torch.zeros(2, requires_grad=True)
    params = [w1, b1, w2, b2]
    counts = torch.bincount(y, minlength=2).float().clamp(min=1)
    class_w = counts.sum() / (2 * counts)  # balanced: the rare command counts as much as the common one
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    net = lambda x: torch.relu(x @ w1 + b1) @ w2 + b2
    for _ in range(cfg.steps):
        opt.zero_grad()
        F.cross_entropy(net(xtr_t), y, weight=class_w).backward()
        opt.step()
    with torch.no_grad():
        return net(xva_t).argmax(1).numpy()


def modality_probe(data: str | os.PathLike, cfg: ProbeConfig | None = None) -> dict:
    cfg = (cfg or ProbeConfig()).check()
    with DemoDataset(data) as ds:
        try:
            ok = bool(ds.split("train")) and bool(ds.split("valid"))
        except ConsensusError:
            ok = False
        if not ok:
            raise ConsensusError(f"dataset '{data}' needs both a train and a valid split: collect with --valid-fraction > 0")
        keys = list(ds.obs_keys)
        train, valid = ds.read_episodes("train"), ds.read_episodes("valid")
    groups: dict[str, list[str]] = {"state": [ROBOT_STATE_KEY]}
    by_kind: dict[str, list[str]] = {}
    for k in keys:
        if k != ROBOT_STATE_KEY:
            by_kind.setdefault(key_kind(k), []).append(k)
    for kind, ks in sorted(by_kind.items()):
        groups[f"{kind}+state"] = ks + [ROBOT_STATE_KEY]
    if len(by_kind) > 1:
        groups["all"] = keys

    # each key's features once per split (the rgb thumbnails are the costly part), shared by every group
    feats = {split: {k: np.concatenate([_features(ep, k) for ep in eps]).astype(np.float32) for k in keys}
             for split, eps in (("train", train), ("valid", valid))}

    def stack(split, ks):
        return np.concatenate([feats[split][k] for k in ks], axis=1)

    lab_tr = [_labels(ep, cfg.lookahead) for ep in train]
    lab_va = [_labels(ep, cfg.lookahead) for ep in valid]
    ytr = np.concatenate([y for y, _ in lab_tr])
    yva = np.concatenate([y for y, _ in lab_va])
    dva = np.concatenate([d for _, d in lab_va])
    rows = {}
    for name, ks in groups.items():
        pred = _fit_predict(stack("train", ks), ytr, stack("valid", ks), cfg)
        rows[name] = {"keys": ks, "grasp_decisions": _balanced_accuracy(pred[dva], yva[dva]),
                      "other": _balanced_accuracy(pred[~dva], yva[~dva]), "all": _balanced_accuracy(pred, yva)}
    return {"data": str(data), "config": asdict(cfg), "train_frames": int(len(ytr)), "valid_frames": int(len(yva)),
            "decision_windows": int(dva.sum()), "chance": 0.5, "probes": rows}
