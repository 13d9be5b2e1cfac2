"""The one mp4 writer (and reader) of the package: LeRobot exports and ``consensus rollout --video``.

Codec: H.264 (libx264, yuv420p, ``+faststart``) where PyAV's bundled FFmpeg has it, which every browser
plays; else OpenH264, else VP9, else AV1 (both play in current browsers inside mp4). ``lossless=True``
writes H.264 in RGB (libx264rgb, crf 0): the decoded frames equal the written ones byte for byte, for
archives and tests, though browsers do not play that profile. yuv420p needs even sizes: a frame with an
odd side is written in yuv444p instead when its size must be kept (``keep_size``), or padded by repeating
its last row/column (what a video to look at wants).
"""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path
from typing import Iterable

import numpy as np

from consensus_cli.data.interop import require
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import atomic_path

# (encoder, pixel format, options) in order of preference; the first one PyAV can open is used
BROWSER_CODECS = (
    ("libx264", "yuv420p", {"crf": "20", "preset": "medium"}),
    ("libopenh264", "yuv420p", {}),
    ("libvpx-vp9", "yuv420p", {"crf": "30", "b": "0"}),
    ("libsvtav1", "yuv420p", {"crf": "30"}),
    ("libaom-av1", "yuv420p", {"crf": "30"}),
)
LOSSLESS_CODEC = ("libx264rgb", "rgb24", {"crf": "0", "preset": "medium"})


def _av():
    return require("av", "writing or reading mp4 video")


def _can_encode(name: str) -> bool:
    av = _av()
    if name not in av.codecs_available:
        return False
    try:
        av.codec.Codec(name, "w")
    except Exception:  # listed but built without an encoder
        return False
    return True


def choose_codec(lossless: bool = False) -> tuple[str, str, dict]:
    """The encoder, pixel format and options this machine's PyAV will write with."""
    if lossless:
        if not _can_encode(LOSSLESS_CODEC[0]):
            raise ConsensusError("lossless video needs FFmpeg's libx264rgb encoder, which this PyAV lacks: "
                                 "drop --lossless or install a PyAV wheel with libx264")
        return LOSSLESS_CODEC[0], LOSSLESS_CODEC[1], dict(LOSSLESS_CODEC[2])
    for name, pix_fmt, opts in BROWSER_CODECS:
        if _can_encode(name):
            return name, pix_fmt, dict(opts)
    raise ConsensusError("PyAV's FFmpeg has none of the encoders libx264, libopenh264, libvpx-vp9, libsvtav1, "
                         "libaom-av1: install a PyAV wheel that bundles one (pip install --force-reinstall av)")


class Mp4Writer:
    """Frames (H, W, 3) uint8 RGB, all of one size, appended to one mp4 at a fixed frame rate.

    Frame i has presentation time i / fps exactly (time base 1/fps), which LeRobot's timestamp lookup needs.
    ``gop``: at most this many frames between key frames (LeRobot uses 2 for fast random access).
    """

    def __init__(self, path: str | os.PathLike, width: int, height: int, fps: float, *, lossless: bool = False,
                 gop: int | None = None, keep_size: bool = True):
        av = _av()
        if width < 1 or height < 1:
            raise ConsensusError(f"cannot write a {width}x{height} video to '{path}': frames need a width and a height")
        self.codec, pix_fmt, opts = choose_codec(lossless)
        self.size = (int(height), int(width))  # the frames' size
        self.pad = (0, 0)
        if pix_fmt == "yuv420p" and (height % 2 or width % 2):
            if keep_size and self.codec.startswith("libx264"):
                pix_fmt = "yuv444p"
            else:
                self.pad = (height % 2, width % 2)
        if gop is not None:
            opts["g"] = str(int(gop))
        self.rate = Fraction(fps).limit_denominator(1001)
        if self.rate <= 0:
            raise ConsensusError(f"video frame rate must be > 0, got {fps}")
        self.path = Path(path)
        self._c = av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"})
        self._s = self._c.add_stream(self.codec, rate=self.rate, options=opts)
        self._s.width, self._s.height = width + self.pad[1], height + self.pad[0]
        self._s.pix_fmt = pix_fmt
        self.pix_fmt = pix_fmt
        self.frames = 0
        self.bytes = 0  # encoded bytes muxed so far (the encoder may still hold a few frames)

    def add(self, frame: np.ndarray) -> None:
        av = _av()
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ConsensusError(f"video '{self.path}': frames must be (H, W, 3) uint8 RGB, got {frame.shape} {frame.dtype}")
        if frame.shape[:2] != self.size:
            raise ConsensusError(f"video '{self.path}': frame {self.frames} is {frame.shape[1]}x{frame.shape[0]}, "
                                 f"the video is {self.size[1]}x{self.size[0]}: all frames of one video need one size")
        if any(self.pad):
            frame = np.pad(frame, ((0, self.pad[0]), (0, self.pad[1]), (0, 0)), mode="edge")
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        vf.pts = self.frames  # in the encoder's time base, 1 / fps
        for packet in self._s.encode(vf):
            self.bytes += packet.size
            self._c.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self._s.encode():
            self._c.mux(packet)
        self._c.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self._c.close()


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float, *, lossless: bool = False,
              gop: int | None = None, keep_size: bool = False) -> str:
    """Write RGB frames as one mp4, atomically; returns the codec used. Odd sizes are padded unless keep_size."""
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ConsensusError(f"no frames to write to the video '{path}'")
    with atomic_path(path) as tmp:
        with Mp4Writer(tmp, first.shape[1], first.shape[0], fps, lossless=lossless, gop=gop, keep_size=keep_size) as w:
            w.add(first)
            for f in it:
                w.add(f)
    return w.codec


def read_mp4(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """All frames of an mp4's first video stream as (N, H, W, 3) uint8 RGB, in presentation order, and its fps."""
    av = _av()
    path = Path(path)
    if not path.is_file():
        raise ConsensusError(f"video '{path}' does not exist: the dataset is incomplete, copy its videos/ folder too")
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise ConsensusError(f"'{path}' has no video stream")
            s = c.streams.video[0]
            fps = float(s.average_rate or s.base_rate or 0)
            frames = [(f.pts if f.pts is not None else i, f.to_ndarray(format="rgb24")) for i, f in enumerate(c.decode(s))]
    except av.error.FFmpegError as e:
        raise ConsensusError(f"video '{path}' cannot be decoded ({e}); re-export or re-download it") from None
    frames.sort(key=lambda t: t[0])
    if not frames:
        raise ConsensusError(f"video '{path}' holds no frames")
    return np.stack([f for _, f in frames]), fps
