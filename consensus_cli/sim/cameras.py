"""Two side-view RGB-D cameras and the depth -> point-cloud conversion.

The cameras stand on either side of the workspace (at +y and -y), about 22 degrees above the table
plane, looking across it: at that elevation the container's walls hide its floor from both
views, which is what makes the marker invisible once it is inside. Images are rendered with
pybullet's CPU TinyRenderer by default (two 96x128 views cost ~8 ms); ``renderer="egl"`` uses the
EGL plugin where a GPU driver is available.

The point cloud merges both depth images, unprojected through the inverse of (projection x view),
into the world frame, which is the robot base frame (the robot stands at the origin). It is cropped
to the workspace box (which leaves out the table top) and sub-sampled to a fixed number of points
with the generator the caller passes, so it is fixed by the episode seed.

Static-scene cache (``SimConfig.cache_static_render``, on by default, TinyRenderer only): TinyRenderer
draws every visual into one z-buffer with per-pixel shading that depends on nothing but the fragment
(no shadows, no blending), so a frame is the per-pixel nearest of any split of the scene. The rig
renders the static bodies (base mass 0, no joints: the table, the container, ...) once per camera and
then, each step, only the moving ones (static visuals made transparent, which TinyRenderer skips),
keeping the nearer of the two depths per pixel, the static side on ties as in the full render where
static bodies are drawn first. The frame is bit for bit the full render (tests/test_sim_fast.py
compares them along scripted episodes); the table fills most of the view, so this halves the
cost. The static image is rendered again whenever a static body has moved (the spoon task's snatch
moves its stand) or a body was added. Cameras whose image is not needed (blacked out) are not
rendered at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p


@dataclass(frozen=True)
class CameraSpec:
    name: str  # observation key, e.g. "rgb_left"
    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float = 45.0
    near: float = 0.05
    far: float = 2.0


DEFAULT_CAMERAS = (
    CameraSpec("rgb_left", eye=(0.55, 0.62, 0.30), target=(0.53, 0.0, 0.05)),
    CameraSpec("rgb_right", eye=(0.55, -0.62, 0.30), target=(0.53, 0.0, 0.05)),
)
THIRD_PERSON = CameraSpec("third_person", eye=(1.30, -0.75, 0.85), target=(0.35, 0.0, 0.10), fov_deg=45.0)


@dataclass(frozen=True)
class CameraConfig:
    height: int = 96
    width: int = 128
    cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS
    renderer: str = "tiny"  # "tiny" (CPU) or "egl"
    workspace_min: tuple[float, float, float] = (0.20, -0.40, 0.008)
    workspace_max: tuple[float, float, float] = (0.90, 0.40, 0.45)
    num_points: int = 512


@dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, raw depth buffer in [0, 1]
    seg: np.ndarray | None = None  # (H, W) int32 body uid (+ link << 24), when asked for


def _matrices(spec: CameraSpec, width: int, height: int) -> tuple[list[float], list[float]]:
    view = p.computeViewMatrix(spec.eye, spec.target, [0, 0, 1])
    proj = p.computeProjectionMatrixFOV(spec.fov_deg, width / height, spec.near, spec.far)
    return view, proj


def _visuals(client: int, body: int) -> list[tuple[int, int, int, tuple]]:
    """(body, link, shape index within the link, rgba) of every visual shape of `body`. Read these before
    any changeVisualShape: after one, getVisualShapeData reports the last colour set on a link for all of
    the link's shapes (the finger and its pad would both read orange)."""
    out, count = [], {}
    for v in p.getVisualShapeData(body, physicsClientId=client):
        k = count.get((body, v[1]), 0)
        count[(body, v[1])] = k + 1
        out.append((body, v[1], k, tuple(v[7])))
    return out


def _set_alpha(client: int, visuals, visible: bool) -> None:
    for b, link, k, rgba in visuals:
        color = list(rgba) if visible else [rgba[0], rgba[1], rgba[2], 0.0]
        p.changeVisualShape(b, link, shapeIndex=k, rgbaColor=color, physicsClientId=client)


