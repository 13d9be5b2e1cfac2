"""The learned router puts weight on the modality that is informative in each regime; joint training
and router files behave."""

import numpy as np
import pytest
import torch
from torch import nn

from conftest import latent_batch
from consensus_cli.data.dataset import Episode, write_dataset
from consensus_cli.data.normalize import MinMaxNormalizer
from consensus_cli.diffusion import NoiseSchedule, SamplerConfig
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert import ModalityExpert
from consensus_cli.policy.expert_file import ExpertFile
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.composed import SilenceGate, load_policy
from consensus_cli.policy.expert_file import load_expert
from consensus_cli.policy.router import Router, load_router
from consensus_cli.training.train_composed import fit_router
from consensus_cli.training.trainer import TrainConfig


class LatentExpert(nn.Module):
    """An exact expert for one latent: it reads z from its feature key and predicts the noise of
    a^0 ~ N(z, 0.05^2) in every action dimension; its embedding carries robot_state (the regime)."""

    def __init__(self, key: str):
        super().__init__()
        self.cfg = ExpertConfig.with_size("tiny", modality="features", obs_keys=[key], num_subpolicies=1)
        self.schedule, self.key = NoiseSchedule(), key
        self.obs_keys, self.obs_shapes = [key, "robot_state"], {key: (1,), "robot_state": (16,)}
        one = {"min": -np.ones(10, np.float32), "max": np.ones(10, np.float32), "mean": np.zeros(10, np.float32),
               "std": np.ones(10, np.float32)}
        self.normalizers = nn.ModuleDict({"actions": MinMaxNormalizer(one)})
        self.subpolicies = [None]
        self.embedding_dim = 2 * 16

    def normalize_actions(self, a):
        return self.normalizers["actions"].normalize(a)

    def normalize_obs(self, obs):
        return {k: obs[k].float() for k in self.obs_keys}

    def conditions(self, nobs):
        self._z = nobs[self.key][:, -1]  # (B, 1)
        return [nobs["robot_state"].flatten(1)]

    def eps_subpolicies(self, a_k, k, conds):
        ab = self.schedule.alphas_cumprod.float()[k].view(-1, 1, 1)
        mu = self._z.repeat(a_k.shape[0] // self._z.shape[0], 1).view(-1, 1, 1)  # noise draws repeat the batch
        return ((1 - ab).sqrt() * (a_k - ab.sqrt() * mu) / (ab * 0.05 ** 2 + 1 - ab)).unsqueeze(0)


@pytest.fixture(scope="module")
def regime_setup(tmp_path_factory):
    """Regime 0 (robot_state[0] = -1): the action is z_a, which features_a shows; regime 1: it is z_b."""
    d = tmp_path_factory.mktemp("regime")
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(40):
        regime, T = i % 2, 20
        za, zb = rng.uniform(-0.8, 0.8, 2)
        state = np.zeros((T, 16), np.float32)
        state[:, 0] = -1.0 if regime == 0 else 1.0
        episodes.append(Episode(obs={"features_a": np.full((T, 1), za, np.float32), "features_b": np.full((T, 1), zb, np.float32),
                                     "robot_state": state},
                                actions=np.full((T, 10), za if regime == 0 else zb, np.float32),
                                rewards=np.zeros(T, np.float32), dones=np.arange(T) == T - 1))
    data = d / "regime.h5"
    write_dataset(data, episodes, task="synthetic-regime", env_args={}, seed=0)
    experts = [ExpertFile(expert=LatentExpert(f"features_{n}"), path=d / f"{n}.st", sha256=n * 64) for n in "ab"]
    router_path = d / "router.st"
    router, result = fit_router(experts, data, router_path, train_cfg=TrainConfig(steps=150, batch_size=32, lr=3e-3),
                                show_progress=False)
    return data, router_path, experts, router


def test_learned_router_weights_the_informative_modality_in_each_regime(regime_setup):
    data, router_path, experts, router = regime_setup
    from consensus_cli.policy.composed import ComposedPolicy
    policy = ComposedPolicy(experts, router=router, sampler=SamplerConfig("ddpm"))
    b = latent_batch(data, 64, seed=3)
    res = policy.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0))
    regime1 = b["obs"]["robot_state"][:, -1, 0] > 0
    w_a = res.weights[:, 0]
    assert w_a[~regime1].mean() > 0.8, w_a[~regime1].mean()  # regime 0: A informative
    assert w_a[regime1].mean() < 0.2, w_a[regime1].mean()  # regime 1: B informative
    np.testing.assert_allclose(res.weights.sum(1), 1.0, atol=1e-5)
    # the file records how much the weights vary over observations: far from a constant router
    from consensus_cli.policy.router import load_router
    from consensus_cli.training.train_composed import DEAD_ROUTER_SPREAD
    spread = load_router(router_path, experts)[1]["provenance"]["weight_spread"]
    assert len(spread) == 2 and min(spread) > 100 * DEAD_ROUTER_SPREAD, spread
    # and the composed actions follow the informative latent
    err = np.abs(res.actions[:, 0, 0] - b["action"][:, 0, 0]).mean()
    assert err < 0.1, err


