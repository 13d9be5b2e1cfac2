"""`consensus pack`: manifests and their files copied into one folder, experts optionally stored as float16."""

from __future__ import annotations

import json

import numpy as np
import torch
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.data.dataset import DemoDataset
from consensus_cli.fileio import sha256_file
from consensus_cli.policy.checkpoint import EXPERT_KIND, load_tensors
from consensus_cli.policy.composed import load_policy
from consensus_cli.policy.pack import pack
from consensus_cli.training.compose import compose
from consensus_cli.training.trainer import TrainConfig
from tests.conftest import one_line_error, write_tiny_experts

runner = CliRunner()


def _obs(d, n=3):
    with DemoDataset(d / "demos.h5") as ds:
        ep = ds.read_episodes("train")[0]
    return {k: np.stack([v[i:i + 2] for i in range(n)]).astype(np.float32) for k, v in ep.obs.items()}


def _chunk(policy, obs):
    return policy.predict_chunk(obs, generator=torch.Generator().manual_seed(0)).actions


def _setup(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_tiny_experts(src)
    compose([src / "a.st", src / "b.st"], src / "equal.json", weights="0.5,0.5")
    compose([src / "a.st", src / "b.st"], src / "learned.json", router="learned", data=src / "demos.h5",
            train_cfg=TrainConfig(steps=3, batch_size=8, seed=0))
    return src


def test_packed_policies_act_as_the_originals(tmp_path):
    src = _setup(tmp_path)
    before = {p.name: sha256_file(p) for p in src.iterdir() if p.is_file()}
    obs = _obs(src)
    got = {}
    for storage in ("fp32", "fp16"):
        res = pack([src / "equal.json", src / "learned.json"], tmp_path / storage, storage=storage)
        names = sorted(p.name for p in (tmp_path / storage).iterdir())
        # the experts both manifests name are written once; the router is re-tied to the packed experts
        assert names == ["a.st", "b.st", "equal.json", "learned.json", "learned.router.st"], names
        assert len(res.manifests) == 2 and res.total_bytes > 0
        for name in ("equal.json", "learned.json"):
            got[storage, name] = _chunk(load_policy(tmp_path / storage / name), obs)  # every hash checks
    assert {p.name: sha256_file(p) for p in src.iterdir() if p.is_file()} == before  # the sources are untouched
    for name in ("equal.json", "learned.json"):
        want = _chunk(load_policy(src / name), obs)
        assert np.array_equal(got["fp32", name], want)  # fp32: the very same policy
        assert np.abs(got["fp16", name] - want).max() < 0.05  # fp16: rounded weights, close actions
        assert not np.array_equal(got["fp16", name], want)
    tensors, meta = load_tensors(tmp_path / "fp16" / "a.st", EXPERT_KIND)
    halves = {k for k, v in tensors.items() if v.dtype == torch.float16}
    assert halves and all("normalizer" not in k for k in halves)  # weights halved, statistics kept in fp32
    assert meta["provenance"]["storage"] == "fp16"
    assert meta["provenance"]["packed_from"] == json.loads((src / "equal.json").read_text())["experts"][0]["sha256"]
    assert (tmp_path / "fp16" / "a.st").stat().st_size < 0.6 * (src / "a.st").stat().st_size


def test_packing_is_deterministic_and_the_cli_refuses_to_overwrite(tmp_path):
    src = _setup(tmp_path)
    args = ["pack", str(src / "equal.json"), str(src / "learned.json"), "-o", str(tmp_path / "p")]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    first = {p.name: sha256_file(p) for p in (tmp_path / "p").iterdir()}
    one_line_error(runner.invoke(app, args), "already exists")
    res = runner.invoke(app, args + ["--force"])
    assert res.exit_code == 0, res.output
    assert {p.name: sha256_file(p) for p in (tmp_path / "p").iterdir()} == first
    res = runner.invoke(app, ["pack", str(src / "equal.json"), "-o", str(tmp_path / "q"), "--storage", "int4"])
    assert res.exit_code == 2 and "fp16" in res.output  # a usage error listing the choices
    (src / "a.st").write_bytes(b"damaged")  # a manifest whose expert changed: refused before anything is written
    one_line_error(runner.invoke(app, ["pack", str(src / "equal.json"), "-o", str(tmp_path / "r")]), "a.st")
    assert not (tmp_path / "r").exists()
