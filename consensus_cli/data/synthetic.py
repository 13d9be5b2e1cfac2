"""Synthetic demonstrations whose modalities carry different, known information about the action.

Two latent signals z_a(t), z_b(t) in [-1, 1] drift slowly within each episode. Each observation key
reveals one of them (set by `sources`, e.g. {"rgb_left": "a", "tactile_left": "b"}):

- ``rgb_*``       a bright square whose column is proportional to z
- ``tactile_*``   a pressure blob whose column is proportional to z
- ``pointcloud``  a cluster of points whose x coordinate is z
- ``features_*``  a fixed random direction scaled by z, plus noise

Modes
- ``split``:  action[:5] = f(z_a), action[5:] = f(z_b): each modality knows one half of the action.
- ``regime``: every episode has a regime r in {0, 1}, visible in robot_state[0]; the whole action is
  f(z_a) when r = 0 and f(z_b) when r = 1: each modality is informative in one regime only.

The latents and the regime are stored under ``states/`` for analysis.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from consensus_cli.data.dataset import Episode, write_dataset
from consensus_cli.data.keys import ACTION_DIM, IMAGE_SHAPE, ROBOT_STATE_DIM, ROBOT_STATE_KEY, TACTILE_SHAPE, key_kind
from consensus_cli.errors import ConsensusError

MODES = ("split", "regime")
FEATURE_DIM = 16


@dataclass
class SyntheticConfig:
    sources: dict[str, str] = field(default_factory=lambda: {"features_a": "a", "features_b": "b"})
    mode: str = "split"
    n_demos: int = 40
    length: int = 40
    n_points: int = 128
    image_shape: tuple[int, int, int] = IMAGE_SHAPE
    noise: float = 0.02
    drift: float = 0.2  # max amplitude of the latents' slow drift within an episode (0: constant)


def action_map(z: np.ndarray, dims: int) -> np.ndarray:
    """f(z): a smooth, non-linear, dimension-varying function of the latent (T,) -> (T, dims)."""
    j = np.arange(dims)[None, :]
    return 0.6 * np.sin(z[:, None] * (1.0 + 0.3 * j) + 0.5 * j) + 0.2 * z[:, None]


def _latent(rng: np.random.Generator, T: int, drift: float) -> np.ndarray:
    z0 = rng.uniform(-0.7, 0.7)
    amp, w, ph = rng.uniform(0.25, 1.0) * drift, rng.uniform(0.05, 0.2), rng.uniform(0, 2 * np.pi)
    return (z0 + amp * np.sin(w * np.arange(T) + ph)).astype(np.float32)


def _render(key: str, z: np.ndarray, cfg: SyntheticConfig, rng: np.random.Generator, direction: np.ndarray) -> np.ndarray:
    T = z.shape[0]
    kind = key_kind(key)
    if kind == "rgb":
        H, W, _ = cfg.image_shape
        img = np.full((T, H, W, 3), 60, np.uint8)
        cols = np.round((z + 1) / 2 * (W - 17)).astype(int)
        for t in range(T):
            img[t, H // 2 - 8:H // 2 + 8, cols[t]:cols[t] + 16] = (230, 200, 40)
        noise = rng.integers(0, 12, size=img.shape, dtype=np.uint8)
        return img + noise
    if kind == "tactile":
        H, W = TACTILE_SHAPE
        cx = (z + 1) / 2 * (W - 1)
        xs, ys = np.arange(W)[None, None, :], np.arange(H)[None, :, None]
        pad = np.exp(-((xs - cx[:, None, None]) ** 2 / 8.0 + (ys - H / 2) ** 2 / 6.0))
        return np.clip(pad + cfg.noise * rng.standard_normal(pad.shape), 0, 1).astype(np.float32)
    if kind == "pointcloud":
        P = cfg.n_points
        pts = rng.uniform(-1, 1, size=(T, P, 3)).astype(np.float32)
        n = P // 4
        pts[:, :n] = np.stack([z, np.zeros_like(z), np.zeros_like(z)], -1)[:, None, :] + 0.05 * rng.standard_normal((T, n, 3))
        return pts.astype(np.float32)
    if kind == "features":
        return (z[:, None] * direction[None, :] + cfg.noise * rng.standard_normal((T, FEATURE_DIM))).astype(np.float32)
    raise ConsensusError(f"synthetic data cannot render key '{key}': use rgb_*, tactile_*, pointcloud or features_*")


def make_synthetic_episodes(cfg: SyntheticConfig, seed: int = 0) -> list[Episode]:
    if cfg.mode not in MODES:
        raise ConsensusError(f"unknown synthetic mode '{cfg.mode}': choose one of {', '.join(MODES)}")
    bad = {k: s for k, s in cfg.sources.items() if s not in ("a", "b")}
    if bad:
        raise ConsensusError(f"synthetic sources must map keys to 'a' or 'b', got {bad}")
    rng = np.random.default_rng(seed)
    directions = {k: np.random.default_rng([seed, i]).standard_normal(FEATURE_DIM).astype(np.float32)
                  for i, k in enumerate(sorted(cfg.sources))}
    episodes = []
    T = cfg.length
    for i in range(cfg.n_demos):
        z = {"a": _latent(rng, T, cfg.drift), "b": _latent(rng, T, cfg.drift)}
        regime = i % 2
        if cfg.mode == "split":
            half = ACTION_DIM // 2
            actions = np.concatenate([action_map(z["a"], half), action_map(z["b"], ACTION_DIM - half)], 1)
        else:
            actions = action_map(z["a"] if regime == 0 else z["b"], ACTION_DIM)
        state = 0.05 * rng.standard_normal((T, ROBOT_STATE_DIM)).astype(np.float32)
        if cfg.mode == "regime":
            state[:, 0] += -0.5 if regime == 0 else 0.5
        obs = {ROBOT_STATE_KEY: state}
        for key in sorted(cfg.sources):
            obs[key] = _render(key, z[cfg.sources[key]], cfg, rng, directions[key])
        episodes.append(Episode(
            obs=obs, actions=actions.astype(np.float32),
            rewards=np.zeros(T, np.float32), dones=np.arange(T) == T - 1,
            states={"latent_a": z["a"], "latent_b": z["b"], "regime": np.full(T, regime, np.int64)},
            attrs={"seed": seed * 100000 + i, "regime": regime}))
    return episodes


def write_synthetic(path: str | os.PathLike, cfg: SyntheticConfig, seed: int = 0) -> None:
    write_dataset(path, make_synthetic_episodes(cfg, seed), task=f"synthetic-{cfg.mode}",
                  env_args={"synthetic": True, "mode": cfg.mode, "sources": cfg.sources}, seed=seed)