def test_router_file_binds_only_the_experts_it_was_trained_for(regime_setup, split_data, trained_split_experts):
    data, router_path, experts, _ = regime_setup
    router, meta = load_router(router_path, experts)
    assert meta["variant"] == "modality" and [e["sha256"] for e in meta["experts"]] == [e.sha256 for e in experts]
    with pytest.raises(ConsensusError, match="was trained for expert 0"):
        load_router(router_path, [load_expert(trained_split_experts["a"][0]), experts[1]])
    with pytest.raises(ConsensusError, match="trained for 2 experts, not 1"):
        load_router(router_path, experts[:1])


@pytest.mark.parametrize("variant", ["modality", "subpolicy", "timestep"])
def test_router_variants_give_weights_that_sum_to_one_and_renormalize(variant):
    r = Router([6, 4], [2, 3], variant)
    with torch.no_grad():
        r.mlp[-1].weight.normal_()
    e = [torch.randn(5, 6), torch.randn(5, 4)]
    k = torch.full((5,), 10)
    w = r(e, k=k)
    assert [wi.shape for wi in w] == [(5, 2), (5, 3)]
    torch.testing.assert_close(sum(wi.sum(-1) for wi in w), torch.ones(5))
    if variant != "subpolicy":  # sub-policies of a modality share its weight equally
        torch.testing.assert_close(w[0][:, 0], w[0][:, 1])
    dropped = r([e[0], None], k=k, available=[True, False])
    torch.testing.assert_close(dropped[0].sum(-1), torch.ones(5))
    assert torch.all(dropped[1] == 0)
    if variant == "timestep":
        assert not torch.allclose(r(e, k=torch.full((5,), 90))[0], w[0])


