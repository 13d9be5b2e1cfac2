"""LeRobotDataset v3 folders <-> our dataset.

The v3 layout (``codebase_version`` "v3.0"), many episodes per file:

    meta/info.json                          fps, features (dtype, shape, names), totals, path templates
    meta/stats.json                         per feature: min, max, mean, std, count (images: per channel, in [0, 1])
    meta/tasks.parquet                      the task strings (the pandas index) and their task_index
    meta/episodes/chunk-XXX/file-XXX.parquet  one row per episode: length, dataset_from/to_index, the data file,
                                            each video's file and from/to_timestamp, per-episode stats/<feature>/<stat>
    data/chunk-XXX/file-XXX.parquet         one row per frame: the non-video features, timestamp, frame_index,
                                            episode_index, index, task_index
    videos/<key>/chunk-XXX/file-XXX.mp4     the frames of consecutive episodes, episode k from its from_timestamp

Export names: actions -> ``action``, robot_state -> ``observation.state``, rgb_<c> -> ``observation.images.<c>``
(video), tactile_<p> -> ``observation.tactile.<p>`` (a float32 (H, W) feature, or with ``tactile="image"`` a
video of the pressure as grey levels), features_<n> -> ``observation.features.<n>``, pointcloud ->
``observation.pointcloud``, rewards -> ``next.reward``, dones -> ``next.done``. The import maps those names
back by default, so a round trip needs no ``--map``; other datasets' keys are mapped with ``--map``.
What LeRobot has no place for rides along where LeRobot ignores it: ``info.json["consensus"]`` (task,
env_args) and the episodes' ``consensus/split`` and ``consensus/episode_attrs`` columns. Privileged
simulator states (``states/``) are not exported.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.interop import require
from consensus_cli.data.interop.mapping import build_episode, describe, parse_maps, resolve_maps, write_imported
from consensus_cli.data.keys import ROBOT_STATE_KEY, key_kind
from consensus_cli.errors import ConsensusError
from consensus_cli.fileio import _umask

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
TACTILE_MODES = ("vector", "image")


def _pa():
    return require("pyarrow", "LeRobot datasets (parquet)")


def _pq():
    require("pyarrow", "LeRobot datasets (parquet)")
    import pyarrow.parquet as pq

    return pq


def lerobot_name(key: str) -> str:
    """Our key -> the LeRobot feature name the export writes."""
    fixed = {"actions": "action", ROBOT_STATE_KEY: "observation.state", "rewards": "next.reward",
             "dones": "next.done", "pointcloud": "observation.pointcloud"}
    if key in fixed:
        return fixed[key]
    kind = key_kind(key)
    sub = {"rgb": "observation.images.", "tactile": "observation.tactile.", "features": "observation.features."}
    if kind not in sub:
        raise ConsensusError(f"no LeRobot name for key '{key}'")
    return sub[kind] + key.split("_", 1)[1]


def _clean(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", name) or "x"


def default_target(name: str, ft: dict) -> str | None:
    """A LeRobot feature name -> our key (None: left out unless mapped)."""
    fixed = {"action": "actions", "observation.state": ROBOT_STATE_KEY, "next.reward": "rewards",
             "next.done": "dones", "observation.pointcloud": "pointcloud"}
    if name in fixed:
        return fixed[name]
    visual = ft.get("dtype") in ("video", "image")
    for prefix, ours in (("observation.images.", "rgb_"), ("observation.tactile.", "tactile_"),
                         ("observation.features.", "features_")):
        if name.startswith(prefix) and len(name) > len(prefix):
            return ours + _clean(name[len(prefix):])
    if visual and name.startswith("observation."):
        return "rgb_" + _clean(name[len("observation."):])  # e.g. observation.image -> rgb_image
    return None


# --- export ------------------------------------------------------------------------------------------
class _Stats:
    """Running min / max / mean / std / count of one feature over frames (images: per channel, in [0, 1])."""

    def __init__(self, image: bool):
        self.image = image
        self.frames = self.m = 0
        self.s = self.ss = self.mn = self.mx = None
        self.shape: tuple = ()

    def add(self, x: np.ndarray) -> "_Stats":
        # images (T, H, W, C) uint8: every pixel is a sample of its channel; else every frame is a sample
        v = (x.reshape(-1, x.shape[-1]).astype(np.float64) / 255.0 if self.image
             else x.reshape(x.shape[0], -1).astype(np.float64))
        s, ss, mn, mx = v.sum(0), (v * v).sum(0), v.min(0), v.max(0)
        if self.s is None:
            self.s, self.ss, self.mn, self.mx = s, ss, mn, mx
        else:
            self.s, self.ss = self.s + s, self.ss + ss
            self.mn, self.mx = np.minimum(self.mn, mn), np.maximum(self.mx, mx)
        self.m += v.shape[0]
        self.frames += x.shape[0]
        self.shape = x.shape[1:]
        return self

    def result(self) -> dict:
        mean = self.s / self.m
        std = np.sqrt(np.maximum(self.ss / self.m - mean * mean, 0.0))
        shape = (-1, 1, 1) if self.image else self.shape
        out = {k: np.asarray(v).reshape(shape).tolist() for k, v in dict(min=self.mn, max=self.mx, mean=mean, std=std).items()}
        return {**out, "count": [int(self.frames)]}


def _column(pa, values: np.ndarray, ft: dict):
    """A parquet column for one feature: scalars as values, (D,) as fixed-size lists, more axes nested."""
    dtype = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
    shape = tuple(ft["shape"])
    if shape == (1,):
        return pa.array(values.reshape(-1), type=dtype)
    flat = pa.array(values.reshape(-1), type=dtype)
    arr = flat
    for i, d in enumerate(reversed(shape)):
        arr = pa.FixedSizeListArray.from_arrays(arr, d) if i == 0 else pa.ListArray.from_arrays(
            pa.array(np.arange(0, len(arr) + 1, d, dtype=np.int32)), arr)
    return arr


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as pandas writes it: the task strings are the frame's index."""
    meta = {"index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                                "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                         "metadata": None},
                        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__}}
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(meta).encode()})
    return pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": pa.array(tasks)},
                    schema=schema)


