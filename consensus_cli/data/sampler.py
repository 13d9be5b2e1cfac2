"""Windowed sampling of (observation history, action chunk) pairs from demonstrations.

A sample whose current step is t holds obs[t - n_obs + 1 .. t] and actions[t - n_obs + 1 .. t - n_obs + horizon].
At episode edges the first/last frame is repeated. Before the start, n_obs - 1 frames are padded, as in
Diffusion Policy. After the end, the padding is by default horizon - n_obs frames, so that *every* frame is a
current step once. Diffusion Policy pads only n_action_steps - 1 frames, which leaves the last
horizon - n_action_steps - n_obs + 1 frames (7 with 16/8/2) out as current steps. Its human demonstrations
run on after the goal, so it loses little. Simulated demonstrations end the moment the task succeeds, though.
On the occluded marker the lift after the grasp lasts 4-5 steps, so none of its frames would be a current
step. The policy never sees "closed on the marker, now lift" and learns "closed on something, now open"
from the distractor probes. With absolute end-effector actions, a repeated last action means
"hold the final pose", a valid target after the goal. ``pad_after = n_action_steps - 1`` gives the
Diffusion Policy behaviour. Images stay uint8 in memory; batches are gathered by vectorized indexing.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from consensus_cli.data.dataset import Episode
from consensus_cli.errors import ConsensusError


class WindowSampler:
    def __init__(self, episodes: Sequence[Episode], obs_keys: Sequence[str], horizon: int = 16,
                 n_obs_steps: int = 2, n_action_steps: int = 8, pad_after: int | None = None):
        if not episodes:
            raise ConsensusError("no episodes to sample from: the split is empty; use more demonstrations")
        if not 1 <= n_obs_steps <= horizon or not 1 <= n_action_steps <= horizon - n_obs_steps + 1:
            raise ConsensusError(
                f"impossible window: need 1 <= n_obs_steps ({n_obs_steps}) <= horizon ({horizon}) and "
                f"1 <= n_action_steps ({n_action_steps}) <= horizon - n_obs_steps + 1")
        if pad_after is None:
            pad_after = horizon - n_obs_steps
        if not 0 <= pad_after <= horizon - n_obs_steps:
            raise ConsensusError(f"impossible window: pad_after ({pad_after}) must lie in 0 .. horizon - n_obs_steps "
                                 f"({horizon - n_obs_steps})")
        self.obs_keys = list(obs_keys)
        self.horizon, self.n_obs_steps = horizon, n_obs_steps
        lengths = np.array([len(ep) for ep in episodes])
        self.offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.actions = np.concatenate([ep.actions for ep in episodes]).astype(np.float32)
        self.obs = {k: np.concatenate([ep.obs[k] for ep in episodes]) for k in self.obs_keys}
        pad_before = n_obs_steps - 1
        ep_idx, starts = [], []
        for e, T in enumerate(lengths):
            s = np.arange(-pad_before, T - horizon + pad_after + 1)
            if s.size == 0:  # episode shorter than the window: one padded sample
                s = np.array([-pad_before])
            ep_idx.append(np.full(s.shape, e))
            starts.append(s)
        self.sample_episode = np.concatenate(ep_idx)
        self.sample_start = np.concatenate(starts)
        self.lengths = lengths

    def __len__(self) -> int:
        return int(self.sample_start.shape[0])

    def _frame_index(self, idx: np.ndarray, n: int) -> np.ndarray:
        e = self.sample_episode[idx]
        t = self.sample_start[idx][:, None] + np.arange(n)[None, :]
        t = np.clip(t, 0, self.lengths[e][:, None] - 1)  # repeat first/last frame at the edges
        return t + self.offsets[e][:, None]

    def batch(self, idx: np.ndarray) -> dict:
        """{'obs': {key: (B, n_obs, ...)}, 'action': (B, horizon, A)} as numpy arrays (images uint8)."""
        idx = np.asarray(idx)
        act = self.actions[self._frame_index(idx, self.horizon)]
        fo = self._frame_index(idx, self.n_obs_steps)
        return {"obs": {k: v[fo] for k, v in self.obs.items()}, "action": act}

    def iterate(self, batch_size: int, rng: np.random.Generator, shuffle: bool = True):
        """One epoch of batches (the last one may be smaller)."""
        order = rng.permutation(len(self)) if shuffle else np.arange(len(self))
        for i in range(0, len(order), batch_size):
            yield self.batch(order[i:i + batch_size])