def test_joint_training_writes_recomposable_experts_router_and_manifest(split_data, tmp_path):
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app

    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--modalities", "features:features_a,features:features_b", "--data",
                                   str(split_data), "--out-dir", str(run), "--size", "tiny", "-K", "1",
                                   "--steps", "20", "--batch-size", "16", "--quiet"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in run.iterdir() if not p.name.endswith(".state")) == \
        ["features_a.st", "features_b.st", "policy.json", "policy.router.st", "train.loss.png", "train.tb"]
    policy = load_policy(run / "policy.json")
    assert policy.router is not None and len(policy.experts) == 2
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--weights", "1,3",
                                   "--out", str(tmp_path / "manual.json"), "--gate-silent"])
    assert res.exit_code == 0 and "normalized to sum to one: 0.25, 0.75" in res.output
    assert "silent experts gated out" in " ".join(res.output.split()) and load_policy(tmp_path / "manual.json").gate_silent
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--weights", "1,3",
                                   "--out", str(tmp_path / "floor.json"), "--gate-silent", "--gate-threshold", "0.5",
                                   "--gate-closed-width", "0.005"])
    assert res.exit_code == 0 and "(threshold 0.5)" in res.output and load_policy(tmp_path / "floor.json").gate_threshold == 0.5
    assert "touch kept in below 0.005 m" in " ".join(res.output.split())
    assert load_policy(tmp_path / "floor.json").gate_closed_width == 0.005
    res = CliRunner().invoke(app, ["inspect", str(tmp_path / "floor.json")], terminal_width=200)
    assert "closed below 0.005 m" in res.output
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--weights", "1,3",
                                   "--out", str(tmp_path / "nogate.json"), "--gate-threshold", "0.5"])
    assert res.exit_code == 2 and "add --gate-silent" in res.output and not (tmp_path / "nogate.json").exists()
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--weights", "1,3",
                                   "--out", str(tmp_path / "nogate.json"), "--gate-closed-width", "0.005"])
    assert res.exit_code == 2 and "add --gate-silent" in res.output and not (tmp_path / "nogate.json").exists()
    res = CliRunner().invoke(app, ["compose", str(run / "features_a.st"), str(run / "features_b.st"), "--router",
                                   str(run / "policy.router.st"), "--out", str(tmp_path / "bound.json")])
    assert res.exit_code == 0, res.output


def test_weight_spread_tells_a_dead_router_from_a_working_one(regime_setup):
    import copy

    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.data.sampler import WindowSampler
    from consensus_cli.training.train_composed import DEAD_ROUTER_SPREAD, router_weight_spread

    data, _, experts, router = regime_setup
    with DemoDataset(data) as ds:
        ws = WindowSampler(ds.read_episodes("train"), ds.obs_keys)
    models = [ef.expert for ef in experts]
    assert min(router_weight_spread(models, router, ws)) > DEAD_ROUTER_SPREAD
    dead = copy.deepcopy(router)
    with torch.no_grad():  # every hidden unit far in Mish's flat negative tail, as after a too-large step
        dead.mlp[0].weight.zero_()
        dead.mlp[0].bias.fill_(-100.0)
    assert max(router_weight_spread(models, dead, ws)) < DEAD_ROUTER_SPREAD


def test_joint_training_can_start_from_separately_trained_experts(split_data, trained_split_experts, tmp_path):
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app

    def train(out, *extra):
        return CliRunner().invoke(app, ["train", "--modalities", "features:features_a,features:features_b", "--data",
                                        str(split_data), "--out-dir", str(out), "--size", "tiny", "-K", "1",
                                        "--steps", "10", "--batch-size", "16", "--quiet", *extra])

    a, b = trained_split_experts["a"][0], trained_split_experts["b"][0]
    # a vanishing learning rate: the fine-tuned experts must still be the files they started from
    res = train(tmp_path / "tuned", "--init", f"{a},{b}", "--lr", "1e-12")
    assert res.exit_code == 0, res.output
    for src, stem in ((a, "features_a"), (b, "features_b")):
        start, tuned = load_expert(src), load_expert(tmp_path / "tuned" / f"{stem}.st")
        assert [i["path"] for i in tuned.provenance["init"]] == [a.name, b.name]
        for (name, p0), (_, p1) in zip(start.expert.state_dict().items(), tuned.expert.state_dict().items()):
            torch.testing.assert_close(p1, p0, atol=1e-6, rtol=0, msg=name)
    res = train(tmp_path / "trained", "--init", f"{a},{b}", "--lr", "1e-3")
    assert res.exit_code == 0, res.output
    moved = load_expert(tmp_path / "trained" / "features_a.st").expert.state_dict()  # not frozen
    assert any(not torch.allclose(v, load_expert(a).expert.state_dict()[k]) for k, v in moved.items())
    # the files in the wrong order, or too few: one clear line, nothing written
    for bad, says in ((f"{b},{a}", "reads ['features_b']"), (str(a), "names 1 expert files for 2")):
        res = train(tmp_path / "bad", "--init", bad)
        assert res.exit_code != 0 and says in res.output, res.output
        assert not (tmp_path / "bad").exists()


