"""Composition: product of experts, composed vs single accuracy, manifests and their checks."""

import json

import numpy as np
import pytest
import torch
from torch import nn

from conftest import latent_batch
from consensus_cli.data.normalize import MinMaxNormalizer
from consensus_cli.diffusion import NoiseSchedule, SamplerConfig
from consensus_cli.errors import ConsensusError
from consensus_cli.policy.composed import ComposedPolicy, SilenceGate, load_policy
from consensus_cli.policy.config import ExpertConfig
from consensus_cli.policy.expert_file import ExpertFile, load_expert
from consensus_cli.policy.manifest import check_compatible, normalize_weights, write_manifest


class GaussianExpert(nn.Module):
    """An 'expert' whose noise prediction is exact for a^0 ~ N(mu, s^2) in every action dimension."""

    def __init__(self, mu: float, s: float, K: int = 2, key: str = "features_x"):
        super().__init__()
        self.cfg = ExpertConfig.with_size("tiny", modality="features", obs_keys=[key], num_subpolicies=K)
        self.schedule = NoiseSchedule()
        self.key = key
        self.obs_keys = [key, "robot_state"]
        self.obs_shapes = {key: (1,), "robot_state": (16,)}
        one = lambda d: {"min": -np.ones(d, np.float32), "max": np.ones(d, np.float32),
                         "mean": np.zeros(d, np.float32), "std": np.ones(d, np.float32)}
        self.normalizers = nn.ModuleDict({"actions": MinMaxNormalizer(one(10))})  # identity map
        self.subpolicies = [None] * K
        self.mu, self.s = mu, s

    def normalize_obs(self, obs):
        return {k: obs[k].float() for k in self.obs_keys}

    def unnormalize_input(self, key, x):
        return x

    def conditions(self, nobs):
        return [nobs[self.key].flatten(1)] * len(self.subpolicies)

    def eps_subpolicies(self, a_k, k, conds):
        ab = self.schedule.alphas_cumprod.float()[k].view(-1, 1, 1)
        eps = (1 - ab).sqrt() * (a_k - ab.sqrt() * self.mu) / (ab * self.s ** 2 + 1 - ab)
        return eps.unsqueeze(0).expand(len(self.subpolicies), *eps.shape)

    def eps(self, a_k, k, conds):
        return self.eps_subpolicies(a_k, k, conds).mean(0)


def gaussian_policy(specs, weights, sampler=SamplerConfig("ddpm")):
    from pathlib import Path
    files = [ExpertFile(expert=GaussianExpert(mu, s), path=Path(f"g{i}.st"), sha256=str(i)) for i, (mu, s) in enumerate(specs)]
    return ComposedPolicy(files, weights=weights, sampler=sampler)


def obs_for(B):
    return {"features_x": np.zeros((B, 2, 1), np.float32), "robot_state": np.zeros((B, 2, 16), np.float32)}


@pytest.mark.parametrize("experts,w,mean_tol", [
    (((-0.2, 0.2), (0.3, 0.2)), (0.5, 0.5), 0.005),  # equal variances: summed scores are the product's, exactly
    (((-0.2, 0.2), (0.3, 0.2)), (0.8, 0.2), 0.005),
    # unequal variances: the sum of *noised* scores is not the noised product's score, so reverse diffusion
    # is biased at high noise; the measured bias stays under a quarter of the product's std
    (((-0.2, 0.2), (0.3, 0.3)), (0.5, 0.5), 0.25 * 0.2353),
    (((-0.2, 0.2), (0.3, 0.3)), (0.8, 0.2), 0.25 * 0.2121),
])
def test_composed_sampling_of_two_gaussian_experts_recovers_their_product(experts, w, mean_tol):
    (m1, s1), (m2, s2) = experts
    policy = gaussian_policy([(m1, s1), (m2, s2)], list(w))
    x = policy.predict_chunk(obs_for(400), generator=torch.Generator().manual_seed(0)).actions.ravel()
    precision = w[0] / s1 ** 2 + w[1] / s2 ** 2  # p ∝ p1^w1 p2^w2 is Gaussian with the weighted precisions
    mu = (w[0] * m1 / s1 ** 2 + w[1] * m2 / s2 ** 2) / precision
    assert abs(x.mean() - mu) < mean_tol
    assert abs(x.std() - precision ** -0.5) < 0.1 * precision ** -0.5  # DDPM-100 under-disperses by ~7%
    assert abs(x.mean() - m1) > 0.05 and abs(x.mean() - m2) > 0.1  # not either expert alone


