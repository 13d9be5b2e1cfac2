"""Taxel pads on the finger faces, read by ray casting.

Bullet keeps at most four contact points per body pair and reports almost no penetration, so
contact points alone would give a sparse blob. Instead every taxel casts one short ray along the
pad normal, from 1 mm inside the finger to ``ray_length_m`` in front of the face. Robot links live
in their own collision group, which the rays mask out, so a ray only sees objects. A taxel's
proximity is ``1 - d / ray_length_m`` (d = distance of the hit from the face), i.e. 1 for surface
flush with the pad and 0 beyond the ray; multiplying by the pad's measured normal force
(``min(F / full_scale_force_n, 1)``) turns proximity into pressure. Without contact force the pad
reads exactly zero, so an open gripper in free space reads all zeros. The force is therefore read
first and only the pads that carry some cast their rays (``skip_unloaded``, on by default): an
unloaded pad's zeros are exact either way, and most control steps touch nothing. The rays of the
loaded pads go in one ``rayTestBatch``; each ray's result does not depend on the others in the batch.

The pad shape: 12 rows along the finger (row 0 nearest the palm, row 11 nearest the fingertip) by
32 columns across the finger (along the tool y axis), 2 mm pitch, i.e. 24 x 64 mm. A 16 mm cylinder
lying across the pad lights a thin line of 2-4 rows; a 16 mm flat-faced block lights a band of 8.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from consensus_cli.sim import robot as rb


@dataclass(frozen=True)
class TactileConfig:
    rows: int = rb.PAD_ROWS
    cols: int = rb.PAD_COLS
    pitch_m: float = rb.PAD_PITCH
    ray_length_m: float = 0.0015
    full_scale_force_n: float = 15.0


class TactileSensor:
    """Both pads of one robot. :meth:`read` returns ``{"tactile_left": (12,32), "tactile_right": ...}``."""

    def __init__(self, robot: "rb.Robot", config: TactileConfig = TactileConfig(), skip_unloaded: bool = False):
        self.robot = robot
        self.config = config
        self.skip_unloaded = bool(skip_unloaded)
        c = config
        rows = (np.arange(c.rows) - (c.rows - 1) / 2) * c.pitch_m
        cols = (np.arange(c.cols) - (c.cols - 1) / 2) * c.pitch_m
        zz, yy = np.meshgrid(rb.PAD_CENTER_Z + rows, cols, indexing="ij")  # (rows, cols)
        self._local: list[tuple[np.ndarray, np.ndarray]] = []
        self._inside = 0.001
        for sign in (1.0, -1.0):  # left finger sits at +x and faces -x; right mirrors it
            start = np.stack([np.full_like(zz, sign * self._inside), yy, zz], -1).reshape(-1, 3)
            end = np.stack([np.full_like(zz, -sign * c.ray_length_m), yy, zz], -1).reshape(-1, 3)
            self._local.append((start, end))

    def pad_forces(self) -> list[float]:
        """Summed normal force on each finger from non-robot bodies, newtons."""
        out = []
        for link in self.robot.finger_links:
            cps = p.getContactPoints(bodyA=self.robot.uid, linkIndexA=link, physicsClientId=self.robot.client)
            out.append(float(sum(cp[9] for cp in cps if cp[2] != self.robot.uid)))
        return out

    def read(self) -> dict[str, np.ndarray]:
        c = self.config
        forces = self.pad_forces()
        names = ("tactile_left", "tactile_right")
        pads = [k for k in range(2) if forces[k] != 0.0 or not self.skip_unloaded]
        out = {name: np.zeros((c.rows, c.cols), np.float32) for name in names}
        if not pads:
            return out
        froms, tos = [], []
        for k in pads:
            start, end = self._local[k]
            pos, R = self.robot.link_pose(self.robot.finger_links[k])
            froms.append(start @ R.T + pos)
            tos.append(end @ R.T + pos)
        hits = p.rayTestBatch(
            np.concatenate(froms).tolist(), np.concatenate(tos).tolist(), numThreads=1,
            collisionFilterMask=rb.RAY_MASK, physicsClientId=self.robot.client,
        )
        frac = np.array([h[2] if h[0] >= 0 and h[0] != self.robot.uid else 1.0 for h in hits], dtype=np.float64)
        total = self._inside + c.ray_length_m
        dist = frac * total - self._inside  # from the pad face, negative = inside the finger
        prox = np.clip(1.0 - dist / c.ray_length_m, 0.0, 1.0).reshape(len(pads), c.rows, c.cols)
        for i, k in enumerate(pads):
            scale = min(forces[k] / c.full_scale_force_n, 1.0)
            out[names[k]] = (prox[i] * scale).astype(np.float32)
        return out
