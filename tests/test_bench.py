"""consensus bench: the training-throughput timing runs the real training step and refuses bad options."""

import pytest

from consensus_cli.errors import ConsensusError
from consensus_cli.evaluation.bench import time_training


def test_training_throughput_times_a_real_step():
    res = time_training(("tactile",), size="tiny", batch_size=2, steps=1)
    t = res["tactile"]
    assert t["samples_per_s"] > 0 and t["median_s_per_step"] > 0
    assert (t["size"], t["K"], t["batch_size"]) == ("tiny", 2, 2)


@pytest.mark.parametrize("kw, word", [({"modalities": ("sonar",)}, "^modalities: .*sonar"),
                                      ({"steps": 0}, "^steps and batch_size must be >= 1, got 0 and 2")])
def test_training_throughput_rejects_bad_options(kw, word):
    with pytest.raises(ConsensusError, match=word):
        time_training(**{"modalities": ("tactile",), "size": "tiny", "batch_size": 2, "steps": 1, **kw})


def test_bench_errors_name_the_parameter_or_the_flag_the_caller_passes():
    """From Python the parameter (threads); with the CLI's flag spelling, the flag (--threads), as the bench
    command passes it; run_bench hands time_training its own names (train_steps, or --train-steps)."""
    from consensus_cli.evaluation.bench import run_bench

    flag = lambda key: "--" + key.replace("_", "-")  # noqa: E731 (cli.common.flag, without importing the CLI)
    for kw, msg in (({}, "threads must be >= 1, got -1"), ({"name": flag}, "--threads must be >= 1, got -1")):
        with pytest.raises(ConsensusError) as e:
            run_bench(threads=-1, **kw)
        assert str(e.value) == msg
    with pytest.raises(ConsensusError, match="^give both policy .* and single"):
        run_bench(policy="p.json")
    with pytest.raises(ConsensusError, match="^--train-steps and --train-batch-size must be >= 1"):
        time_training(("tactile",), size="tiny", batch_size=2, steps=0, name=lambda key: flag("train_" + key))


def test_bench_reports_every_ratio_in_one_run(tmp_path):
    """One bench run times the single expert, the composed policy on both paths and DDPM against DDIM, on tiny
    randomly initialised experts, and compares against a baseline file; no timing is asserted, only the report."""
    import json

    from consensus_cli.evaluation.bench import run_bench

    res = run_bench(env_steps=3, repeats=1, train_steps=0, size="tiny", threads=1, ddpm_repeats=1)
    assert set(res["chunks"]) == {"single", "composed", "composed_reference", "composed_ddpm"}
    assert res["chunks"]["composed_reference"]["path"] == "reference" and res["chunks"]["composed"]["path"] == "stacked"
    assert res["chunks"]["composed_ddpm"]["sampler"] == "ddpm 100"
    assert res["ratios"]["subpolicies_composed_vs_single"] == 2.0
    assert res["realtime"]["robot_s_per_chunk"] == 0.8 and res["realtime"]["factor"] > 0
    base = tmp_path / "old.json"
    base.write_text(json.dumps({"chunks": {"composed": {"median_s_per_chunk": 1.0}}, "env": {"steps_per_s": 10.0}}))
    again = run_bench(env_steps=3, repeats=1, train_steps=0, size="tiny", threads=1, ddpm_repeats=0,
                      baseline=json.loads(base.read_text()))
    assert set(again["vs_baseline"]) == {"composed_speedup", "env_steps_per_s_ratio"}
    with pytest.raises(ConsensusError, match="^the baseline file is not a `consensus bench --out` result"):
        run_bench(env_steps=3, repeats=1, train_steps=0, size="tiny", threads=1, ddpm_repeats=0,
                  baseline={"chunks": {"composed": {"median_s_per_chunk": "fast"}}})