def test_dropping_a_missing_modality_renormalizes_the_weights():
    policy = gaussian_policy([(-0.2, 0.2), (0.3, 0.3)], [0.25, 0.75])
    policy.set_failed(["features"])  # both are 'features' experts: nothing left
    with pytest.raises(ConsensusError, match="no expert can run"):
        policy.predict_chunk(obs_for(4))
    policy.set_failed([])
    policy.experts[1].obs_keys = ["features_y", "robot_state"]  # its sensor is absent from the observation
    res = policy.predict_chunk(obs_for(2000), generator=torch.Generator().manual_seed(0))
    assert res.dropped == ["features"] and "renormalized" in res.info["note"]
    np.testing.assert_allclose(res.weights[0], [1.0, 0.0])
    assert abs(res.actions.mean() - (-0.2)) < 0.01  # expert 0 alone, at full weight


def test_manual_weights_are_validated_and_normalized():
    assert normalize_weights([1, 3], 2) == ([0.25, 0.75], True)
    assert normalize_weights([0.5, 0.5], 2) == ([0.5, 0.5], False)
    for bad, msg in [([1.0], "one weight per expert"), ([-1, 2], "non-negative"), ([0, 0], "all zero"),
                     ([float("nan"), 1], "finite")]:
        with pytest.raises(ConsensusError, match=msg):
            normalize_weights(bad, 2)


def test_composed_policy_beats_each_expert_when_each_modality_knows_half(trained_split_experts, split_data):
    b = latent_batch(split_data, 96, seed=2)
    (pa, _, _), (pb, _, _) = trained_split_experts["a"], trained_split_experts["b"]
    files = [load_expert(pa), load_expert(pb)]
    errors = {}
    ddpm = SamplerConfig("ddpm")
    for name, policy in [("a", ComposedPolicy(files[:1], weights=[1.0], sampler=ddpm)),
                         ("b", ComposedPolicy(files[1:], weights=[1.0], sampler=ddpm)),
                         ("composed", ComposedPolicy(files, weights=[0.5, 0.5], sampler=ddpm))]:
        res = policy.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0))
        errors[name] = float(((res.actions - b["action"]) ** 2).mean())
    assert errors["composed"] < errors["a"] and errors["composed"] < errors["b"], errors


def test_composed_chunk_is_identical_for_the_same_seed(trained_split_experts, split_data, tmp_path):
    (pa, _, _), (pb, _, _) = trained_split_experts["a"], trained_split_experts["b"]
    m = tmp_path / "policy.json"
    write_manifest(m, [load_expert(pa), load_expert(pb)], weights=[0.5, 0.5])
    b = latent_batch(split_data, 4)
    c1 = load_policy(m).predict_chunk(b["obs"], generator=torch.Generator().manual_seed(9)).actions
    c2 = load_policy(m).predict_chunk(b["obs"], generator=torch.Generator().manual_seed(9)).actions
    assert np.array_equal(c1, c2)