def test_joint_training_from_scratch_reads_the_state_fields_asked_for(split_data, trained_split_experts, tmp_path):
    """train --state-fields: every expert of the joint run records the fields; with --init they come from the
    files, so asking for them too is one clear line and nothing is written. --gate-silent reaches the manifest."""
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app

    def train(out, *extra):
        return CliRunner().invoke(app, ["train", "--modalities", "features:features_a,features:features_b", "--data",
                                        str(split_data), "--out-dir", str(out), "--size", "tiny", "-K", "1",
                                        "--steps", "5", "--batch-size", "16", "--quiet", *extra])

    res = train(tmp_path / "run", "--state-fields", "ee_pos,joints", "--gate-silent", "--gate-threshold", "0.25",
                "--gate-closed-width", "0.004")
    assert res.exit_code == 0, res.output
    assert load_policy(tmp_path / "run" / "policy.json").gate_silent
    assert load_policy(tmp_path / "run" / "policy.json").gate_threshold == 0.25
    for stem in ("features_a", "features_b"):
        ef = load_expert(tmp_path / "run" / f"{stem}.st")
        assert ef.expert.cfg.state_fields == ("ee_pos", "joints")
        assert ef.provenance["gate_silent"] is True and ef.provenance["gate_threshold"] == 0.25
        assert ef.provenance["gate_closed_width"] == 0.004
    a, b = trained_split_experts["a"][0], trained_split_experts["b"][0]
    res = train(tmp_path / "bad", "--init", f"{a},{b}", "--state-fields", "ee_pos")
    assert res.exit_code != 0 and "cannot be combined with --init" in res.output, res.output
    assert not (tmp_path / "bad").exists()
    res = train(tmp_path / "bad", "--state-fields", "width")
    assert res.exit_code != 0 and "unknown robot-state fields ['width']" in res.output, res.output
    assert not (tmp_path / "bad").exists()


def test_composed_loss_with_noise_draws_is_the_mean_over_draws(regime_setup):
    """Consensus.losses(draws=2): the composed loss of two draws at once equals the mean of the two
    single-draw losses (same noise and steps), with the router's weights recomputed per draw."""
    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.data.sampler import WindowSampler
    from consensus_cli.training.train_composed import Consensus

    data, _, experts, router = regime_setup
    with DemoDataset(data) as ds:
        b = WindowSampler(ds.read_episodes("train"), ds.obs_keys).batch(np.arange(12))
    obs = {k: torch.from_numpy(v) for k, v in b["obs"].items()}
    actions = torch.from_numpy(b["action"])
    model = Consensus([ef.expert for ef in experts], router.eval())
    both, _, _ = model.losses(obs, actions, torch.Generator().manual_seed(3), draws=2)

    g = torch.Generator().manual_seed(3)
    a0 = experts[0].expert.normalize_actions(actions)
    noises = [torch.randn(a0.shape, generator=g) for _ in range(2)]
    ks = [torch.randint(0, experts[0].expert.schedule.num_train_steps, (a0.shape[0],), generator=g) for _ in range(2)]
    singles = []
    for noise, k in zip(noises, ks):
        a_k = experts[0].expert.schedule.add_noise(a0, noise, k)
        conds = [e.expert.conditions(e.expert.normalize_obs(obs)) for e in experts]
        w = router([ModalityExpert.embedding(c) for c in conds], k=k)
        eps = sum(torch.einsum("bk,kbta->bta", wi, e.expert.eps_subpolicies(a_k, k, c))
                  for wi, e, c in zip(w, experts, conds))
        singles.append(torch.nn.functional.mse_loss(eps, noise))
    torch.testing.assert_close(both, torch.stack(singles).mean(), rtol=1e-5, atol=1e-6)


