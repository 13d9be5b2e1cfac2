"""Sharded evaluation: `rollout --shard I/N` and `importance --shard I/N` run a block of the seeds, `merge` joins
the shards into the very bytes one unsharded run writes, and refuses shards that are not one run's; `--device`
on the evaluation commands (one line where the device is missing; a CUDA run where there is a GPU)."""

import json
import re

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from conftest import one_line_error

from consensus_cli.cli.app import app
from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.shards import Shard, parse_shard, shard_out, shard_seeds

runner = CliRunner()
LIMIT = "1.2"  # --time-limit: 12 control steps, two chunks of 8 actions
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return res


def ok(*args):
    res = run(*args)
    assert res.exit_code == 0, res.output
    return res




@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Untrained tiny rgb and tactile experts with the simulator's shapes, composed 0.5 / 0.5 with the gate,
    and the same experts composed 0.3 / 0.7 (another policy)."""
    from consensus_cli.evaluation.bench import build_default_policies
    from consensus_cli.policy.composed import SilenceGate
    from consensus_cli.policy.expert_file import load_expert
    from consensus_cli.policy.manifest import write_manifest

    d = tmp_path_factory.mktemp("shards")
    build_default_policies(d, "tiny", gate=SilenceGate())
    files = [load_expert(d / f"{m}.st") for m in ("rgb", "tactile")]
    write_manifest(d / "other.json", files, weights=[0.3, 0.7], gate=SilenceGate())
    return d


def test_shard_split_is_contiguous_and_covers_every_seed():
    for n_ep in (1, 5, 7, 12):
        for n in range(1, n_ep + 1):
            blocks = [shard_seeds(100, n_ep, Shard(i, n)) for i in range(n)]
            seeds = [s for first, k in blocks for s in range(first, first + k)]
            assert seeds == list(range(100, 100 + n_ep))
            assert max(k for _, k in blocks) - min(k for _, k in blocks) <= 1
    with pytest.raises(ConsensusError, match="leave shard 0 none"):
        shard_seeds(0, 3, Shard(0, 4))
    assert parse_shard("2/4") == Shard(2, 4) and parse_shard(None) is None
    for bad in ("4/4", "1/0", "a/b", "1", "-1/4"):
        with pytest.raises(ConsensusError, match="^shard "):  # the library names its parameter, not a flag
            parse_shard(bad)
        with pytest.raises(ConsensusError, match="^--shard "):  # the CLI passes its flags' spelling
            parse_shard(bad, name=lambda key: "--" + key)
    with pytest.raises(ConsensusError, match="^shard 0/4: 3 episodes leave shard 0 none"):
        shard_seeds(0, 3, Shard(0, 4))
    with pytest.raises(ConsensusError, match=re.escape("path ro_{shard}.json has {shard} in it but no shard was given")):
        shard_out("ro_{shard}.json", None)


def test_shard_errors_name_the_flags_on_the_cli(tmp_path, monkeypatch):
    """The library names its parameters (above); the commands pass their flags, so their lines name those."""
    for k in ("RANK", "WORLD_SIZE", "SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "SLURM_PROCID", "SLURM_NTASKS"):
        monkeypatch.delenv(k, raising=False)
    out = tmp_path / "r.json"
    one_line_error(run("rollout", "scripted", "--shard", "a/b", "--out", out), "--shard 'a/b': write I/N, shard I "
                   "(0-based) of N, e.g. --shard 0/4, or --shard auto")
    one_line_error(run("rollout", "scripted", "--shard", "auto", "--out", out), "; pass --shard I/N")
    one_line_error(run("rollout", "scripted", "--out", tmp_path / "r_{shard}.json"),
                   f"--out {tmp_path}/r_{{shard}}.json has {{shard}} in it but no --shard was given")
    one_line_error(run("rollout", "scripted", "-n", 2, "--shard", "0/3", "--out", out),
                   "--shard 0/3: 2 episodes leave shard 0 none; use at most 2 shards")
    (tmp_path / "p.json").write_text("{}")  # the shard is refused before the policy is read
    one_line_error(run("importance", tmp_path / "p.json", "-n", 2, "--shard", "0/3", "--out", tmp_path / "imp"),
                   "--shard 0/3: 2 episodes leave shard 0 none; use at most 2 shards")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]


def test_shard_auto_reads_the_launcher(monkeypatch, tmp_path):
    for k in ("RANK", "WORLD_SIZE", "SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "SLURM_ARRAY_TASK_MIN",
              "SLURM_PROCID", "SLURM_NTASKS"):
        monkeypatch.delenv(k, raising=False)
    with pytest.raises(ConsensusError, match="^shard auto: .*; pass shard I/N$"):
        parse_shard("auto")
    with pytest.raises(ConsensusError, match="^--shard auto: .*; pass --shard I/N$"):
        parse_shard("auto", name=lambda key: "--" + key)
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "5")
    monkeypatch.setenv("SLURM_ARRAY_TASK_MIN", "4")
    monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "3")
    assert parse_shard("auto") == Shard(1, 3)
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "4")
    assert parse_shard("auto") == Shard(2, 4)  # torchrun's variables first
    assert shard_out(tmp_path / "ro_{shard}.json", Shard(2, 4), auto=True) == tmp_path / "ro_2of4.json"
    with pytest.raises(ConsensusError, match="put {shard} in it"):
        shard_out(tmp_path / "ro.json", Shard(2, 4), auto=True)
    from consensus_cli.evaluation.shards import eval_device

    monkeypatch.setenv("LOCAL_RANK", "2")
    if not torch.cuda.is_available():
        assert str(eval_device("auto")) == "cpu"  # under torchrun on CPUs: every rank on the CPU
    with pytest.raises(ConsensusError, match="every process takes its own GPU"):
        eval_device("cuda:1")


def _rollout(policy, out, *extra):
    return ok("rollout", policy, "--episodes", 3, "--seed", 3000, "--time-limit", LIMIT, "--device", "cpu",
              "--out", out, *extra)


def test_sharded_rollouts_merged_are_the_unsharded_file_byte_for_byte(tiny, one_thread):
    d = tiny
    pol = d / "policy.json"
    _rollout(pol, d / "full.json")
    _rollout(pol, d / "ro_{shard}.json", "--shard", "0/2")  # seed 3000, serial
    _rollout(pol, d / "ro_{shard}.json", "--shard", "1/2", "--workers", 2)  # seeds 3001, 3002, lockstep
    full = json.loads((d / "full.json").read_text())
    s0, s1 = (json.loads((d / f"ro_{i}of2.json").read_text()) for i in range(2))
    assert s0["seeds"] == [3000, 3001] and s1["seeds"] == [3001, 3003]
    assert s1["shard"]["all_seeds"] == [3000, 3003] and s1["shard"]["index"] == 1 and s1["shard"]["count"] == 2
    assert "shard" not in full
    assert s0["per_episode"] + s1["per_episode"] == full["per_episode"]  # per seed: every field, every step
    assert all(e["steps"] == 12 for e in full["per_episode"])
    res = ok("merge", d / "ro_1of2.json", d / "ro_0of2.json", "--out", d / "merged.json")  # any order
    assert "3 episodes" in res.output
    assert (d / "merged.json").read_bytes() == (d / "full.json").read_bytes()

    # one shard of one: the unsharded file too
    _rollout(pol, d / "one.json", "--shard", "0/1")
    ok("merge", d / "one.json", "--out", d / "merged1.json")
    assert (d / "merged1.json").read_bytes() == (d / "full.json").read_bytes()

    # refusals: missing, duplicate, not a shard, another policy, another seed list, mixed kinds
    one_line_error(run("merge", d / "ro_0of2.json", "--out", d / "x.json"), "shard 1/2 missing")
    one_line_error(run("merge", d / "ro_0of2.json", d / "ro_0of2.json", "--out", d / "x.json"), "given twice")
    one_line_error(run("merge", d / "full.json", d / "ro_1of2.json", "--out", d / "x.json"), "not a rollout shard")
    ok("rollout", d / "other.json", "--episodes", 3, "--seed", 3000, "--time-limit", LIMIT, "--device", "cpu",
       "--shard", "0/2", "--out", d / "other_0.json")
    one_line_error(run("merge", d / "other_0.json", d / "ro_1of2.json", "--out", d / "x.json"),
                   "shards of different runs (policy")
    ok("rollout", pol, "--episodes", 4, "--seed", 3000, "--time-limit", LIMIT, "--device", "cpu",
       "--shard", "0/2", "--out", d / "four_0.json")
    one_line_error(run("merge", d / "four_0.json", d / "ro_1of2.json", "--out", d / "x.json"),
                   "shards of different runs (seed list")
    one_line_error(run("merge", d / "ro_0of2.json", d, "--out", d / "x.json"), "not both")
    assert not (d / "x.json").exists()
    # a shard that cannot reproduce its part, and a shard with no seeds
    one_line_error(run("rollout", pol, "--episodes", 3, "--shard", "0/2", "-p", "reposition"), "reposition")
    one_line_error(run("rollout", pol, "--episodes", 2, "--shard", "0/3"), "leave shard 0 none")


def test_sharded_importance_merged_is_the_unsharded_folder(tiny, one_thread):
    d = tiny
    base = ("importance", d / "policy.json", "--episodes", 3, "--seed", 5200, "--stride", 3, "--max-steps", 7,
            "--device", "cpu")
    ok(*base, "--out", d / "imp_full")
    ok(*base, "--shard", "0/2", "--out", d / "imp_{shard}")
    ok(*base, "--shard", "1/2", "--workers", 2, "--out", d / "imp_{shard}")
    shard1 = json.loads((d / "imp_1of2" / "importance.json").read_text())
    assert shard1["shard"]["seeds"] == [5201, 5203] and shard1["config"]["episodes"] == 3
    full_rows = (d / "imp_full" / "importance.csv").read_text().splitlines()
    rows0 = (d / "imp_0of2" / "importance.csv").read_text().splitlines()
    rows1 = (d / "imp_1of2" / "importance.csv").read_text().splitlines()
    assert rows0[0] == rows1[0] == full_rows[0] and rows0[1:] + rows1[1:] == full_rows[1:]  # per episode, per row
    ok("merge", d / "imp_1of2", d / "imp_0of2", "--out", d / "imp_merged")
    for f in ("importance.csv", "importance.json", "importance.png"):
        assert (d / "imp_merged" / f).read_bytes() == (d / "imp_full" / f).read_bytes(), f
    one_line_error(run("merge", d / "imp_0of2", "--out", d / "imp_x"), "shard 1/2 missing")
    one_line_error(run("merge", d / "imp_0of2", d / "imp_0of2", "--out", d / "imp_x"), "given twice")
    one_line_error(run("merge", d / "imp_full", d / "imp_1of2", "--out", d / "imp_x"), "not an importance shard")
    ok("importance", d / "policy.json", "--episodes", 3, "--seed", 5200, "--stride", 2, "--max-steps", 7,
       "--device", "cpu", "--shard", "0/2", "--out", d / "imp_stride2")
    one_line_error(run("merge", d / "imp_stride2", d / "imp_1of2", "--out", d / "imp_x"),
                   "shards of different runs (config")
    assert not (d / "imp_x").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_device_cuda_without_cuda_is_one_line(tiny):
    for cmd in (("rollout", tiny / "policy.json"), ("importance", tiny / "policy.json"),
                ("offline-eval", tiny / "policy.json")):
        for dev in ("cuda", "cuda:1"):
            one_line_error(run(*cmd, "--device", dev), f"--device {dev}: no CUDA device is visible")
    one_line_error(run("rollout", tiny / "policy.json", "--device", "tpu"), "unknown --device 'tpu'")
    one_line_error(run("bench", "--device", "cuda"), "--device cuda: no CUDA device is visible")
    one_line_error(run("merge", tiny / "policy.json", "--out", tiny / "x.json"), "not a rollout result")


@needs_cuda
def test_cuda_chunks_equal_cpu_within_tolerance_and_rollouts_run(tiny, one_thread):
    """The same sampler noise gives the same chunk on the GPU as on the CPU up to float rounding. Rollouts on the
    GPU draw their sampler noise from CUDA generators (ComposedPolicy.new_episode puts an episode's generator on
    the policy's device), which give other numbers than the CPU's for the same seed: a CUDA rollout is checked
    to run (serial and lockstep alike, bitwise) and to write the same kind of file, not to match the CPU's."""
    from consensus_cli.evaluation.bench import zero_history
    from consensus_cli.policy.composed import load_policy

    cpu, gpu = load_policy(tiny / "policy.json", "cpu"), load_policy(tiny / "policy.json", "cuda")
    hist = zero_history(cpu)
    noise = torch.randn(1, cpu.horizon, cpu.action_dim, generator=torch.Generator().manual_seed(0))
    a = cpu.predict_chunk(hist, noise=noise).actions  # DDIM eta 0: the first noise is all the randomness
    b = gpu.predict_chunk(hist, noise=noise).actions
    assert isinstance(b, np.ndarray) and b.shape == a.shape
    np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-3)
    d = tiny
    ok("rollout", d / "policy.json", "--episodes", 2, "--seed", 3000, "--time-limit", LIMIT, "--device", "cuda",
       "--out", d / "cuda_serial.json")
    ok("rollout", d / "policy.json", "--episodes", 2, "--seed", 3000, "--time-limit", LIMIT, "--device", "cuda",
       "--workers", 2, "--out", d / "cuda_lockstep.json")
    serial = json.loads((d / "cuda_serial.json").read_text())
    lock = json.loads((d / "cuda_lockstep.json").read_text())
    assert [e["seed"] for e in serial["per_episode"]] == [3000, 3001]
    assert serial["per_episode"] == lock["per_episode"]  # one device: lockstep equals serial
    ok("importance", d / "policy.json", "--episodes", 2, "--seed", 5200, "--stride", 3, "--max-steps", 7,
       "--device", "cuda", "--out", d / "imp_cuda")
    cpu_rows = (d / "imp_full" / "importance.csv").read_text().splitlines()[0] if (d / "imp_full").exists() else None
    gpu_rows = (d / "imp_cuda" / "importance.csv").read_text().splitlines()
    assert len(gpu_rows) == 1 + 2 * 3 and (cpu_rows is None or gpu_rows[0] == cpu_rows)