def test_manifest_refuses_an_expert_file_that_changed(trained_split_experts, tmp_path):
    import shutil
    (pa, _, _), (pb, _, _) = trained_split_experts["a"], trained_split_experts["b"]
    a, b = tmp_path / "a.st", tmp_path / "b.st"
    shutil.copy(pa, a), shutil.copy(pb, b)
    m = tmp_path / "policy.json"
    write_manifest(m, [load_expert(a), load_expert(b)], weights=[0.5, 0.5])
    manifest = json.loads(m.read_text())
    assert manifest["experts"][0]["path"] == "a.st" and len(manifest["experts"][0]["sha256"]) == 64
    shutil.copy(pa, b)  # b.st replaced by another expert
    with pytest.raises(ConsensusError, match="changed since composing"):
        load_policy(m)


def test_mismatched_experts_are_refused(trained_split_experts, tmp_path, split_data):
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    (pa, _, _) = trained_split_experts["a"]
    other = tmp_path / "h8.st"
    cfg = ExpertConfig.with_size("tiny", modality="features", horizon=8, n_action_steps=4, num_subpolicies=1)
    train_expert(split_data, "features", other, cfg=cfg, obs_keys=["features_a"],
                 train_cfg=TrainConfig(steps=2, batch_size=8), show_progress=False)
    with pytest.raises(ConsensusError, match="horizon differs"):
        check_compatible([load_expert(pa), load_expert(other)])
    shifted = load_expert(pa)
    shifted.expert.normalizers["actions"].max.add_(0.5)
    with pytest.raises(ConsensusError, match="action normalization differs.*give action_stats"):
        check_compatible([load_expert(pa), shifted])
    with pytest.raises(ConsensusError, match="action normalization differs.*give --action-stats"):  # the CLI's spelling
        check_compatible([load_expert(pa), shifted], name=lambda key: "--" + key.replace("_", "-"))


def _gaussian_prior(mu: float, s: float) -> ExpertFile:
    from pathlib import Path
    g = GaussianExpert(mu, s)
    g.cfg = ExpertConfig.with_size("tiny", modality="state", obs_keys=[], num_subpolicies=2)
    return ExpertFile(expert=g, path=Path("state.st"), sha256="p")


@pytest.mark.parametrize("strength,mu", [(1.0, -0.2 + 0.3 - 0.2),  # Bayes: p1 p2 / p0 = N(m1 + m2 - m0, s^2)
                                         (0.5, 0.75 * -0.2 + 0.75 * 0.3 - 0.5 * 0.2),  # exponents 0.75, 0.75, -0.5
                                         (0.0, 0.05)])  # the paper's composition
def test_prior_correction_divides_the_state_prior_out_of_the_product(strength, mu):
    # equal variances, so summed noised scores are exact and the sampled mean tests the coefficients
    s = 0.2
    policy = gaussian_policy([(-0.2, s), (0.3, s)], [0.5, 0.5])
    policy = ComposedPolicy(policy.expert_files, weights=[0.5, 0.5], sampler=SamplerConfig("ddpm"),
                            prior=_gaussian_prior(0.2, s), prior_strength=strength)
    res = policy.predict_chunk(obs_for(400), generator=torch.Generator().manual_seed(0))
    x = res.actions.ravel()
    assert abs(x.mean() - mu) < 0.01, (x.mean(), mu)
    assert abs(x.std() - s) < 0.1 * s
    assert res.info.get("prior_coefficient", 0.0) == pytest.approx(strength)


def test_prior_is_not_applied_to_a_single_remaining_expert():
    policy = gaussian_policy([(-0.2, 0.2), (0.3, 0.2)], [0.5, 0.5])
    policy = ComposedPolicy(policy.expert_files, weights=[0.5, 0.5], sampler=SamplerConfig("ddpm"),
                            prior=_gaussian_prior(0.2, 0.2))
    policy.experts[1].obs_keys = ["features_y", "robot_state"]  # its sensor is absent: N = 1, c = 0
    res = policy.predict_chunk(obs_for(400), generator=torch.Generator().manual_seed(0))
    assert "prior_coefficient" not in res.info
    assert abs(res.actions.mean() - (-0.2)) < 0.01
    with pytest.raises(ConsensusError, match="prior strength"):
        ComposedPolicy(policy.expert_files, weights=[0.5, 0.5], prior=_gaussian_prior(0.2, 0.2), prior_strength=1.5)