def test_composed_loss_under_the_silence_gate_leaves_silent_experts_out(regime_setup):
    """Consensus(gate=SilenceGate()): on windows where features_b reads only zeros the composed loss is expert a's
    own loss (b's weight gated to zero, a's renormalized to one); where b reads something, nothing changes."""
    from consensus_cli.data.dataset import DemoDataset
    from consensus_cli.data.sampler import WindowSampler
    from consensus_cli.training.train_composed import Consensus

    data, _, experts, router = regime_setup
    with DemoDataset(data) as ds:
        b = WindowSampler(ds.read_episodes("train"), ds.obs_keys).batch(np.arange(12))
    obs = {k: torch.from_numpy(v) for k, v in b["obs"].items()}
    actions = torch.from_numpy(b["action"])
    models = [ef.expert for ef in experts]
    assert bool(torch.all(obs["features_b"].abs().sum((1, 2)) > 0))  # nobody silent: the gate changes nothing

    def loss(model, o):
        return model.losses(o, actions, torch.Generator().manual_seed(5), draws=2)

    ungated, gated = Consensus(models, router.eval()), Consensus(models, router.eval(), gate=SilenceGate())
    torch.testing.assert_close(loss(gated, obs)[0], loss(ungated, obs)[0])
    silent = dict(obs, features_b=torch.zeros_like(obs["features_b"]))
    composed, _, mean_w = loss(gated, silent)
    alone = Consensus(models[:1], None, fixed_weights=[1.0])
    torch.testing.assert_close(composed, loss(alone, obs)[0])
    torch.testing.assert_close(mean_w, torch.tensor([1.0, 0.0]))
    equal = [Consensus(models, None, fixed_weights=[0.5, 0.5], gate=g) for g in (None, SilenceGate())]
    torch.testing.assert_close(loss(equal[1], silent)[0], composed)  # fixed weights are gated too
    assert float(loss(equal[0], silent)[0]) > 10 * float(composed)  # without the gate, b's z = 0 pulls the sum off

    class Prior(LatentExpert):  # any state expert: with b gated out, one expert is left and c = 0
        def eps(self, a_k, k, conds):
            return self.eps_subpolicies(a_k, k, conds)[0] + 1.0

    prior = Prior("features_b")
    with_prior = Consensus(models, router.eval(), prior=prior, gate=SilenceGate())
    torch.testing.assert_close(loss(with_prior, silent)[0], composed)
    assert float(loss(with_prior, obs)[0]) > 10 * float(composed)  # both in: c = 1 and the prior is divided out


def test_silent_experts_reads_images_of_any_dtype():
    """The gate's test for exact zeros: uint8 camera frames with content are not silent, zero tactile pads are
    (a bitwise ~ on uint8 once called every expert silent, which switched the gate off in rollouts)."""
    from types import SimpleNamespace

    from consensus_cli.policy.composed import silent_experts

    rgb, tac = SimpleNamespace(obs_keys=["rgb_left", "robot_state"]), SimpleNamespace(obs_keys=["tactile_left", "robot_state"])
    obs = {"rgb_left": np.zeros((3, 2, 4, 4, 3), np.uint8), "tactile_left": np.zeros((3, 2, 12, 32), np.float32),
           "robot_state": np.ones((3, 2, 16), np.float32)}
    obs["rgb_left"][:2, 1, 0, 0, 0] = 255
    obs["tactile_left"][1, 0, 5, 5] = 0.2
    got = silent_experts([rgb, tac], obs)
    assert got.tolist() == [[False, True], [False, False], [True, True]]
    assert silent_experts([rgb, tac], {k: torch.from_numpy(v) for k, v in obs.items()}).tolist() == got.tolist()
    assert silent_experts([rgb, tac], obs, keep=[True, False])[:, 1].tolist() == [False] * 3