class _Files:
    """chunk/file indices of one file series (data, or one video key), moving on when a file is full."""

    def __init__(self):
        self.chunk, self.file = 0, 0

    def next(self):
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0


def _new_dir_beside(out: Path, name: Callable[[str], str] = str) -> Path:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConsensusError(f"{name('out')} '{out}' already exists and is not an empty folder: give a new folder or "
                             "remove it")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}.", dir=out.parent))


def export_lerobot(data: str | os.PathLike, out: str | os.PathLike, *, fps: float | None = None,
                   tactile: str = "vector", lossless: bool = False, robot_type: str | None = None,
                   data_file_mb: float = DATA_FILE_MB, video_file_mb: float = VIDEO_FILE_MB,
                   name: Callable[[str], str] = str) -> dict:
    """Write our dataset as a LeRobotDataset v3 folder (built beside ``out``, renamed onto it when complete).
    An error names a parameter as ``name(key)`` does (the CLI passes its flags' spelling)."""
    from consensus_cli.data.interop.video import Mp4Writer

    pa, pq = _pa(), _pq()
    if tactile not in TACTILE_MODES:
        raise ConsensusError(f"{name('tactile')} '{tactile}': choose vector (float pads in the parquet, exact) or "
                             "image (a video)")
    out = Path(out)
    with DemoDataset(data) as ds:
        if fps is None:
            hz = ds.env_args.get("control_hz") if isinstance(ds.env_args, dict) else None
            fps = float(hz) if isinstance(hz, (int, float)) and hz > 0 else 10.0
        if fps <= 0:
            raise ConsensusError(f"{name('fps')} must be > 0, got {fps}")
        if abs(fps - round(fps)) > 1e-6:
            raise ConsensusError(f"LeRobot needs a whole-number fps, the data runs at {fps:g} Hz: pass {name('fps')}")
        fps = int(round(fps))
        keys = ds.obs_keys
        is_video = {k: key_kind(k) == "rgb" or (key_kind(k) == "tactile" and tactile == "image") for k in keys}
        features: dict[str, dict] = {}
        features["action"] = {"dtype": "float32", "shape": [ds.action_dim], "names": None}
        for k in keys:
            shape = list(ds.obs_shapes[k])
            if is_video[k]:
                shape = shape if len(shape) == 3 else shape + [3]
                features[lerobot_name(k)] = {"dtype": "video", "shape": shape, "names": ["height", "width", "channels"]}
            else:
                features[lerobot_name(k)] = {"dtype": "float32", "shape": shape, "names": None}
        features["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
        features["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
        features.update(INDEX_FEATURES)
        valid = set(ds.split("valid"))
        tmp = _new_dir_beside(out, name)
        try:
            result = _write_lerobot(ds, tmp, features, is_video, valid, fps, tactile, lossless, robot_type,
                                    data_file_mb, video_file_mb, pa, pq, Mp4Writer)
            mode = 0o777 & ~_umask()
            os.chmod(tmp, mode)
            os.replace(tmp, out)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return result


def _write_lerobot(ds, root: Path, features, is_video, valid, fps, tactile, lossless, robot_type,
                   data_file_mb, video_file_mb, pa, pq, Mp4Writer) -> dict:
    keys = ds.obs_keys
    video_keys = [k for k in keys if is_video[k]]
    stats = {name: _Stats(ft["dtype"] == "video") for name, ft in features.items()}
    data_files, video_files = _Files(), {k: _Files() for k in video_keys}
    rows: list = []  # tables of the open data file
    rows_bytes = 0
    writers: dict = {}
    video_t: dict[str, int] = {k: 0 for k in video_keys}  # frames already in each open video file
    episodes = []
    index = 0
    codec = None

    def flush_data():
        nonlocal rows, rows_bytes
        if rows:
            path = root / DATA_PATH.format(chunk_index=data_files.chunk, file_index=data_files.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.concat_tables(rows), path)
            rows, rows_bytes = [], 0
            data_files.next()

    def open_video(k, shape):
        path = root / VIDEO_PATH.format(video_key=lerobot_name(k), chunk_index=video_files[k].chunk,
                                        file_index=video_files[k].file)
        path.parent.mkdir(parents=True, exist_ok=True)
        writers[k] = Mp4Writer(path, shape[1], shape[0], fps, lossless=lossless, gop=2, keep_size=True)
        video_t[k] = 0

    for e, name in enumerate(ds.demo_names):
        ep = ds.read_episode(name)
        T = len(ep)
        values = {"action": ep.actions, "next.reward": ep.rewards, "next.done": ep.dones,
                  "timestamp": (np.arange(T) / fps).astype(np.float32), "frame_index": np.arange(T, dtype=np.int64),
                  "episode_index": np.full(T, e, np.int64), "index": np.arange(index, index + T, dtype=np.int64),
                  "task_index": np.zeros(T, np.int64)}
        meta = {"episode_index": e, "tasks": [ds.task], "length": T}
        ep_stats = {}
        for k in keys:
            x = ep.obs[k]
            if not is_video[k]:
                values[lerobot_name(k)] = x
                continue
            vname = lerobot_name(k)
            if key_kind(k) == "tactile":  # pressure in [0, 1] -> grey levels
                x = np.repeat(np.rint(np.clip(x, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=-1)
            if k not in writers:
                open_video(k, x.shape[1:])
            codec = writers[k].codec
            meta[f"videos/{vname}/chunk_index"] = video_files[k].chunk
            meta[f"videos/{vname}/file_index"] = video_files[k].file
            meta[f"videos/{vname}/from_timestamp"] = video_t[k] / fps
            for f in x:
                writers[k].add(f)
            video_t[k] += T
            meta[f"videos/{vname}/to_timestamp"] = video_t[k] / fps
            ep_stats[vname] = _Stats(True).add(x)
            stats[vname].add(x)
        for fname, v in values.items():
            v = np.asarray(v).reshape((T,) + tuple(features[fname]["shape"]))
            ep_stats[fname] = _Stats(False).add(v)
            stats[fname].add(v)
        ep_stats = {fname: st.result() for fname, st in ep_stats.items()}
        table = pa.table({fname: _column(pa, np.asarray(v), features[fname]) for fname, v in values.items()})
        if rows and rows_bytes + table.nbytes > data_file_mb * 2**20:
            flush_data()
        meta["data/chunk_index"], meta["data/file_index"] = data_files.chunk, data_files.file
        meta["dataset_from_index"], meta["dataset_to_index"] = index, index + T
        rows.append(table)
        rows_bytes += table.nbytes
        for k in video_keys:  # a full video file is closed after the episode that filled it
            if writers[k].bytes >= video_file_mb * 2**20:
                writers.pop(k).close()
                video_files[k].next()
        meta["meta/episodes/chunk_index"], meta["meta/episodes/file_index"] = 0, 0
        for fname, st in ep_stats.items():
            for sk, sv in st.items():
                meta[f"stats/{fname}/{sk}"] = sv
        meta["consensus/split"] = "valid" if name in valid else "train"
        meta["consensus/episode_attrs"] = json.dumps(ds.episode_attrs(name), sort_keys=True)
        episodes.append(meta)
        index += T
    flush_data()
    for w in writers.values():
        w.close()
    ep_table = pa.Table.from_pylist(episodes)
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(ep_table, path)
    pq.write_table(_tasks_table(pa, [ds.task]), root / "meta" / "tasks.parquet")
    for k in video_keys:  # what LeRobot's get_video_info records
        ft = features[lerobot_name(k)]
        ft["info"] = {"video.height": ft["shape"][0], "video.width": ft["shape"][1], "video.codec": _codec_name(codec),
                      "video.pix_fmt": "rgb24" if lossless else _pix_fmt(ft["shape"]), "video.is_depth_map": False,
                      "video.fps": fps, "video.channels": 3, "has_audio": False}
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": index, "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": data_file_mb, "video_files_size_in_mb": video_file_mb, "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video_keys else None, "features": features,
            "consensus": {"task": ds.task, "env_args": ds.env_args, "tactile": tactile}}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    (root / "meta" / "stats.json").write_text(json.dumps({k: s.result() for k, s in stats.items()}, indent=4) + "\n")
    return {"episodes": len(episodes), "frames": index, "fps": fps, "videos": [lerobot_name(k) for k in video_keys],
            "codec": codec, "features": sorted(features)}


def _codec_name(encoder: str | None) -> str | None:
    if encoder is None:
        return None
    return {"libx264": "h264", "libx264rgb": "h264", "libopenh264": "h264", "libvpx-vp9": "vp9",
            "libsvtav1": "av1", "libaom-av1": "av1"}.get(encoder, encoder)


def _pix_fmt(shape) -> str:
    return "yuv444p" if shape[0] % 2 or shape[1] % 2 else "yuv420p"


# --- import ------------------------------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConsensusError(f"'{path}' does not exist: give the root folder of a LeRobotDataset v3 (with meta/info.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConsensusError(f"'{path}' cannot be read as JSON ({e}); re-download the dataset") from None
    if not isinstance(obj, dict):
        raise ConsensusError(f"'{path}' holds a JSON {type(obj).__name__}, not an object")
    return obj


def _to_numpy(col, shape: tuple[int, ...], name: str, where: str) -> np.ndarray:
    """A parquet column (scalars or nested lists) -> (N, *shape)."""
    pa = _pa()
    col = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    n = len(col)
    arr = col
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    if getattr(arr, "null_count", 0):
        raise ConsensusError(f"{where}: column '{name}' has missing values")
    x = arr.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape)) if shape else 1
    if x.size != n * size:
        raise ConsensusError(f"{where}: column '{name}' holds {x.size // max(n, 1)} values a frame, "
                             f"info.json says shape {list(shape)}")
    return x.reshape((n,) + (tuple(shape) if tuple(shape) != (1,) else ()))


def _decode_images(col, name: str, where: str) -> np.ndarray:
    """An image feature's column (struct of PNG/JPEG bytes) -> (N, H, W, 3) uint8."""
    import cv2

    out = []
    for i, item in enumerate(col.to_pylist()):
        data = item.get("bytes") if isinstance(item, dict) else None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        if img is None:
            raise ConsensusError(f"{where}: frame {i} of image feature '{name}' is not an embedded PNG/JPEG")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return np.stack(out)


def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, maps: Sequence[str] | None = None, *,
                   task: str | None = None, valid_fraction: float = 0.1, seed: int = 0,
                   name: Callable[[str], str] = str) -> dict:
    """Convert a LeRobotDataset v3 folder; returns a summary (episodes, frames, maps applied, keys left out).
    An error about a map names the specs as ``name("maps")`` does (the CLI: --map)."""
    from consensus_cli.data.interop.video import read_mp4

    pq = _pq()
    src = Path(src)
    if not src.is_dir():
        raise ConsensusError(f"LeRobot dataset '{src}' is not a folder: give the dataset's root (with meta/info.json)")
    info = _read_json(src / "meta" / "info.json")
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ConsensusError(f"'{src}' is a LeRobot {version or 'unknown-version'} dataset; this reads v3.0: convert it "
                             "with lerobot's convert_dataset_v21_to_v30 first")
    features = info.get("features")
    fps = info.get("fps")
    if not isinstance(features, dict) or not isinstance(fps, (int, float)) or fps <= 0:
        raise ConsensusError(f"'{src / 'meta' / 'info.json'}' lacks features or a positive fps")
    sources = {k: ft for k, ft in features.items() if k not in INDEX_FEATURES and isinstance(ft, dict)}
    ours = info.get("consensus") if isinstance(info.get("consensus"), dict) else {}
    resolved, left_out = resolve_maps(parse_maps(maps, name), list(sources), lambda k: default_target(k, sources[k]),
                                      str(src), name=name)
    needed = sorted({s for m in resolved for s in m.sources})
    # the episodes' metadata
    ep_files = sorted((src / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise ConsensusError(f"'{src}' has no meta/episodes/chunk-*/file-*.parquet: the dataset is incomplete")
    ep_rows = []
    for p in ep_files:
        t = pq.read_table(p)
        ep_rows += t.select([c for c in t.column_names if not c.startswith("stats/")]).to_pylist()
    ep_rows.sort(key=lambda r: r["episode_index"])
    # the frames of the non-video features
    data_files = sorted((src / "data").glob("*/*.parquet"))
    if not data_files:
        raise ConsensusError(f"'{src}' has no data/chunk-*/file-*.parquet: the dataset is incomplete")
    cols = ["episode_index", "frame_index"] + [k for k in needed if sources[k].get("dtype") != "video"]
    by_episode: dict[int, dict[str, np.ndarray]] = {}
    for p in data_files:
        t = pq.read_table(p)
        missing = [c for c in cols if c not in t.column_names]
        if missing:
            raise ConsensusError(f"'{p}' has no column {missing} that info.json lists")
        where = f"'{p}'"
        epi = _to_numpy(t.column("episode_index"), (1,), "episode_index", where)
        fi = _to_numpy(t.column("frame_index"), (1,), "frame_index", where)
        arrays = {}
        for k in cols[2:]:
            ft = sources[k]
            arrays[k] = (_decode_images(t.column(k), k, where) if ft.get("dtype") == "image"
                         else _to_numpy(t.column(k), tuple(ft.get("shape") or (1,)), k, where))
        for e in np.unique(epi).tolist():
            sel = np.flatnonzero(epi == e)
            sel = sel[np.argsort(fi[sel], kind="stable")]
            part = {"frame_index": fi[sel], **{k: v[sel] for k, v in arrays.items()}}
            prev = by_episode.get(e)
            by_episode[e] = part if prev is None else {k: np.concatenate([prev[k], part[k]]) for k in part}
    # videos, decoded once per file
    video_cache: dict[Path, np.ndarray] = {}
    episodes, valid = [], []
    for row in ep_rows:
        e = int(row["episode_index"])
        if e not in by_episode:
            raise ConsensusError(f"'{src}': episode {e} is in meta/episodes but has no frames in data/")
        part = by_episode.pop(e)
        T = int(row.get("length") or len(part["frame_index"]))
        if len(part["frame_index"]) != T or not np.array_equal(part["frame_index"], np.arange(T)):
            raise ConsensusError(f"'{src}': episode {e} has {len(part['frame_index'])} frames in data/ "
                                 f"(frame_index not 0..{T - 1}), meta/episodes says {T}")
        arrays = {k: v for k, v in part.items() if k != "frame_index"}
        for k in needed:
            if sources[k].get("dtype") != "video":
                continue
            try:
                rel = info["video_path"].format(video_key=k, chunk_index=int(row[f"videos/{k}/chunk_index"]),
                                                file_index=int(row[f"videos/{k}/file_index"]))
                start = float(row[f"videos/{k}/from_timestamp"])
            except (KeyError, TypeError, AttributeError, ValueError):
                raise ConsensusError(f"'{src}': episode {e} lacks the file or timestamps of video '{k}' "
                                     "in meta/episodes") from None
            path = src / rel
            if path not in video_cache:
                video_cache.clear()  # one file at a time: episodes are stored in file order
                video_cache[path] = read_mp4(path)[0]
            frames = video_cache[path]
            first = int(round(start * fps))
            if first + T > len(frames):
                raise ConsensusError(f"'{path}' has {len(frames)} frames; episode {e} needs frames {first}..{first + T - 1}")
            arrays[k] = frames[first:first + T]
        attrs = {"source_episode": e}
        if isinstance(row.get("consensus/episode_attrs"), str):
            try:
                attrs = json.loads(row["consensus/episode_attrs"])
            except json.JSONDecodeError:
                pass
        episodes.append(build_episode(arrays, resolved, f"'{src}' episode {e}", attrs=attrs))
        valid.append(row.get("consensus/split") == "valid")
    if by_episode:
        raise ConsensusError(f"'{src}': episodes {sorted(by_episode)[:5]} have frames in data/ but no row in meta/episodes")
    has_split = bool(ep_rows) and all("consensus/split" in r for r in ep_rows)
    if not task:
        task = ours.get("task") if isinstance(ours.get("task"), str) else None
    if not task:
        tasks = [str(t) for r in ep_rows[:1] for t in (r.get("tasks") or [])]
        task = tasks[0] if tasks else src.name
    src_env = ours.get("env_args") if isinstance(ours.get("env_args"), dict) else {"env_name": task}
    env_args = {**src_env, "consensus_import": {"format": "lerobot", "source": src.name, "fps": fps,
                                                "map": describe(resolved), "left_out": left_out}}
    write_imported(out, episodes, task=task, env_args=env_args, valid=valid if has_split else None,
                   valid_fraction=valid_fraction, seed=seed)
    return {"episodes": len(episodes), "frames": int(sum(len(x) for x in episodes)), "maps": describe(resolved),
            "left_out": left_out, "task": task, "split": "source" if has_split else "seeded"}