def test_manifest_with_a_state_prior_round_trips_and_checks_the_prior(trained_split_experts, split_data, tmp_path):
    import shutil
    from consensus_cli.training.train_expert import train_expert
    from consensus_cli.training.trainer import TrainConfig

    (pa, _, _), (pb, _, _) = trained_split_experts["a"], trained_split_experts["b"]
    state = tmp_path / "state.st"
    expert, _ = train_expert(split_data, "state", state, size="tiny", num_subpolicies=1,
                             train_cfg=TrainConfig(steps=5, batch_size=8), show_progress=False)
    assert expert.cfg.obs_keys == [] and expert.obs_keys == ["robot_state"]
    m = tmp_path / "policy.json"
    write_manifest(m, [load_expert(pa), load_expert(pb)], weights=[0.5, 0.5], prior=load_expert(state), prior_strength=0.5)
    assert json.loads(m.read_text())["prior"]["strength"] == 0.5
    policy = load_policy(m)
    assert policy.prior is not None and policy.prior_strength == 0.5
    from consensus_cli.networks import count_parameters
    # the parameter count every results table states includes the prior's network
    assert policy.parameters == sum(count_parameters(n) for n in policy.experts) + count_parameters(policy.prior)
    b = latent_batch(split_data, 4)
    res = policy.predict_chunk(b["obs"], generator=torch.Generator().manual_seed(0))
    assert res.info["prior_coefficient"] == 0.5 and np.isfinite(res.actions).all()
    shutil.copy(pa, state)  # the prior replaced by another file
    with pytest.raises(ConsensusError, match="prior 'state.st' changed since composing"):
        load_policy(m)
    with pytest.raises(ConsensusError, match="must be a state expert"):
        ComposedPolicy([load_expert(pa), load_expert(pb)], weights=[0.5, 0.5], prior=load_expert(pa))


def _gated_pair(gate: bool, prior: bool = False, threshold: float = 0.0) -> ComposedPolicy:
    from pathlib import Path
    files = [ExpertFile(expert=GaussianExpert(mu, 0.2, key=k), path=Path(f"{k}.st"), sha256=k)
             for mu, k in ((-0.2, "features_x"), (0.3, "features_y"))]
    return ComposedPolicy(files, weights=[0.5, 0.5], sampler=SamplerConfig("ddpm"),
                          gate=SilenceGate.from_options(gate, threshold),
                          prior=_gaussian_prior(0.2, 0.2) if prior else None)