class CameraRig:
    """Renders the configured cameras of one pybullet client.

    ``cache_static``: render the static bodies once and composite the moving ones over them (see the
    module docstring); it applies to the TinyRenderer only."""

    def __init__(self, client: int, config: CameraConfig = CameraConfig(), cache_static: bool = False):
        self.client = client
        self.config = config
        self.cache_static = bool(cache_static) and config.renderer == "tiny"
        self._static_key = None  # (bodies, static poses) the cached static frames were rendered at
        self._static_frames: dict[str, Frame] = {}
        self._static_vis: list = []
        self._colors: dict[int, list] = {}  # body -> its visuals as built (see _visuals)
        if config.renderer not in ("tiny", "egl"):
            from consensus_cli.errors import ConsensusError

            raise ConsensusError(f"unknown renderer {config.renderer!r}: use 'tiny' (CPU) or 'egl'")
        self._renderer = p.ER_TINY_RENDERER
        if config.renderer == "egl":
            import pkgutil

            egl = pkgutil.get_loader("eglRenderer")
            p.loadPlugin(egl.get_filename() if egl else "eglRenderer", "_eglRendererPlugin", physicsClientId=client)
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL
        self._mats = {}
        self._inv = {}
        for spec in config.cameras:
            view, proj = _matrices(spec, config.width, config.height)
            self._mats[spec.name] = (view, proj)
            V = np.asarray(view, dtype=np.float64).reshape(4, 4).T  # pybullet is column-major
            P = np.asarray(proj, dtype=np.float64).reshape(4, 4).T
            self._inv[spec.name] = np.linalg.inv(P @ V)
        h, w = config.height, config.width
        u = (2 * (np.arange(w) + 0.5) / w) - 1
        v = 1 - (2 * (np.arange(h) + 0.5) / h)
        self._ndc_x, self._ndc_y = np.meshgrid(u, v)

    def render(self, spec: CameraSpec, width: int, height: int, segmentation: bool = False) -> Frame:
        if spec.name in self._mats and (width, height) == (self.config.width, self.config.height):
            view, proj = self._mats[spec.name]
        else:
            view, proj = _matrices(spec, width, height)
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, depth, seg = p.getCameraImage(
            width, height, view, proj, renderer=self._renderer, flags=flags, shadow=0,
            lightDirection=[0.4, 0.3, 1.0], physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
        depth = np.asarray(depth, dtype=np.float32).reshape(height, width)
        segm = np.asarray(seg, dtype=np.int32).reshape(height, width) if segmentation else None
        return Frame(rgb, depth, segm)

    def capture(self, segmentation: bool = False, skip: tuple[str, ...] | set[str] = ()) -> dict[str, Frame]:
        """One frame per camera. Cameras named in `skip` are not rendered: black image, background depth."""
        c = self.config
        specs = [s for s in c.cameras if s.name not in skip]
        if self.cache_static and not segmentation and specs:
            frames = self._capture_cached(specs)
        else:
            frames = {s.name: self.render(s, c.width, c.height, segmentation) for s in specs}
        out = {}
        for s in c.cameras:  # in the configured order
            if s.name in frames:
                out[s.name] = frames[s.name]
            else:
                out[s.name] = Frame(np.zeros((c.height, c.width, 3), np.uint8), np.ones((c.height, c.width), np.float32),
                                    np.full((c.height, c.width), -1, np.int32) if segmentation else None)
        return out

    # --- static-scene cache -----------------------------------------------------------------------
    def _scene(self) -> tuple[list[int], list[int]]:
        """(static bodies, moving bodies) of the client now."""
        c = self.client
        static, moving = [], []
        for i in range(p.getNumBodies(physicsClientId=c)):
            b = p.getBodyUniqueId(i, physicsClientId=c)
            fixed = p.getNumJoints(b, physicsClientId=c) == 0 and p.getDynamicsInfo(b, -1, physicsClientId=c)[0] == 0.0
            (static if fixed else moving).append(b)
        return static, moving

    def _capture_cached(self, specs) -> dict[str, Frame]:
        c, cfg = self.client, self.config
        static, moving = self._scene()
        key = (tuple(static), tuple(moving),
               tuple(p.getBasePositionAndOrientation(b, physicsClientId=c) for b in static))
        if key != self._static_key or any(s.name not in self._static_frames for s in specs):
            for b in static + moving:
                if b not in self._colors:
                    self._colors[b] = _visuals(c, b)
            self._static_vis = [v for b in static for v in self._colors[b]]
            moving_vis = [v for b in moving for v in self._colors[b]]
            _set_alpha(c, moving_vis, False)
            try:
                self._static_frames = {s.name: self.render(s, cfg.width, cfg.height) for s in cfg.cameras}
            finally:
                _set_alpha(c, moving_vis, True)
            self._static_key = key
        _set_alpha(c, self._static_vis, False)
        try:
            dyn = {s.name: self.render(s, cfg.width, cfg.height) for s in specs}
        finally:
            _set_alpha(c, self._static_vis, True)
        out = {}
        for name, d in dyn.items():
            st = self._static_frames[name]
            nearer = d.depth < st.depth  # ties go to the static body, drawn first in the full render
            out[name] = Frame(np.where(nearer[..., None], d.rgb, st.rgb), np.where(nearer, d.depth, st.depth))
        return out

    def points(self, name: str, depth: np.ndarray) -> np.ndarray:
        """World-frame points (N, 3) of one depth image, before cropping; background pixels dropped."""
        valid = depth < 0.9999
        ndc = np.stack(
            [self._ndc_x[valid], self._ndc_y[valid], 2.0 * depth[valid].astype(np.float64) - 1.0, np.ones(valid.sum())], 0
        )
        world = self._inv[name] @ ndc
        return (world[:3] / world[3:4]).T

    def pointcloud(self, frames: dict[str, Frame], rng: np.random.Generator, exclude: tuple[str, ...] = ()) -> np.ndarray:
        """Merged, cropped, sub-sampled cloud (num_points, 3) float32; zeros when nothing is in view."""
        c = self.config
        pts = [self.points(n, f.depth) for n, f in frames.items() if n not in exclude]
        cloud = np.concatenate(pts) if pts else np.zeros((0, 3))
        lo, hi = np.asarray(c.workspace_min), np.asarray(c.workspace_max)
        cloud = cloud[np.all((cloud >= lo) & (cloud <= hi), axis=1)]
        n = c.num_points
        if len(cloud) == 0:
            return np.zeros((n, 3), dtype=np.float32)
        idx = rng.choice(len(cloud), size=n, replace=len(cloud) < n)
        return cloud[np.sort(idx)].astype(np.float32)