def _tiny_rgb_and_tactile(data, tmp_path, cfg):
    """Two tiny one-sub-policy experts, rgb.st and tac.st, trained on ``data``."""
    from consensus_cli.training.train_expert import train_expert

    rgb, tac = tmp_path / "rgb.st", tmp_path / "tac.st"
    for m, p in (("rgb", rgb), ("tactile", tac)):
        train_expert(data, m, p, size="tiny", num_subpolicies=1, train_cfg=cfg(), show_progress=False)
    return rgb, tac


def test_camera_dropout_in_router_and_joint_training(two_camera_data, tmp_path):
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app
    from consensus_cli.training.train_composed import train_joint, train_router

    data = two_camera_data
    cfg = lambda: TrainConfig(steps=2, batch_size=4, seed=0)
    rgb, tac = _tiny_rgb_and_tactile(data, tmp_path, cfg)
    routers = {}
    for p in (0.0, 1.0):
        path = tmp_path / f"r{p}.router.st"
        train_router([rgb, tac], data, path, train_cfg=cfg(), camera_dropout=p, show_progress=False)
        _, meta = load_router(path, [load_expert(rgb), load_expert(tac)])
        assert meta["provenance"].get("camera_dropout") == (p or None)
        routers[p] = load_router(path, [load_expert(rgb), load_expert(tac)])[0].state_dict()
    assert not all(torch.equal(routers[0.0][k], routers[1.0][k]) for k in routers[0.0])  # it trained on other windows
    manifest, _ = train_joint(data, ["rgb", "tactile"], tmp_path / "joint", size="tiny", num_subpolicies=1,
                              train_cfg=cfg(), camera_dropout=0.3, show_progress=False)
    assert load_expert(tmp_path / "joint" / "rgb.st").provenance["camera_dropout"] == 0.3
    with pytest.raises(ConsensusError, match="reads 0"):  # the tactile expert alone has no camera to drop
        train_router([tac], data, tmp_path / "t.router.st", train_cfg=cfg(), camera_dropout=0.5, show_progress=False)
    res = CliRunner().invoke(app, ["compose", str(rgb), str(tac), "--weights", "0.5,0.5", "--camera-dropout", "0.2",
                                   "--out", str(tmp_path / "m.json")])
    assert res.exit_code != 0 and "--router learned" in res.output and not (tmp_path / "m.json").exists()


def test_dead_camera_gate_trains_routers_and_round_trips(two_camera_data, tmp_path):
    """--gate-dead-camera: routers and joint policies train under it and record it, the manifest carries it,
    a bad value is one clear line, and without a camera expert it is refused, nothing written."""
    import json
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app
    from consensus_cli.policy.composed import SilenceGate
    from consensus_cli.training.train_composed import train_joint, train_router

    data = two_camera_data
    cfg = lambda: TrainConfig(steps=2, batch_size=4, seed=0)
    rgb, tac = _tiny_rgb_and_tactile(data, tmp_path, cfg)
    dead = SilenceGate.from_options(True, gate_dead_camera=True)
    path = tmp_path / "d.router.st"
    train_router([rgb, tac], data, path, train_cfg=cfg(), gate=dead, show_progress=False)
    assert load_router(path, [load_expert(rgb), load_expert(tac)])[1]["provenance"]["gate_dead_camera"] is True
    train_joint(data, ["rgb", "tactile"], tmp_path / "joint", size="tiny", num_subpolicies=1, train_cfg=cfg(),
                gate=dead, show_progress=False)
    assert load_policy(tmp_path / "joint" / "policy.json").gate_dead_camera
    m = tmp_path / "m.json"
    res = CliRunner().invoke(app, ["compose", str(rgb), str(tac), "--weights", "0.5,0.5", "--gate-silent",
                                   "--gate-dead-camera", "--out", str(m)])
    assert res.exit_code == 0 and "any of its cameras is black" in " ".join(res.output.split()), res.output
    assert json.loads(m.read_text())["gate_dead_camera"] is True and load_policy(m).gate_dead_camera
    res = CliRunner().invoke(app, ["inspect", str(m)], terminal_width=200)
    assert "any of its cameras is black" in " ".join(res.output.replace("│", " ").split())
    bad = json.loads(m.read_text())
    bad["gate_dead_camera"] = 1
    m.write_text(json.dumps(bad))
    with pytest.raises(ConsensusError, match="gate_dead_camera must be true or false, got 1"):
        load_policy(m)
    res = CliRunner().invoke(app, ["compose", str(tac), "--weights", "1", "--gate-silent", "--gate-dead-camera",
                                   "--out", str(tmp_path / "t.json")])
    assert res.exit_code != 0 and "none of the experts reads a camera" in res.output and not (tmp_path / "t.json").exists()
    res = CliRunner().invoke(app, ["compose", str(rgb), str(tac), "--weights", "0.5,0.5", "--gate-dead-camera",
                                   "--out", str(tmp_path / "t.json")])
    assert res.exit_code != 0 and "add --gate-silent" in res.output and not (tmp_path / "t.json").exists()
    with pytest.raises(ConsensusError, match="none of the experts reads a camera"):
        train_router([tac], data, tmp_path / "t.router.st", train_cfg=cfg(), gate=dead, show_progress=False)
    assert not (tmp_path / "t.router.st").exists()