def _half_silent(B: int, x_silent: bool = False) -> dict:
    """features_y is all zeros in the first half of the batch; features_x is zero only when x_silent."""
    y = np.ones((B, 2, 1), np.float32)
    y[: B // 2] = 0.0
    y[B // 2, 0] = 0.0  # one zero frame in the window is not silence
    x = np.zeros((B, 2, 1), np.float32) if x_silent else np.ones((B, 2, 1), np.float32)
    return {"features_x": x, "features_y": y, "robot_state": np.zeros((B, 2, 16), np.float32)}


@pytest.mark.parametrize("prior", [False, True])
def test_silence_gate_leaves_out_an_expert_whose_inputs_are_all_zero(prior):
    obs, B = _half_silent(800), 800
    both = (-0.2 + 0.3 - 0.2) if prior else 0.05  # Bayes (m1 + m2 - m0) with the prior, else the product mean
    res = _gated_pair(True, prior).predict_chunk(obs, generator=torch.Generator().manual_seed(0))
    gated, open_ = res.actions[: B // 2], res.actions[B // 2:]
    assert abs(gated.mean() - (-0.2)) < 0.01  # the silent expert is out, and with one expert left c = 0
    assert abs(open_.mean() - both) < 0.01
    np.testing.assert_allclose(res.weights[: B // 2], [[1.0, 0.0]] * (B // 2), atol=1e-6)
    np.testing.assert_allclose(res.weights[B // 2:], [[0.5, 0.5]] * (B // 2), atol=1e-6)
    assert res.info["gated"] == ["features"]
    # off by default: the silent expert pulls
    res = _gated_pair(False, prior).predict_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert abs(res.actions[: B // 2].mean() - both) < 0.01 and "gated" not in res.info
    # every expert silent: nothing is gated
    res = _gated_pair(True, prior).predict_chunk(_half_silent(B, x_silent=True), generator=torch.Generator().manual_seed(0))
    assert abs(res.actions[: B // 2].mean() - both) < 0.01 and res.info["gated"] == []


def test_silence_gate_threshold_keeps_a_noise_floor_gated_and_opens_on_contact():
    """With --gate-threshold tau, inputs no larger than tau in magnitude count as silent: a pad reading a noise
    floor stays gated, one that reads a real contact (1.0) opens; tau = 0 is the exact-zero gate."""
    B = 800
    obs = _half_silent(B)
    rng = np.random.default_rng(0)
    obs["features_y"][: B // 2] = rng.normal(0, 0.1, obs["features_y"][: B // 2].shape).clip(-0.3, 0.3)  # noise floor
    obs["features_y"][B // 2:] = 1.0  # contact
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    res = _gated_pair(True, threshold=0.5).predict_chunk(obs, generator=gen())
    np.testing.assert_allclose(res.weights[: B // 2], [[1.0, 0.0]] * (B // 2), atol=1e-6)
    np.testing.assert_allclose(res.weights[B // 2:], [[0.5, 0.5]] * (B // 2), atol=1e-6)
    assert abs(res.actions[: B // 2].mean() - (-0.2)) < 0.01
    exact = _gated_pair(True).predict_chunk(obs, generator=gen())  # the noise opens the exact-zero gate
    np.testing.assert_allclose(exact.weights, [[0.5, 0.5]] * B, atol=1e-6)
    for bad, msg in ((-0.1, "finite number >= 0"), (float("nan"), "finite number >= 0")):
        with pytest.raises(ConsensusError, match=msg):
            _gated_pair(True, threshold=bad)
    with pytest.raises(ConsensusError, match="add gate_silent"):
        _gated_pair(False, threshold=0.5)


def test_silence_gate_keeps_touch_in_while_the_gripper_is_closed():
    """--gate-closed-width w: silent pads in a grip closed below w are evidence (an empty grasp), so the tactile
    expert stays in; with the fingers open it is gated as before; other modalities are gated regardless."""
    from pathlib import Path
    from consensus_cli.policy.config import ExpertConfig

    tac = GaussianExpert(0.3, 0.2, key="tactile_y")
    tac.cfg = ExpertConfig.with_size("tiny", modality="tactile", obs_keys=["tactile_y"], num_subpolicies=2)
    files = [ExpertFile(expert=GaussianExpert(-0.2, 0.2, key="features_x"), path=Path("x.st"), sha256="x"),
             ExpertFile(expert=tac, path=Path("t.st"), sha256="t")]
    B = 200
    state = np.zeros((B, 2, 16), np.float32)
    state[:, :, 9] = 0.09  # fingers open ...
    state[: B // 2, -1, 9] = 0.0  # ... except in the last frame of the first half: closed on nothing
    obs = {"features_x": np.ones((B, 2, 1), np.float32), "tactile_y": np.zeros((B, 2, 1), np.float32),
           "robot_state": state}
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    kw = dict(weights=[0.5, 0.5], sampler=SamplerConfig("ddpm"))
    closed = SilenceGate.from_options(True, gate_closed_width=0.005)
    res = ComposedPolicy(files, gate=closed, **kw).predict_chunk(obs, generator=gen())
    np.testing.assert_allclose(res.weights[: B // 2], [[0.5, 0.5]] * (B // 2), atol=1e-6)
    np.testing.assert_allclose(res.weights[B // 2:], [[1.0, 0.0]] * (B // 2), atol=1e-6)
    res = ComposedPolicy(files, gate=SilenceGate(), **kw).predict_chunk(obs, generator=gen())  # off: gated whatever the grip
    np.testing.assert_allclose(res.weights, [[1.0, 0.0]] * B, atol=1e-6)
    obs["features_x"][:] = 0.0  # a silent non-tactile expert is gated even in a closed grip
    res = ComposedPolicy(files, gate=closed, **kw).predict_chunk(obs, generator=gen())
    np.testing.assert_allclose(res.weights[: B // 2], [[0.0, 1.0]] * (B // 2), atol=1e-6)
    for bad, msg in ((-0.01, "finite number >= 0"), (float("nan"), "finite number >= 0")):
        with pytest.raises(ConsensusError, match=msg):
            SilenceGate.from_options(True, gate_closed_width=bad)
    with pytest.raises(ConsensusError, match="add gate_silent"):
        SilenceGate.from_options(False, gate_closed_width=0.005)


def test_dead_camera_gate_hands_over_to_the_live_cameras_expert(tmp_path):
    """--gate-dead-camera: a two-camera expert sits out while one of its cameras is black, so a one-camera
    expert with a small weight takes over; without the option it stays in (only all-black is silent)."""
    from pathlib import Path

    both = GaussianExpert(-0.2, 0.2, key="rgb_left")
    both.obs_keys = ["rgb_left", "rgb_right", "robot_state"]
    both.obs_shapes = {"rgb_left": (1,), "rgb_right": (1,), "robot_state": (16,)}
    files = [ExpertFile(expert=both, path=Path("rgb.st"), sha256="b"),
             ExpertFile(expert=GaussianExpert(0.3, 0.2, key="rgb_right"), path=Path("rgb_r.st"), sha256="r")]
    B = 300
    left = np.ones((B, 2, 1), np.float32)
    left[: B // 3] = 0.0  # the left camera black in the first third ...
    right = np.ones((B, 2, 1), np.float32)
    right[B // 3: 2 * B // 3] = left[B // 3: 2 * B // 3] = 0.0  # ... both black in the second
    obs = {"rgb_left": left, "rgb_right": right, "robot_state": np.zeros((B, 2, 16), np.float32)}
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    kw = dict(weights=[0.9, 0.1], sampler=SamplerConfig("ddpm"))
    dead = SilenceGate.from_options(True, gate_dead_camera=True)
    res = ComposedPolicy(files, gate=dead, **kw).predict_chunk(obs, generator=gen())
    third = B // 3
    np.testing.assert_allclose(res.weights[:third], [[0.0, 1.0]] * third, atol=1e-6)
    np.testing.assert_allclose(res.weights[third:], [[0.9, 0.1]] * (B - third), atol=1e-6)  # all silent: none gated
    assert abs(res.actions[:third].mean() - 0.3) < 0.02
    plain = ComposedPolicy(files, gate=SilenceGate(), **kw).predict_chunk(obs, generator=gen())
    np.testing.assert_allclose(plain.weights, [[0.9, 0.1]] * B, atol=1e-6)
    assert "black" in dead.describe() and dead.options()["gate_dead_camera"] is True
    assert "gate_dead_camera" not in SilenceGate().options()
    with pytest.raises(ConsensusError, match="add gate_silent"):
        SilenceGate.from_options(False, gate_dead_camera=True)
    ComposedPolicy(files[1:], gate=dead, weights=[1.0], sampler=SamplerConfig("ddpm"))  # one camera is enough
    files[1].expert.obs_keys = ["features_x", "robot_state"]
    with pytest.raises(ConsensusError, match="none of the experts reads a camera"):
        ComposedPolicy(files[1:], gate=dead, weights=[1.0], sampler=SamplerConfig("ddpm"))


def test_silence_gate_sees_noise_added_to_the_normalized_input():
    """The importance analysis perturbs normalized inputs; the gate reads them back in raw units, so a
    perturbation opens the exact-zero gate (as sensor noise would) and stays below a threshold above it."""
    B = 400
    obs = _half_silent(B)
    g = torch.Generator().manual_seed(0)

    def noisy_y(key, x):
        return x + 0.1 * torch.randn(x.shape, generator=g) if key == "features_y" else x

    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    exact = _gated_pair(True).predict_chunk(obs, generator=gen(), transform=noisy_y)
    np.testing.assert_allclose(exact.weights, [[0.5, 0.5]] * B, atol=1e-6)
    assert exact.info["gated"] == []
    floor = _gated_pair(True, threshold=0.5).predict_chunk(obs, generator=gen(), transform=noisy_y)
    np.testing.assert_allclose(floor.weights[: B // 2], [[1.0, 0.0]] * (B // 2), atol=1e-6)
    untouched = _gated_pair(True).predict_chunk(obs, generator=gen(), transform=lambda key, x: x)
    np.testing.assert_allclose(untouched.weights[: B // 2], [[1.0, 0.0]] * (B // 2), atol=1e-6)


def _refused_on_load(m, msg: str, **edits) -> None:
    """The manifest at m, edited (a value of None deletes the key), fails to load with msg."""
    bad = json.loads(m.read_text())
    for key, value in edits.items():
        bad.pop(key) if value is None else bad.__setitem__(key, value)
    m.write_text(json.dumps(bad))
    with pytest.raises(ConsensusError, match=msg):
        load_policy(m)


def test_silence_gate_round_trips_through_the_manifest(trained_split_experts, tmp_path):
    (pa, _, _), (pb, _, _) = trained_split_experts["a"], trained_split_experts["b"]
    m = tmp_path / "policy.json"
    write_manifest(m, [load_expert(pa), load_expert(pb)], weights=[0.5, 0.5])
    assert "gate_silent" not in json.loads(m.read_text()) and not load_policy(m).gate_silent
    write_manifest(m, [load_expert(pa), load_expert(pb)], weights=[0.5, 0.5], gate=SilenceGate())
    assert json.loads(m.read_text())["gate_silent"] is True and load_policy(m).gate_silent
    _refused_on_load(m, "gate_silent must be true or false, got 'yes'", gate_silent="yes")
    # the threshold and the closed width: written only when set, read back, checked (the dead-camera rule:
    # tests/test_router.py, on camera experts)
    files = [load_expert(pa), load_expert(pb)]
    for key, value, bads in (
            ("gate_threshold", 0.5, (("high", "must be a number"), (-1, "must be >= 0, got -1"))),
            ("gate_closed_width", 0.005, ((True, "must be a number"), (float("inf"), "must be")))):
        write_manifest(m, files, weights=[0.5, 0.5], gate=SilenceGate())
        assert key not in json.loads(m.read_text()) and not getattr(load_policy(m), key)
        write_manifest(m, files, weights=[0.5, 0.5], gate=SilenceGate.from_options(True, **{key: value}))
        assert json.loads(m.read_text())[key] == value and getattr(load_policy(m), key) == value
        with pytest.raises(ConsensusError, match="add gate_silent"):
            write_manifest(tmp_path / "other.json", files, weights=[0.5, 0.5],
                           gate=SilenceGate.from_options(False, **{key: value}))
        assert not (tmp_path / "other.json").exists()
        _refused_on_load(m, "add gate_silent", gate_silent=None)
        for bad_value, msg in bads:
            write_manifest(m, files, weights=[0.5, 0.5], gate=SilenceGate.from_options(True, **{key: value}))
            _refused_on_load(m, msg, **{key: bad_value})