def test_recipe_device_key_reaches_every_network_step_and_not_the_keys():
    from consensus_cli.experiments.recipe import tomllib  # tomli on Python 3.10
    from pathlib import Path

    from consensus_cli.experiments.pipeline import build_steps
    from consensus_cli.experiments.recipe import parse_recipe
    from consensus_cli.experiments.recipe import section_hash

    doc = tomllib.loads((Path(__file__).parents[1] / "recipes" / "mini.toml").read_text())
    plain = build_steps(parse_recipe(doc, "mini.toml"))
    on_gpu = build_steps(parse_recipe({**doc, "device": "CUDA:1"}, "mini.toml"))  # parsed anywhere; resolved when run
    net_kinds = {"train", "router", "joint", "eval", "robust", "importance"}
    assert {s.kind for s in plain} & net_kinds
    for a, b in zip(plain, on_gpu):
        assert section_hash(a.section) == section_hash(b.section), a.id  # not part of a step's key
        if a.kind in net_kinds:
            assert a.kwargs["device"] == "auto" and b.kwargs["device"] == "cuda:1", a.id
        else:
            assert "device" not in a.kwargs
    with pytest.raises(ConsensusError, match="device must be auto, cpu, cuda, cuda:N or mps"):
        parse_recipe({**doc, "device": "gpu"}, "mini.toml")
