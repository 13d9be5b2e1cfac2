"""Datasets are checked when they are read: what would train to nonsense (NaN, empty demos, float images,
missing or misshapen keys, strange attributes) is one line naming the file, the demo, the key and the fix."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.keys import is_image_key
from consensus_cli.data.sampler import WindowSampler
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.errors import ConsensusError

runner = CliRunner()
SOURCES = {"rgb_left": "a", "tactile_left": "b", "features_a": "a", "pointcloud": "b"}


@pytest.fixture(scope="module")
def valid_h5(tmp_path_factory):
    p = tmp_path_factory.mktemp("valid") / "demos.h5"
    write_synthetic(p, SyntheticConfig(sources=SOURCES, n_demos=4, length=6, image_shape=(8, 10, 3), n_points=8))
    return p


def mutated(src, dst, edit):
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


def replace(f, path, data):
    del f[path]
    f.create_dataset(path, data=data)


def set_value(path, index, value):
    def edit(f):
        x = f[path][()]
        x[index] = value
        replace(f, path, x)
    return edit


def train(data, modality, tmp_path, *extra):
    res = runner.invoke(app, ["train-expert", "--modality", modality, "--data", str(data), "--out",
                              str(tmp_path / "e.st"), "--size", "tiny", "--steps", "2", "--batch-size", "4", "-K", "1",
                              "--quiet", "--device", "cpu", *extra])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res


@pytest.mark.parametrize("case, modality, edit, pattern", [
    ("nan action", "features", set_value("data/demo_1/actions", (2, 3), np.nan),
     "demo_1, actions: holds 1 NaN or inf values (first at step 2); clean or drop that demo"),
    ("inf observation", "features", set_value("data/demo_2/obs/features_a", (4, 0), np.inf),
     "demo_2, obs/features_a: holds 1 NaN or inf values (first at step 4)"),
    ("inf robot state", "tactile", set_value("data/demo_0/obs/robot_state", (0, 0), -np.inf),
     "demo_0, obs/robot_state: holds 1 NaN or inf"),
    ("empty demo", "features", lambda f: [replace(f, f"data/demo_3/{k}", f[f"data/demo_3/{k}"][()][:0])
                                          for k in ("actions", "rewards", "dones")],
     "demo_3, actions: has no steps (T = 0); drop that demo"),
    ("float images in [0, 1]", "rgb", lambda f: [replace(f, f"data/{d}/obs/rgb_left",
                                                         f[f"data/{d}/obs/rgb_left"][()].astype(np.float32) / 255)
                                                 for d in f["data"]],
     "obs/rgb_left: images are float32 (values"),
    ("channel-first images", "rgb", lambda f: replace(f, "data/demo_0/obs/rgb_left",
                                                     f["data/demo_0/obs/rgb_left"][()].transpose(0, 3, 1, 2)),
     "channel-first images; store them channel-last"),
    ("a demo without the camera", "rgb", lambda f: f.__delitem__("data/demo_2/obs/rgb_left"),
     "demo_2 has no observation ['rgb_left']"),
    ("a demo without the pad", "tactile", lambda f: f.__delitem__("data/demo_1/obs/tactile_left"),
     "demo_1 has no observation ['tactile_left']"),
    ("pads of another size", "tactile", lambda f: replace(f, "data/demo_3/obs/tactile_left",
                                                         f["data/demo_3/obs/tactile_left"][()][:, :6]),
     "demo_3, obs/tactile_left: has shape (6, 32) per step, but demo_0's is (12, 32); every demo needs the same"),
    ("rewards of another length", "features", lambda f: replace(f, "data/demo_0/rewards", np.zeros(3, np.float32)),
     "demo_0, rewards: has 3 steps, but the demo's actions have 6"),
    ("env_args not JSON", "features", lambda f: f["data"].attrs.__setitem__("env_args", "{task"),
     "data/ attribute 'env_args': is not JSON"),
    ("episode_attrs a list", "features", lambda f: f["data/demo_1"].attrs.__setitem__("episode_attrs", "[1, 2]"),
     "demo_1, attribute 'episode_attrs': holds a JSON list, not an object"),
    ("num_samples text", "features", lambda f: f["data/demo_1"].attrs.__setitem__("num_samples", "six"),
     "demo_1, attribute 'num_samples': is 'six', not an integer"),
    ("a newer format", "features", lambda f: f["data"].attrs.__setitem__("format_version", 7),
     "is 7, newer than this consensus reads (1); upgrade consensus"),
    ("nan stats", "features", set_value("stats/features_a/max", 0, np.nan), "stats/features_a/max: holds NaN or inf"),
    ("split names a missing demo", "features",
     lambda f: replace(f, "mask/valid", np.array([b"demo_9"])), "mask/valid: names 'demo_9'"),
])
def test_bad_datasets_are_one_line_at_train_expert(valid_h5, tmp_path, case, modality, edit, pattern):
    bad = mutated(valid_h5, tmp_path / "bad.h5", edit)
    res = train(bad, modality, tmp_path)
    one_line_error(res, pattern)
    assert str(bad) in res.output, "the message names the file"
    assert not (tmp_path / "e.st").exists()


def test_the_valid_dataset_trains_and_reads_as_float32(valid_h5, tmp_path):
    widened = mutated(valid_h5, tmp_path / "f64.h5",
                      lambda f: [replace(f, f"data/{d}/obs/features_a", f[f"data/{d}/obs/features_a"][()].astype(np.float64))
                                 for d in f["data"]])
    with DemoDataset(widened) as ds:
        ep = ds.read_episode("demo_0")
    assert ep.obs["features_a"].dtype == np.float32 and ep.obs["rgb_left"].dtype == np.uint8
    assert train(widened, "features", tmp_path).exit_code == 0


def test_writing_float_images_is_refused_with_the_conversion(tmp_path):
    from consensus_cli.data.dataset import write_dataset
    from consensus_cli.data.synthetic import make_synthetic_episodes

    eps = make_synthetic_episodes(SyntheticConfig(sources={"rgb_left": "a"}, n_demos=2, length=3, image_shape=(4, 4, 3)))
    eps[1].obs["rgb_left"] = eps[1].obs["rgb_left"] / 255.0
    with pytest.raises(ConsensusError, match=r"episode 1: obs 'rgb_left': images are float64 .* \* 255"):
        write_dataset(tmp_path / "d.h5", eps, task="t", env_args={})
    assert not (tmp_path / "d.h5").exists()


# --- property: any one-field mutation of a valid file loads cleanly or is one ConsensusError ---------------

def _paths(path):
    groups, arrays = [], []
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, node: (arrays if isinstance(node, h5py.Dataset) else groups).append(name))
    return groups, arrays


STRANGE_ATTRS = [-1, 0, 7, 1.5, float("nan"), True, "x", "{", "[]", "null", '{"seed": "a"}', '{"seed": 2.5}',
                 b"\xff\xfe", np.array([1, 2]), np.float32(3.0)]
ATTR_NAMES = ["total", "task", "env_args", "format_version", "num_samples", "episode_attrs"]
DTYPES = [np.float64, np.float16, np.int32, np.uint8, np.bool_, "S4", np.complex64]


def _mutate(f, op, target, draw):
    groups, arrays = target
    if op == "attr":
        where = draw(st.sampled_from(["data"] + [g for g in groups if g.startswith("data/demo_") and g.count("/") == 1]))
        f[where].attrs[draw(st.sampled_from(ATTR_NAMES))] = draw(st.sampled_from(STRANGE_ATTRS))
        return
    if op == "drop":
        del f[draw(st.sampled_from(groups + arrays))]
        return
    path = draw(st.sampled_from(arrays))
    x = f[path][()]
    if op == "to_group":
        del f[path]
        f.create_group(path)
        return
    if op == "dtype":
        if x.dtype.kind in "SUO":  # names (mask/train): a number dtype cannot hold them, and h5py would not write it
            return
        x = x.astype(draw(st.sampled_from(DTYPES)))
    elif op == "nonfinite":
        if x.dtype.kind != "f" or x.size == 0:
            return
        x = x.copy()
        x.flat[draw(st.integers(0, x.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    elif op == "zero_length":
        x = x[:0]
    elif op == "float_images":
        path = draw(st.sampled_from([a for a in arrays if a.endswith("rgb_left")]))
        x = f[path][()].astype(np.float32) / draw(st.sampled_from([255.0, 1.0]))
    elif op == "shape":
        how = draw(st.sampled_from(["last", "axis", "flat", "rows", "scalar"]))
        if how == "last" and x.ndim >= 2 and x.shape[-1] > 1:
            x = x[..., :-1]
        elif how == "axis":
            x = x[..., None]
        elif how == "flat" and x.ndim >= 1:
            x = x.reshape(-1)
        elif how == "rows" and x.ndim >= 1 and x.shape[0] > 1:
            x = x[:-1]
        elif how == "scalar" and x.size:
            x = x.reshape(-1)[0]
    replace(f, path, x)


def _check_clean(path):
    """Everything a training reads, read; a clean load must give arrays a trainer can use."""
    with DemoDataset(path) as ds:
        _ = ds.task, ds.env_args, ds.collection_seeds
        for st_ in ds.stats.values():
            assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in st_.values())
        eps = [ds.read_episode(n) for n in ds.split("train") + ds.split("valid")]
        for ep in eps:
            T = len(ep)
            assert T >= 1 and ep.actions.shape == (T, ds.action_dim) and ep.actions.dtype == np.float32
            assert np.isfinite(ep.actions).all() and ep.rewards.shape == (T,) and ep.dones.shape == (T,)
            assert np.isfinite(ep.rewards).all() and ep.dones.dtype == bool
            for k, v in ep.obs.items():
                assert v.shape == (T, *ds.obs_shapes[k]), k
                if is_image_key(k):
                    assert v.dtype == np.uint8 and v.ndim == 4 and v.shape[-1] == 3
                else:
                    assert v.dtype == np.float32 and np.isfinite(v).all()
        if eps:
            s = WindowSampler(eps, ds.obs_keys, horizon=4, n_obs_steps=2, n_action_steps=2)
            s.batch(np.arange(len(s)))


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(op=st.sampled_from(["attr", "drop", "to_group", "dtype", "nonfinite", "zero_length", "float_images", "shape"]),
       data=st.data())
def test_any_one_field_mutation_loads_cleanly_or_is_a_consensus_error(valid_h5, tmp_path, op, data):
    p = tmp_path / "m.h5"
    shutil.copyfile(valid_h5, p)
    with h5py.File(p, "r+") as f:
        _mutate(f, op, _paths(valid_h5), data.draw)
    try:
        _check_clean(p)
    except ConsensusError as e:
        msg = str(e)
        assert "\n" not in msg and str(p) in msg, msg
