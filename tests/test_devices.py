"""--device and --precision: one device helper (consensus_cli/devices.py), one clear line where the machine lacks
what was asked for, the DataLoader path gives the batches the in-process path gives, the optimizer state resumes
on the parameters' device; GPU runs (bf16, fp16, resume) where a GPU is visible, skipped elsewhere."""

import pytest
import torch
from typer.testing import CliRunner

from consensus_cli.cli.app import app
from consensus_cli.devices import resolve_device, resolve_precision
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.training.trainer import TrainConfig

runner = CliRunner()
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without CUDA")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def one_line_error(args, pattern):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert res.exit_code != 0
    lines = [l for l in res.output.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.output
    assert pattern in lines[0], lines[0]


def test_resolve_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    auto = resolve_device("auto")
    assert auto.type == ("cuda" if torch.cuda.is_available() else "mps" if torch.backends.mps.is_available() else "cpu")
    for bad, msg in (("tpu", "unknown --device 'tpu'"), ("cuda:x", "cuda or cuda:N"), ("cuda:-1", "cuda or cuda:N")):
        with pytest.raises(ConsensusError, match=msg):
            resolve_device(bad)


def test_missing_cuda_and_bad_index_are_one_line(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConsensusError) as e:
        resolve_device("cuda")
    assert str(e.value) == ("--device cuda: no CUDA device is visible (torch.cuda.is_available() is False); "
                            "use --device cpu or auto")
    with pytest.raises(ConsensusError, match="no CUDA device is visible"):
        resolve_device("cuda:0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(ConsensusError, match=r"shows 2 CUDA devices \(cuda:0 .. cuda:1\); pick one"):
        resolve_device("cuda:2")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(ConsensusError, match="no Apple GPU"):
        resolve_device("mps")


def test_precision_is_gpu_mixed_precision():
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu).dtype is None and resolve_precision(None, cpu).grad_scaler() is None
    for p in ("fp16", "bf16"):
        with pytest.raises(ConsensusError, match=f"--precision {p} is GPU mixed precision.*use --precision fp32"):
            resolve_precision(p, cpu)
    with pytest.raises(ConsensusError, match="unknown --precision 'int8'"):
        resolve_precision("int8", cpu)
    cuda = resolve_precision("fp16", "cuda:0") if torch.cuda.is_available() else None
    if cuda is not None:
        assert cuda.dtype == torch.float16 and cuda.needs_grad_scaler


def test_train_config_resolves_the_device():
    cfg = TrainConfig(device="auto")
    cfg.check()
    assert cfg.device == str(resolve_device("auto"))
    with pytest.raises(ConsensusError, match="unknown --device"):
        TrainConfig(device="gpu").check()


@no_cuda
def test_cli_device_cuda_without_cuda_is_one_line(tmp_path):
    """No data is read: the device is checked first (the dataset does not even exist)."""
    data = tmp_path / "missing.h5"
    msg = "--device cuda: no CUDA device is visible (torch.cuda.is_available() is False); use --device cpu or auto"
    one_line_error(["train-expert", "--modality", "features", "--data", data, "--device", "cuda"], msg)
    one_line_error(["train", "--modalities", "features", "--data", data, "--device", "cuda"], msg)
    one_line_error(["compose", tmp_path / "a.st", "--router", "learned", "--data", data, "--device", "cuda"], msg)
    one_line_error(["train-expert", "--modality", "features", "--data", data, "--device", "cuda:1"], "no CUDA device")
    one_line_error(["train-expert", "--modality", "features", "--data", data, "--device", "tpu"], "unknown --device 'tpu'")
    one_line_error(["train-expert", "--modality", "features", "--data", data, "--precision", "fp16", "--device", "cpu"],
                   "--precision fp16 is GPU mixed precision")


def test_dataloader_workers_give_the_in_process_batches(split_data, tmp_path, one_thread):
    """The GPU's batch path (DataLoader worker processes) on the CPU: the same batches in the same order as the
    helper thread, so the same expert byte for byte, and a resume from its state lands on the same weights."""
    from consensus_cli.training.train_expert import train_expert

    kw = dict(size="tiny", obs_keys=["features_a"], show_progress=False)
    cfg = lambda **k: TrainConfig(steps=8, batch_size=16, seed=2, val_every=4, **k)
    train_expert(split_data, "features", tmp_path / "thread.st", train_cfg=cfg(), **kw)
    train_expert(split_data, "features", tmp_path / "workers.st", train_cfg=cfg(loader_workers=2), **kw)
    assert (tmp_path / "thread.st").read_bytes() == (tmp_path / "workers.st").read_bytes()
    train_expert(split_data, "features", tmp_path / "part.st", train_cfg=cfg(loader_workers=1, stop_after=4), **kw)
    train_expert(split_data, "features", tmp_path / "part.st", train_cfg=cfg(loader_workers=1), resume=True, **kw)
    a, b = load_expert(tmp_path / "thread.st").expert, load_expert(tmp_path / "part.st").expert
    for v1, v2 in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.allclose(v1, v2, atol=1e-6)


def test_optimizer_state_is_restored_onto_the_parameters_device_and_dtype():
    from consensus_cli.training.trainer import _flat_optimizer_state, _load_optimizer_state

    dev = resolve_device("auto")
    p = torch.nn.Parameter(torch.randn(3, device=dev))
    opt = torch.optim.AdamW([p], foreach=True)
    p.grad = torch.ones_like(p)
    opt.step()
    saved = {k: v.cpu().double() if k.endswith("avg") else v.cpu() for k, v in _flat_optimizer_state(opt, [p]).items()}
    fresh = torch.optim.AdamW([p], foreach=True)
    _load_optimizer_state(fresh, [p], saved)
    st = fresh.state[p]
    assert st["exp_avg"].device == p.device and st["exp_avg"].dtype == p.dtype
    assert st["step"].device.type == "cpu" and float(st["step"]) == 1.0
    fresh.step()  # and it steps


def _gpu_run(split_data, tmp_path, precision):
    from consensus_cli.training.train_expert import train_expert

    kw = dict(size="tiny", obs_keys=["features_a"], show_progress=False)
    cfg = lambda **k: TrainConfig(steps=12, batch_size=32, seed=0, val_every=6, device="cuda", precision=precision, **k)
    _, full = train_expert(split_data, "features", tmp_path / f"{precision}_full.st", train_cfg=cfg(), **kw)
    train_expert(split_data, "features", tmp_path / f"{precision}.st", train_cfg=cfg(stop_after=6), **kw)
    _, resumed = train_expert(split_data, "features", tmp_path / f"{precision}.st", train_cfg=cfg(), resume=True, **kw)
    assert resumed.steps == 12 and full.val_loss < full.history[0]["val_loss"]
    a, b = load_expert(tmp_path / f"{precision}_full.st").expert, load_expert(tmp_path / f"{precision}.st").expert
    worst = max(float((v1 - v2).abs().max()) for v1, v2 in zip(a.state_dict().values(), b.state_dict().values()))
    assert worst < 1e-2, worst  # GPU kernels need not be bitwise deterministic: close, not equal
    return full, resumed


@needs_cuda
def test_tiny_expert_trains_and_resumes_on_cuda_in_bf16(split_data, tmp_path):
    if not torch.cuda.is_bf16_supported():
        pytest.skip("this GPU has no bf16")
    _gpu_run(split_data, tmp_path, "bf16")


@needs_cuda
def test_tiny_expert_trains_and_resumes_on_cuda_in_fp16_with_grad_scaling(split_data, tmp_path):
    _gpu_run(split_data, tmp_path, "fp16")


@needs_cuda
def test_cli_trains_on_auto_gpu_with_pinned_dataloader(split_data, tmp_path):
    res = runner.invoke(app, ["train-expert", "--modality", "features", "--obs-keys", "features_a", "--data",
                              str(split_data), "--out", str(tmp_path / "g.st"), "--size", "tiny", "--steps", "4",
                              "--batch-size", "16", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "on cuda:" in " ".join(res.output.split())
