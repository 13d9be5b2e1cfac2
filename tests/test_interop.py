"""Import and export of other projects' datasets (issue 33, interoperability): LeRobot v3, Diffusion Policy
zarr replay buffers, robomimic files with other key names, the shared mp4 writer and env_args["type"]."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import one_line_error
from consensus_cli.cli.app import app
from consensus_cli.data.dataset import DemoDataset
from consensus_cli.data.interop.lerobot import export_lerobot, import_lerobot
from consensus_cli.data.interop.mapping import parse_map
from consensus_cli.data.interop.video import read_mp4, write_mp4
from consensus_cli.data.synthetic import SyntheticConfig, write_synthetic
from consensus_cli.errors import ConsensusError

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
zarr = pytest.importorskip("zarr")
av = pytest.importorskip("av")

runner = CliRunner()
SOURCES = {"rgb_left": "a", "tactile_left": "b", "features_x": "a"}


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    """Our dataset: a small camera, a tactile pad, a feature vector, 4 short demos."""
    path = tmp_path_factory.mktemp("interop") / "ours.h5"
    write_synthetic(path, SyntheticConfig(sources=SOURCES, n_demos=4, length=10, image_shape=(24, 32, 3)), seed=0)
    return path


def _episodes(path):
    with DemoDataset(path) as ds:
        return ds.demo_names, {n: ds.read_episode(n) for n in ds.demo_names}, ds.stats, ds.split("valid"), ds.task


def _assert_same(a_path, b_path, exact_keys, tolerance=None):
    names_a, eps_a, stats_a, valid_a, task_a = _episodes(a_path)
    names_b, eps_b, stats_b, valid_b, task_b = _episodes(b_path)
    assert names_a == names_b and valid_a == valid_b and task_a == task_b
    for n in names_a:
        a, b = eps_a[n], eps_b[n]
        assert sorted(a.obs) == sorted(b.obs)
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.rewards, b.rewards)
        assert np.array_equal(a.dones, b.dones) and a.attrs == b.attrs
        for k in a.obs:
            assert a.obs[k].dtype == b.obs[k].dtype and a.obs[k].shape == b.obs[k].shape, k
            if k in exact_keys:
                assert np.array_equal(a.obs[k], b.obs[k]), k
            else:  # a lossy codec: mean error within the stated tolerance
                err = np.abs(a.obs[k].astype(np.float64) - b.obs[k].astype(np.float64)).mean()
                assert err < tolerance[k], (k, err)
    for k in stats_a:
        if k in exact_keys or k not in SOURCES:
            for sk in stats_a[k]:
                assert np.array_equal(stats_a[k][sk], stats_b[k][sk]), (k, sk)


def test_lerobot_round_trip_lossless_is_exact(ours, tmp_path):
    root = tmp_path / "lr"
    s = export_lerobot(ours, root, lossless=True, data_file_mb=0.01, video_file_mb=0)  # several files
    assert s["codec"] == "libx264rgb"
    assert len(list((root / "data").glob("*/*.parquet"))) > 1
    assert len(list((root / "videos" / "observation.images.left").glob("*/*.mp4"))) > 1
    import_lerobot(root, tmp_path / "back.h5")
    _assert_same(ours, tmp_path / "back.h5", exact_keys=set(SOURCES) | {"robot_state"})


def test_lerobot_export_layout_read_by_pyarrow_and_pyav(ours, tmp_path):
    root = tmp_path / "lr"
    export_lerobot(ours, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["total_frames"] == 40
    ft = info["features"]
    assert ft["observation.images.left"]["dtype"] == "video" and ft["observation.images.left"]["shape"] == [24, 32, 3]
    assert ft["observation.tactile.left"] == {"dtype": "float32", "shape": [12, 32], "names": None}
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    with DemoDataset(ours) as ds:
        eps = [ds.read_episode(n) for n in ds.demo_names]
        stats = ds.stats
    assert data.num_rows == 40 and data.column("index").to_pylist() == list(range(40))
    action = np.array(data.column("action").to_pylist(), np.float32)
    assert np.array_equal(action, np.concatenate([e.actions for e in eps]))
    tactile = np.array(data.column("observation.tactile.left").to_pylist(), np.float32)
    assert np.array_equal(tactile, np.concatenate([e.obs["tactile_left"] for e in eps]))
    lr_stats = json.loads((root / "meta" / "stats.json").read_text())
    for sk in ("min", "max", "mean", "std"):
        assert np.allclose(lr_stats["action"][sk], stats["actions"][sk], atol=1e-6)
    assert np.array(lr_stats["observation.images.left"]["mean"]).shape == (3, 1, 1)
    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == ["synthetic-split"]
    assert b"pandas" in tasks.schema.metadata
    episodes = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in episodes] == [0, 10, 20, 30]
    assert [e["videos/observation.images.left/from_timestamp"] for e in episodes] == [0.0, 1.0, 2.0, 3.0]
    frames, fps = read_mp4(root / "videos" / "observation.images.left" / "chunk-000" / "file-000.mp4")
    assert frames.shape == (40, 24, 32, 3) and fps == 10
    with av.open(str(root / "videos" / "observation.images.left" / "chunk-000" / "file-000.mp4")) as c:
        assert c.streams.video[0].codec_context.name == "h264" and c.streams.video[0].pix_fmt == "yuv420p"


def test_lerobot_round_trip_lossy_video_and_tactile_image(ours, tmp_path):
    root = tmp_path / "lr"
    export_lerobot(ours, root, tactile="image")
    res = runner.invoke(app, ["import", "lerobot", str(root), "--out", str(tmp_path / "back.h5")])
    assert res.exit_code == 0, res.output
    # H.264 at crf 20 on 24x32 noisy frames: mean error a few grey levels; tactile as 8-bit grey levels
    _assert_same(ours, tmp_path / "back.h5", exact_keys={"features_x", "robot_state"},
                 tolerance={"rgb_left": 10.0, "tactile_left": 0.03})


def test_export_cli_and_its_one_line_errors(ours, tmp_path):
    res = runner.invoke(app, ["export", "lerobot", str(ours), "--out", str(tmp_path / "lr"), "--lossless"])
    assert res.exit_code == 0, res.output
    assert "LeRobotDataset v3" in res.output and "libx264rgb" in res.output
    one_line_error(runner.invoke(app, ["export", "lerobot", str(ours), "--out", str(tmp_path / "lr")]),
                   "already exists")
    res = runner.invoke(app, ["export", "lerobot", str(ours), "--out", str(tmp_path / "x"), "--tactile", "foo"])
    assert res.exit_code == 2 and "'vector'" in res.output and "'image'" in res.output  # a choice: usage error
    assert not (tmp_path / "x").exists()
    one_line_error(runner.invoke(app, ["export", "lerobot", str(ours), "--out", str(tmp_path / "y"), "--fps", "7.5"]),
                   "LeRobot needs a whole-number fps, the data runs at 7.5 Hz: pass --fps")
    one_line_error(runner.invoke(app, ["export", "lerobot", str(ours), "--out", str(tmp_path / "y"), "--fps", "0"]),
                   "--fps must be > 0, got 0.0")
    one_line_error(runner.invoke(app, ["export", "lerobot", str(ours), "--out", str(tmp_path / "lr")]),
                   f"--out '{tmp_path / 'lr'}' already exists and is not an empty folder")
    # from Python the same checks name the parameters
    for kw, msg in (({"fps": 0}, "fps must be > 0, got 0"), ({"fps": 7.5}, "pass fps"),
                    ({"tactile": "foo"}, "tactile 'foo': choose vector"),
                    ({}, f"out '{tmp_path / 'lr'}' already exists and is not an empty folder")):
        with pytest.raises(ConsensusError) as e:
            export_lerobot(ours, tmp_path / ("lr" if not kw else "z"), **kw)
        assert msg in str(e.value) and "--" not in str(e.value), str(e.value)
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob(".tmp-*"))


def _robomimic_like(path, n=4, T=9, seed=0):
    """A robomimic file as robosuite writes it: its own key names, no robot_state, env_args with a type."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}})
        for i in range(n):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)))
            g.create_dataset("rewards", data=np.zeros(T))
            g.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.int64))
            g.create_dataset("obs/agentview_image", data=rng.integers(0, 255, (T, 20, 24, 3), dtype=np.uint8))
            g.create_dataset("obs/robot0_eef_pos", data=rng.standard_normal((T, 3)))
            g.create_dataset("obs/robot0_gripper_qpos", data=rng.standard_normal((T, 2)))
            g.create_dataset("obs/object", data=rng.standard_normal((T, 10)))
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_1", b"demo_2"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_3"]))
    return path


