"""Composite frame: third-person view | both side cameras | both tactile images (colormapped)."""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from consensus_cli.fileio import atomic_path


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def tactile_image(t: np.ndarray, scale: int = 5) -> np.ndarray:
    """A (12, 32) pressure image in [0, 1] as an enlarged RGB heat map."""
    u8 = np.clip(np.asarray(t) * 255.0, 0, 255).astype(np.uint8)
    heat = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)[..., ::-1]
    return cv2.resize(heat, (t.shape[1] * scale, t.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def composite_frame(env, obs: dict) -> np.ndarray:
    """RGB uint8 image with every sensor of the current step side by side."""
    third = _label(env.unwrapped.render(), "third person")
    h = third.shape[0]
    cams = []
    for k in env.unwrapped.camera_names:
        c = cv2.resize(obs[k], (h * 2 // 3, h // 2), interpolation=cv2.INTER_NEAREST)
        cams.append(_label(c, k))
    cam_col = np.concatenate(cams, axis=0)
    tact = []
    for k in ("tactile_left", "tactile_right"):
        img = tactile_image(obs[k])
        pad = np.zeros((h // 2, img.shape[1], 3), np.uint8)
        y0 = (h // 2 - img.shape[0]) // 2
        pad[y0:y0 + img.shape[0]] = img
        tact.append(_label(pad, k))
    tact_col = np.concatenate(tact, axis=0)
    cam_col = cam_col[:h]
    tact_col = tact_col[:h]
    return np.concatenate([third, cam_col, tact_col], axis=1)


def render_task_frame(task: str, seed: int, out, steps: int = 0, env_kwargs: dict | None = None,
                      name: Callable[[str], str] = str) -> np.ndarray:
    """Reset `task` at `seed`, run the scripted expert `steps` steps, write the composite PNG atomically. An
    error names a parameter as ``name(key)`` does (the CLI passes its flags' spelling)."""
    from consensus_cli.errors import ConsensusError
    from consensus_cli.sim import make_env, scripted_expert

    if steps < 0:
        raise ConsensusError(f"{name('steps')} must be >= 0, got {steps}")
    env = make_env(task, **(env_kwargs or {}))
    try:
        obs, _ = env.reset(seed=seed)
        expert = scripted_expert(task)
        expert.attach_env(env)
        expert.reset()
        for _ in range(steps):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                break
        frame = composite_frame(env, obs)
    finally:
        env.close()
    with atomic_path(out) as tmp:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ConsensusError(f"could not encode the frame for {out}")
        tmp.write_bytes(buf.tobytes())
    return frame
