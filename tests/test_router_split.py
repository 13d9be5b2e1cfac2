"""A router that fits on windows its frozen experts never trained on: the dataset holds some training demos out
(mask/train_router, chosen at collection), expert training leaves them out, router fitting uses them."""

from __future__ import annotations

import h5py
import pytest
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.data.dataset import DemoDataset, write_dataset
from consensus_cli.data.synthetic import SyntheticConfig, make_synthetic_episodes
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.training.train_composed import train_router
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig

CFG = SyntheticConfig(sources={"features_a": "a", "features_b": "b"}, mode="split", n_demos=20, length=16)


def _write(path, router_fraction=0.0):
    write_dataset(path, make_synthetic_episodes(CFG, 0), task="synthetic-split", env_args={"synthetic": True},
                  seed=0, router_fraction=router_fraction)
    return path


def test_the_router_split_is_disjoint_from_the_experts_and_leaves_validation_alone(tmp_path):
    plain, held = _write(tmp_path / "plain.h5"), _write(tmp_path / "held.h5", 0.25)
    with DemoDataset(plain) as a, DemoDataset(held) as b:
        assert not a.has_router_split and a.training_demos("experts") == a.split("train")
        assert b.split("valid") == a.split("valid") and b.split("train") == a.split("train")
        experts, router = b.training_demos("experts"), b.training_demos("router")
        assert set(experts) | set(router) == set(b.split("train")) and not set(experts) & set(router)
        assert len(router) == round(0.25 * len(b.split("train"))) and b.training_demos("all") == b.split("train")
        assert a.training_demos("router") == a.split("train")  # without a split: every training demo
    with h5py.File(plain) as f:
        assert "train_router" not in f["mask"]
    with pytest.raises(ConsensusError, match="router_fraction must be in"):
        _write(tmp_path / "bad.h5", 1.0)


def test_a_split_naming_a_demo_outside_the_training_demos_is_one_line(tmp_path):
    p = _write(tmp_path / "held.h5", 0.25)
    with h5py.File(p, "r+") as f:
        valid = f["mask/valid"][()]
        del f["mask/train_router"]
        f.create_dataset("mask/train_router", data=valid[:1])
    with DemoDataset(p) as ds, pytest.raises(ConsensusError, match="mask/train_router.*not a training demo"):
        ds.training_demos("experts")


def test_experts_leave_the_held_out_demos_to_the_router(tmp_path):
    p = _write(tmp_path / "held.h5", 0.25)
    with DemoDataset(p) as ds:
        n_train, n_router = len(ds.split("train")), len(ds.split("train_router"))
    cfg = TrainConfig(steps=3, batch_size=8, seed=0)
    paths = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.st"
        train_expert(p, "features", out, size="tiny", obs_keys=[f"features_{name}"], num_subpolicies=1,
                     train_cfg=cfg, show_progress=False)
        assert load_expert(out).provenance["training_demos"] == {"windows": "experts", "n": n_train - n_router}
        paths.append(out)
    from consensus_cli.policy.router import load_router

    files, _, _ = train_router(paths, p, tmp_path / "r.router.st", train_cfg=cfg, show_progress=False)
    _, meta = load_router(tmp_path / "r.router.st", files)
    assert meta["provenance"]["training_demos"] == {"windows": "router", "n": n_router}
    train_router(paths, p, tmp_path / "all.router.st", train_cfg=cfg, show_progress=False, windows="all")
    _, meta = load_router(tmp_path / "all.router.st", files)
    assert meta["provenance"]["training_demos"] == {"windows": "all", "n": n_train}


def test_collect_refuses_an_impossible_router_fraction_before_collecting(tmp_path):
    res = CliRunner().invoke(app, ["collect", "-n", "1", "--router-fraction", "1.5", "-o", str(tmp_path / "d.h5")])
    one_line_error(res, "--router-fraction must be in [0, 1), got 1.5")
    assert not (tmp_path / "d.h5").exists()


def test_the_router_split_is_part_of_the_collect_section():
    import tomllib
    from pathlib import Path

    from consensus_cli.experiments.pipeline import build_steps
    from consensus_cli.experiments.recipe import parse_recipe

    doc = tomllib.loads((Path(__file__).resolve().parent.parent / "recipes" / "mini.toml").read_text())
    collect = next(s for s in build_steps(parse_recipe(doc)) if s.id == "collect")
    assert collect.section["router_fraction"] == 0.0
    doc["collect"]["router_fraction"] = 0.25
    collect = next(s for s in build_steps(parse_recipe(doc)) if s.id == "collect")
    assert collect.section["router_fraction"] == 0.25 and collect.kwargs["spec"].router_fraction == 0.25


def test_a_fusion_baseline_trains_on_every_training_demo(tmp_path):
    """It has no router to hand the held-out demos to: the same demonstrations as the composition as a whole."""
    p = _write(tmp_path / "held.h5", 0.25)
    with DemoDataset(p) as ds:
        n_train = len(ds.split("train"))
    out = tmp_path / "cat.st"
    train_expert(p, "features+features", out, size="tiny", fusion="concat", obs_keys=["features_a", "features_b"],
                 train_cfg=TrainConfig(steps=2, batch_size=8, seed=0), show_progress=False)
    assert load_expert(out).provenance["training_demos"] == {"windows": "all", "n": n_train}