def test_tactile_noise_in_router_and_joint_training(two_camera_data, tmp_path):
    from typer.testing import CliRunner
    from consensus_cli.cli.app import app
    from consensus_cli.training.train_composed import train_joint, train_router

    data = two_camera_data
    cfg = lambda: TrainConfig(steps=2, batch_size=4, seed=0)
    rgb, tac = _tiny_rgb_and_tactile(data, tmp_path, cfg)
    files = lambda: [load_expert(rgb), load_expert(tac)]
    routers = {}
    for sigma in (0.0, 0.5, 0.5):
        path = tmp_path / f"r{len(routers)}.router.st"
        train_router([rgb, tac], data, path, train_cfg=cfg(), tactile_noise=sigma, show_progress=False)
        r, meta = load_router(path, files())
        assert meta["provenance"].get("tactile_noise") == (sigma or None)
        routers[len(routers)] = r.state_dict()
    assert not all(torch.equal(routers[0][k], routers[1][k]) for k in routers[0])  # it trained on other windows
    assert all(torch.equal(routers[1][k], routers[2][k]) for k in routers[1])  # and the same ones twice: seeded
    train_joint(data, ["rgb", "tactile"], tmp_path / "joint", size="tiny", num_subpolicies=1, train_cfg=cfg(),
                tactile_noise=0.2, show_progress=False)
    assert load_expert(tmp_path / "joint" / "tactile.st").provenance["tactile_noise"] == 0.2
    with pytest.raises(ConsensusError, match="reads none"):  # the RGB expert alone has no pad to add noise to
        train_router([rgb], data, tmp_path / "x.router.st", train_cfg=cfg(), tactile_noise=0.5, show_progress=False)
    with pytest.raises(ConsensusError, match="noise level"):
        train_joint(data, ["rgb", "tactile"], tmp_path / "j2", size="tiny", train_cfg=cfg(), tactile_noise=float("nan"),
                    show_progress=False)
    res = CliRunner().invoke(app, ["compose", str(rgb), str(tac), "--weights", "0.5,0.5", "--tactile-noise", "0.2",
                                   "--out", str(tmp_path / "m.json")])
    assert res.exit_code != 0 and "--router learned" in res.output and not (tmp_path / "m.json").exists()
    res = CliRunner().invoke(app, ["compose", str(rgb), str(tac), "--router", "learned", "--data", str(data),
                                   "--steps", "2", "--batch-size", "4", "--tactile-noise", "0.2", "--quiet",
                                   "--out", str(tmp_path / "n.json")])
    assert res.exit_code == 0, res.output
    assert load_router(tmp_path / "n.router.st", files())[1]["provenance"]["tactile_noise"] == 0.2
