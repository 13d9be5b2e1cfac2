"""Perturbation importance measures what the policy actually uses."""

import numpy as np
import pytest

from consensus_cli.data.dataset import write_dataset
from consensus_cli.evaluation.importance import ImportanceConfig, run_importance
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.policy.manifest import write_manifest
from consensus_cli.sim.collect import collect_demos
from consensus_cli.training.train_expert import train_expert
from consensus_cli.training.trainer import TrainConfig


@pytest.fixture(scope="module")
def marker_experts(tmp_path_factory):
    d = tmp_path_factory.mktemp("imp")
    res = collect_demos("occluded_marker", 2, seed=0)
    write_dataset(d / "demos.h5", res.episodes, task="occluded_marker", env_args=res.env_args, seed=0)
    paths = {}
    for m in ("rgb", "tactile"):
        paths[m] = d / f"{m}.st"
        train_expert(d / "demos.h5", m, paths[m], size="tiny", num_subpolicies=1,
                     train_cfg=TrainConfig(steps=3, batch_size=8), show_progress=False)
    return d, paths


def test_importance_is_zero_for_a_modality_the_policy_gives_no_weight(marker_experts):
    d, paths = marker_experts
    experts = [load_expert(paths["rgb"]), load_expert(paths["tactile"])]
    write_manifest(d / "rgb_only.json", experts, weights=[1.0, 0.0])
    cfg = ImportanceConfig(noise_sigma=0.1, episodes=1, seed=5000, draws=2, stride=4, max_steps=12)
    summary = run_importance(d / "rgb_only.json", cfg=cfg, out_dir=d / "imp")
    rows = (d / "imp" / "importance.csv").read_text().splitlines()
    assert rows[0].startswith("episode,seed,step") and len(rows) == 1 + 3
    used = [float(r.split(",")[5]) for r in rows[1:]]  # importance_rgb
    unused = [float(r.split(",")[7]) for r in rows[1:]]  # importance_tactile
    assert min(used) > 0 and max(unused) == 0.0
    assert (d / "imp" / "importance.png").stat().st_size > 1000
    assert summary["modalities"] == ["rgb", "tactile"]
    # weights swapped: the other modality becomes the important one
    write_manifest(d / "tac_only.json", experts, weights=[0.0, 1.0])
    swapped = run_importance(d / "tac_only.json", cfg=cfg, out_dir=d / "imp2")
    means = {m: np.nanmean([v for v in (swapped["pre_contact"][m], swapped["post_contact"][m]) if v is not None])
             for m in ("rgb", "tactile")}
    assert means["tactile"] > 0 and means["rgb"] == 0.0


def test_importance_lockstep_rows_equal_serial(marker_experts):
    """workers=2: two envs in worker processes, chunks batched; every episode's rows are the same bits."""
    from consensus_cli.policy.composed import SilenceGate

    d, paths = marker_experts
    experts = [load_expert(paths["rgb"]), load_expert(paths["tactile"])]
    cfg = ImportanceConfig(noise_sigma=0.1, episodes=3, seed=5100, draws=2, stride=3, max_steps=7)
    for name, gate in (("plain", None), ("gated", SilenceGate())):  # with the gate: one call per modality
        write_manifest(d / f"{name}.json", experts, weights=[0.5, 0.5], gate=gate)
        one = run_importance(d / f"{name}.json", cfg=cfg, out_dir=d / f"{name}1", workers=1)
        two = run_importance(d / f"{name}.json", cfg=cfg, out_dir=d / f"{name}2", workers=2)
        csv1 = (d / f"{name}1" / "importance.csv").read_text()
        assert csv1 == (d / f"{name}2" / "importance.csv").read_text() and one == two
        assert len(csv1.splitlines()) == 1 + 3 * 3 and len({r.split(",")[0] for r in csv1.splitlines()[1:]}) == 3