def test_robomimic_file_with_other_keys_imports_with_map_and_trains(tmp_path):
    src = _robomimic_like(tmp_path / "lift.hdf5")
    out = tmp_path / "lift.h5"
    one_line_error(runner.invoke(app, ["import", "robomimic", str(src), "--out", str(out)]),
                   "no key becomes 'robot_state'")
    res = runner.invoke(app, ["import", "robomimic", str(src), "--out", str(out), "--map", "agentview_image=rgb_front",
                              "--map", "obs/robot0_eef_pos+obs/robot0_gripper_qpos=robot_state"])
    assert res.exit_code == 0, res.output
    assert "left out (no --map names them): obs/object" in res.output
    with DemoDataset(out) as ds, h5py.File(src, "r") as f:
        assert ds.obs_shapes == {"rgb_front": (20, 24, 3), "robot_state": (5,)} and ds.action_dim == 7
        assert ds.split("valid") == ["demo_3"] and ds.task == "Lift"
        assert ds.env_args["type"] == 1 and ds.env_args["env_kwargs"] == {"control_freq": 20}
        ep = ds.read_episode("demo_2")
        g = f["data/demo_2"]
        assert np.array_equal(ep.obs["rgb_front"], g["obs/agentview_image"][()])
        assert np.array_equal(ep.obs["robot_state"],
                              np.concatenate([g["obs/robot0_eef_pos"][()], g["obs/robot0_gripper_qpos"][()]], 1).astype(np.float32))
        assert ep.dones.dtype == bool and ep.dones[-1] and not ep.dones[0]
    res = runner.invoke(app, ["train-expert", "--modality", "rgb", "--data", str(out), "--size", "tiny", "--steps", "1",
                              "--batch-size", "4", "--out", str(tmp_path / "rgb.st"), "--quiet", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    from consensus_cli.policy.expert_file import load_expert

    expert = load_expert(tmp_path / "rgb.st").expert  # the robot state's width and the action dim follow the data
    assert expert.obs_shapes["robot_state"] == (5,) and expert.cfg.action_dim == 7


def _replay_buffer(path, ends=(6, 13, 19, 26), seed=0):
    """A replay buffer as the paper's (Diffusion Policy's) datasets lay it out, written by zarr in the v2 format."""
    rng = np.random.default_rng(seed)
    N = ends[-1]
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    arrays = {"img": rng.uniform(0, 255, (N, 16, 16, 3)).astype(np.float32),  # pusht keeps float 0..255 images
              "state": rng.standard_normal((N, 5)).astype(np.float32),
              "action": rng.standard_normal((N, 2)).astype(np.float32),
              "keypoint": rng.standard_normal((N, 9, 2)).astype(np.float32),
              "tactile": rng.uniform(0, 1, (N, 48)).astype(np.float32)}
    for k, v in arrays.items():
        data.create_array(k, shape=v.shape, dtype=v.dtype, chunks=(8,) + v.shape[1:])[:] = v
    meta.create_array("episode_ends", shape=(len(ends),), dtype=np.int64)[:] = np.array(ends)
    return arrays


def test_zarr_replay_buffer_imports_with_map_and_trains(tmp_path):
    src = tmp_path / "pusht_replay.zarr"
    arrays = _replay_buffer(src)
    out = tmp_path / "pusht.h5"
    res = runner.invoke(app, ["import", "zarr", str(src), "--out", str(out), "--map", "state=robot_state",
                              "--map", "keypoint=features_keypoint", "--map", "data/tactile=tactile_pad:6x8",
                              "--valid-fraction", "0.25"])
    assert res.exit_code == 0, res.output
    with DemoDataset(out) as ds:
        assert ds.demo_names == ["demo_0", "demo_1", "demo_2", "demo_3"] and len(ds.split("valid")) == 1
        assert ds.obs_shapes == {"rgb_image": (16, 16, 3), "robot_state": (5,), "features_keypoint": (9, 2),
                                 "tactile_pad": (6, 8)}
        ep = ds.read_episode("demo_1")
        assert np.array_equal(ep.actions, arrays["action"][6:13])
        assert np.array_equal(ep.obs["rgb_image"], np.rint(arrays["img"][6:13]).astype(np.uint8))
        assert np.array_equal(ep.obs["tactile_pad"], arrays["tactile"][6:13].reshape(7, 6, 8))
        assert ds.env_args["consensus_import"]["format"] == "diffusion-policy-zarr" and ds.env_args["type"] == 2
    res = runner.invoke(app, ["train-expert", "--modality", "tactile", "--data", str(out), "--size", "tiny", "--steps",
                              "1", "--batch-size", "4", "--out", str(tmp_path / "tac.st"), "--quiet", "--device", "cpu"])
    assert res.exit_code == 0, res.output


def test_zarr_import_one_line_errors(tmp_path):
    src = tmp_path / "r.zarr"
    _replay_buffer(src)
    out = str(tmp_path / "o.h5")
    one_line_error(runner.invoke(app, ["import", "zarr", str(src), "--out", out, "--map", "nope=robot_state"]),
                   "has no key 'nope'")
    one_line_error(runner.invoke(app, ["import", "zarr", str(src), "--out", out, "--map", "state=joints"]),
                   "'joints' is not a key this package reads")
    one_line_error(runner.invoke(app, ["import", "zarr", str(src), "--out", out, "--map", "state=robot_state",
                                       "--map", "tactile=tactile_pad"]), "add the pad's shape")
    one_line_error(runner.invoke(app, ["import", "zarr", str(src), "--out", out, "--map", "state=robot_state",
                                       "--map", "img+state=features_x"]), "only per-step vectors")
    one_line_error(runner.invoke(app, ["import", "zarr", str(tmp_path / "missing.zarr"), "--out", out]), "does not exist")
    one_line_error(runner.invoke(app, ["import", "lerobot", str(tmp_path), "--out", out]), "meta/info.json")
    assert not (tmp_path / "o.h5").exists()


def test_zarr_zip_store_reads_like_the_folder(tmp_path):
    arrays = _replay_buffer(tmp_path / "r.zarr")
    zipped = tmp_path / "r.zarr.zip"
    import zipfile

    with zipfile.ZipFile(zipped, "w") as z:  # how Diffusion Policy ships its zipped buffers: the store's files
        for p in sorted((tmp_path / "r.zarr").rglob("*")):
            if p.is_file():
                z.write(p, p.relative_to(tmp_path / "r.zarr").as_posix())
    from consensus_cli.data.interop.zarr_replay import import_zarr

    s = import_zarr(zipped, tmp_path / "z.h5", ["state=robot_state"])
    assert s["episodes"] == 4 and s["task"] == "r" and "data/keypoint" in s["left_out"]
    with DemoDataset(tmp_path / "z.h5") as ds:
        assert np.array_equal(ds.read_episode("demo_3").obs["robot_state"], arrays["state"][19:26])


@pytest.mark.parametrize("spec, message", [
    ("a", "write SRC=OUR"), ("=rgb_x", "name the source"), ("a=rgb_", "not a key"), ("a+a=robot_state", "twice"),
    ("a=tactile_l:0x3", "sizes joined by 'x'"), ("a=cameras", "not a key")])
def test_map_specs_refused_with_a_reason(spec, message):
    with pytest.raises(ConsensusError, match=message):
        parse_map(spec)


def test_map_errors_name_the_maps_parameter_in_python_and_the_map_flag_on_the_cli(tmp_path):
    from consensus_cli.data.interop.zarr_replay import import_zarr

    src = tmp_path / "r.zarr"
    _replay_buffer(src)
    for maps, msg in ((["state"], "maps 'state': write SRC=OUR"),
                      (["state=robot_state", "keypoint=robot_state"],
                       "maps 'state=robot_state' and maps 'keypoint=robot_state' both write 'robot_state': keep one"),
                      (["nope=robot_state"], "maps 'nope=robot_state': "),
                      ([], "pass maps SRC=robot_state (e.g. maps observation.state=robot_state;")):
        with pytest.raises(ConsensusError) as e:
            import_zarr(src, tmp_path / "o.h5", maps)
        assert msg in str(e.value) and "--map" not in str(e.value), str(e.value)
        res = runner.invoke(app, ["import", "zarr", str(src), "--out", str(tmp_path / "o.h5"),
                                  *[a for m in maps for a in ("--map", m)]])
        one_line_error(res, msg.replace("maps ", "--map "))
    assert not (tmp_path / "o.h5").exists()


def test_map_spec_parses_joins_and_reshapes():
    m = parse_map("obs/a+obs/b=robot_state")
    assert m.sources == ("obs/a", "obs/b") and m.target == "robot_state" and m.shape is None
    assert parse_map("t=tactile_left:12x32").shape == (12, 32) and parse_map("t=tactile_left:12x32").spec == "t=tactile_left:12x32"


def test_video_writer_lossless_exact_and_browser_codec(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (17, 23, 3), dtype=np.uint8) for _ in range(5)]  # odd sizes
    assert write_mp4(tmp_path / "x.mp4", frames, 10, lossless=True, keep_size=True) == "libx264rgb"
    back, fps = read_mp4(tmp_path / "x.mp4")
    assert fps == 10 and np.array_equal(back, np.stack(frames))
    codec = write_mp4(tmp_path / "y.mp4", frames, 10)  # padded to even for yuv420p
    assert codec in ("libx264", "libopenh264", "libvpx-vp9", "libsvtav1", "libaom-av1")
    back, _ = read_mp4(tmp_path / "y.mp4")
    assert back.shape == (5, 18, 24, 3)
    with pytest.raises(ConsensusError, match="one size"):
        write_mp4(tmp_path / "z.mp4", [frames[0], frames[0][:16]], 10)
    assert not (tmp_path / "z.mp4").exists()


def test_rollout_video_uses_the_shared_writer(tmp_path):
    from consensus_cli.evaluation.rollout import write_video

    frames = [[np.full((32, 48, 3), 40 * i, np.uint8) for i in range(4)], [np.full((32, 48, 3), 200, np.uint8)]]
    write_video(tmp_path / "v.mp4", frames, fps=10)
    with av.open(str(tmp_path / "v.mp4")) as c:
        s = c.streams.video[0]
        assert s.codec_context.name in ("h264", "vp9", "av1") and s.frames in (0, 5)
    back, _ = read_mp4(tmp_path / "v.mp4")
    assert back.shape == (5, 32, 48, 3) and np.abs(back.astype(int)[4] - 200).mean() < 3


def test_written_datasets_carry_robomimic_env_type(ours):
    with h5py.File(ours, "r") as f:
        assert json.loads(f["data"].attrs["env_args"])["type"] == 2  # EnvType.GYM_TYPE


def test_import_refuses_an_existing_output_without_force(ours, tmp_path):
    lr = tmp_path / "lr"
    assert runner.invoke(app, ["export", "lerobot", str(ours), "-o", str(lr), "--lossless"]).exit_code == 0
    dst = tmp_path / "back.h5"
    dst.write_bytes(b"keep me")
    one_line_error(runner.invoke(app, ["import", "lerobot", str(lr), "-o", str(dst)]), "already exists")
    assert dst.read_bytes() == b"keep me"
    res = runner.invoke(app, ["import", "lerobot", str(lr), "-o", str(dst), "--force"])
    assert res.exit_code == 0, res.output
    assert dst.read_bytes()[:8] == b"\x89HDF\r\n\x1a\n"
