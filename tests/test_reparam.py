"""The observation statistics move without moving the policy (``obs_norm_preserve``, issue #24).

A running normalizer that changes under a fixed policy changes π(a|s) outside TRPO's trust
region; at InvertedPendulum-v5's maximum the cart position's std halved over 45 iterations and
the sampled policy began to fall. With ``obs_norm_preserve`` the statistics switch once an
iteration and the input layers absorb the switch (``optexp.models.reparam``).
"""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import optexp
from optexp.agent import ActingNetwork
from optexp.config import make_config
from optexp.core.normalization import RunningNormalizer
from optexp.models.policies import GaussianPolicy
from optexp.models.reparam import (
    absorbed_fraction,
    input_layer,
    move_kl,
    preserve_function,
    sync_preserving,
    unclipped,
)
from optexp.models.values import ValueFunction
from optexp.run.build import build
from optexp.run.logger import is_timing


def _stats(rng, d):
    return rng.normal(size=d), np.exp(rng.normal(size=d))  # (mean, inv_std)


def _layer_and_inputs(seed: int):
    """A float64 5 → 7 layer, two random statistics and 32 raw observations normalized by
    each: (layer, old, new, z_old [32, 5], z_new [32, 5])."""
    rng = np.random.default_rng(seed)
    lay = nn.Linear(5, 7).double()
    old, new = _stats(rng, 5), _stats(rng, 5)
    x = rng.normal(size=(32, 5))
    z0 = torch.from_numpy((x - old[0]) * old[1])
    z1 = torch.from_numpy((x - new[0]) * new[1])
    return lay, old, new, z0, z1


def test_preserve_function_is_exact_against_the_direct_computation():
    """W'z' + b' = Wz + b for z = (x − μ)s, z' = (x − μ')s', in float64 (no clipping)."""
    lay, old, new, z0, z1 = _layer_and_inputs(0)
    with torch.no_grad():
        before = lay(z0)
        preserve_function(lay, old, new)
        after = lay(z1)
    torch.testing.assert_close(after, before, rtol=1e-12, atol=1e-12)
    assert not torch.allclose(lay(z0), before)  # the layer did change


def _raw_function(norm: RunningNormalizer, pol: nn.Module, vf: nn.Module, x: np.ndarray):
    with torch.no_grad():
        z = torch.from_numpy(norm(x))
        d = pol(z)
        return d.mean.clone(), d.log_std.clone(), vf(z).clone()


def test_sync_keeps_the_policy_and_value_function_of_the_raw_observation():
    """A tanh-MLP Gaussian policy and value function: the mean, σ and V of raw observations are
    unchanged (float32 rounding only) across a sync that moves the statistics by a lot."""
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    pol, vf = (
        GaussianPolicy(obs_dim=4, act_dim=2, hidden=(16, 16)),
        ValueFunction(4, hidden=(16, 16)),
    )
    with torch.no_grad():  # an output layer at the 0.01 init would hide a wrong input layer
        pol.mean_net[-1].weight.mul_(100.0)
    norm = RunningNormalizer(4)
    norm.update(rng.normal(0.0, 1.0, size=(500, 4)))
    norm.sync()
    x = rng.normal(0.5, 1.5, size=(64, 4))
    before = _raw_function(norm, pol, vf, x)
    norm.update(rng.normal(2.0, 3.0, size=(1000, 4)))  # mean → ≈1.3, std ≈ 2.7
    torch.testing.assert_close(_raw_function(norm, pol, vf, x), before)  # frozen until sync
    sync_preserving(norm, [pol, vf])
    m, s = norm.stats()
    assert np.all(np.abs(m - 1.33) < 0.3) and np.all(np.abs(1 / s - 2.7) < 0.5)
    after = _raw_function(norm, pol, vf, x)
    for a, b in zip(after, before, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    # the same sync without rewriting the layers changes the function by far more than that
    pol2, vf2 = (
        GaussianPolicy(obs_dim=4, act_dim=2, hidden=(16, 16)),
        ValueFunction(4, hidden=(16, 16)),
    )
    pol2.load_state_dict(pol.state_dict())
    vf2.load_state_dict(vf.state_dict())
    norm.update(rng.normal(-3.0, 0.5, size=(3000, 4)))
    moved = _raw_function(norm, pol2, vf2, x)
    norm.sync()
    assert (_raw_function(norm, pol2, vf2, x)[0] - moved[0]).abs().max() > 1e-2


def test_the_normalizer_follows_until_the_first_sync_and_its_state_round_trips():
    rng = np.random.default_rng(2)
    norm = RunningNormalizer(3)
    x = rng.normal(size=(4, 3))
    norm.update(rng.normal(size=(50, 3)))
    first = norm(x)
    norm.update(rng.normal(3.0, 2.0, size=(50, 3)))
    assert not np.allclose(norm(x), first)  # before any sync: the running statistics
    norm.sync()
    synced = norm(x)
    norm.update(rng.normal(-5.0, 9.0, size=(50, 3)))
    np.testing.assert_array_equal(norm(x), synced)  # frozen
    other = RunningNormalizer(3)
    other.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(other(x), synced)
    np.testing.assert_array_equal(other.mean, norm.mean)  # the running sums travel too
    old = norm.state_dict()
    del old["frozen"]  # a checkpoint from before the option: the running statistics act
    other.load_state_dict(old)
    direct = ((x - norm.mean) / np.sqrt(norm.var + norm.eps)).astype(np.float32)
    np.testing.assert_array_equal(other(x), direct)


def test_a_network_without_an_mlp_input_layer_is_refused():
    conv = nn.Sequential(nn.Conv2d(1, 2, 3))
    assert input_layer(conv) is None
    norm = RunningNormalizer(4)
    with pytest.raises(ValueError, match="mlp torso; Sequential has none"):
        sync_preserving(norm, [conv])


def _frozen_policy_iterations(preserve: bool, n: int = 4):
    """Iterations of default cart-pole TRPO whose policy step is undone each time; the acting
    network's mean action on fixed raw observations after each iteration."""
    cfg = make_config({"obs_norm_preserve": preserve, "num_envs": 4, "steps_per_iter": 400})
    c = build(cfg)
    algo = c.algo
    step = algo.rule.step

    def undone(problem):
        saved = [p.detach().clone() for p in algo.policy.parameters()]
        st = step(problem)
        with torch.no_grad():
            for p, s in zip(algo.policy.parameters(), saved, strict=True):
                p.copy_(s)
        return st

    algo.rule.step = undone
    d = c.env.single_observation_space.shape[0]
    out, means = [], []
    try:
        for i in range(n):
            algo.iteration()
            if i == 0:  # raw observations well inside the clip (±10 normalized)
                m, s = algo.normalizer.stats()
                x = m + np.random.default_rng(3).normal(0.0, 1.0, size=(16, d)) / s
            net = ActingNetwork(
                policy=algo.policy,
                normalizer=algo.normalizer,
                action_space=c.env.single_action_space,
            )
            with torch.no_grad():
                out.append(algo.policy(net.normalized(torch.from_numpy(x))).mean.clone())
            means.append(algo.normalizer.stats()[0].copy())
    finally:
        c.env.close()
    return out, means


@pytest.mark.parametrize("preserve", [True, False])
def test_without_a_policy_step_the_policy_stays_put_only_when_preserved(preserve):
    """The statistics move between iterations in both cases; with the option the policy of
    the raw observation does not (to float32 rounding), without it it moves."""
    out, means = _frozen_policy_iterations(preserve)
    assert np.abs(means[-1] - means[0]).max() > 1e-3  # the statistics did move
    drift = max(float((o - out[0]).abs().max()) for o in out[1:])
    if preserve:
        assert drift < 1e-5, drift
    else:
        assert drift > 1e-4, drift


def test_resume_is_bit_for_bit_with_the_option(tmp_path):
    kw = {"progress": False, "num_envs": 4, "steps_per_iter": 800, "obs_norm_preserve": True}
    full = optexp.train(out=str(tmp_path / "full"), iters=3, **kw)
    optexp.train(out=str(tmp_path / "part"), iters=1, **kw)
    resumed = optexp.train(resume=tmp_path / "part", iters=3, progress=False)
    strip = lambda rows: [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]
    assert strip(resumed.rows) == strip(full.rows)


def test_each_iteration_keeps_what_the_step_and_the_fit_made_of_the_batch():
    """After an iteration, π and V of the batch's raw observations are those the policy step
    and the value fit left on the batch's normalized ones: the sync comes after both and
    rewrites both networks (a sync before the fit, or one that skips V, fails this)."""
    cfg = make_config({"obs_norm_preserve": True, "num_envs": 4, "steps_per_iter": 400})
    c = build(cfg)
    algo = c.algo
    norm = algo.normalizer
    collect, step, fit = algo.source.collect, algo.rule.step, algo.fitter.fit
    seen: dict = {}

    def collect_(policy):
        sample = collect(policy)
        seen["stats"] = tuple(a.copy() for a in norm.stats())  # what the batch acted with
        seen["obs"] = sample.batch.obs
        return sample

    def step_(problem):
        st = step(problem)
        with torch.no_grad():
            seen["pi"] = algo.policy(seen["obs"]).mean.clone()
        return st

    def fit_(obs, targets):
        st = fit(obs, targets)
        with torch.no_grad():
            seen["v"] = algo.vf(obs).clone()
        return st

    algo.source.collect, algo.rule.step, algo.fitter.fit = collect_, step_, fit_
    moved = 0.0
    try:
        algo.iteration()  # the first sync freezes the statistics; from here on they switch
        for _ in range(3):
            algo.iteration()
            mu, s = seen["stats"]
            z0 = seen["obs"].double().numpy()
            raw = z0 / s + mu
            z1 = norm(raw)
            keep = torch.from_numpy(
                (np.abs(z0) < norm.clip - 1e-3).all(1) & (np.abs(z1) < norm.clip - 1e-3).all(1)
            )
            m1, s1 = norm.stats()
            moved = max(moved, float(np.abs(m1 - mu).max()), float(np.abs(np.log(s1 / s)).max()))
            with torch.no_grad():
                pi = algo.policy(torch.from_numpy(z1)).mean
                v = algo.vf(torch.from_numpy(z1))
            torch.testing.assert_close(pi[keep], seen["pi"][keep], rtol=1e-4, atol=1e-5)
            scale = float(seen["v"].abs().max()) + 1.0
            torch.testing.assert_close(v[keep], seen["v"][keep], rtol=1e-5, atol=1e-5 * scale)
    finally:
        c.env.close()
    assert moved > 1e-2, moved  # the statistics did move under the check


def test_a_feature_that_was_constant_is_not_blown_up():
    """A contact force is 0 until the first contact: its frozen 1/std is 1/√eps = 10⁴ and every
    nonzero value it takes is clipped. When it starts to vary its column is left as it is (a
    rewrite by s/s' ≈ 7000 saturated 98% of a 64-unit layer); the other columns are rewritten."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    pol = GaussianPolicy(obs_dim=4, act_dim=2, hidden=(64, 64))
    norm = RunningNormalizer(4)
    a = rng.normal(size=(2000, 4))
    a[:, 3] = 0.0
    norm.update(a)
    sync_preserving(norm, [pol])
    assert norm.stats()[1][3] > 1e3  # the constant feature's frozen 1/std
    norm.update(rng.normal(size=(2000, 4)))
    (m0, s0), (m1, s1) = norm.stats(), (norm.mean, 1.0 / np.sqrt(norm.var + norm.eps))
    lay = pol.mean_net[0]
    w0, b0 = lay.weight.detach().double().clone(), lay.bias.detach().double().clone()
    sync_preserving(norm, [pol])
    w1 = lay.weight.detach().double()
    torch.testing.assert_close(w1[:, 3], w0[:, 3])  # left as it was
    torch.testing.assert_close(w1[:, :3], w0[:, :3] * torch.from_numpy(s0[:3] / s1[:3]))
    shift = torch.from_numpy(s0[:3] * (m1[:3] - m0[:3]))
    torch.testing.assert_close(lay.bias.detach().double(), b0 + w0[:, :3] @ shift)
    assert preserve_function(nn.Linear(4, 2), (m0, s0), (m1, s1)).tolist() == [3]
    # absorbing a share (obs_norm_absorb=floor) leaves that column alone too, and blends the rest
    part = nn.Linear(4, 2).double()
    wp, bp = part.weight.detach().clone(), part.bias.detach().clone()
    assert preserve_function(part, (m0, s0), (m1, s1), fraction=0.3).tolist() == [3]
    torch.testing.assert_close(part.weight.detach()[:, 3], wp[:, 3])
    blend = torch.from_numpy(0.7 + 0.3 * s0[:3] / s1[:3])
    torch.testing.assert_close(part.weight.detach()[:, :3], wp[:, :3] * blend)
    torch.testing.assert_close(part.bias.detach(), bp + 0.3 * (wp[:, :3] @ shift))


def test_the_acting_network_normalizes_with_the_acting_statistics():
    """Between a sync and the next, evaluation and export normalize as the sampler does."""
    rng = np.random.default_rng(4)
    norm = RunningNormalizer(3)
    norm.update(rng.normal(size=(100, 3)))
    norm.sync()
    norm.update(rng.normal(4.0, 3.0, size=(100, 3)))  # running ≠ acting now
    pol = GaussianPolicy(obs_dim=3, act_dim=1, hidden=(8,))
    net = ActingNetwork(policy=pol, normalizer=norm, action_space=gym.spaces.Box(-1.0, 1.0, (1,)))
    x = rng.normal(size=(16, 3))
    np.testing.assert_array_equal(net.normalized(torch.from_numpy(x)).numpy(), norm(x))


# ---- obs_norm_absorb=floor: absorb only the share of the move the information floor removed


@pytest.mark.parametrize("fraction", [0.0, 0.3, 1.0])
def test_partial_absorption_is_the_convex_combination_of_the_two_outputs(fraction):
    """W(α)z' + b(α) = (1 − α)(Wz' + b) + α(Wz + b) on every raw observation (float64)."""
    lay, old, new, z0, z1 = _layer_and_inputs(4)
    with torch.no_grad():
        kept, moved = lay(z0), lay(z1)
        preserve_function(lay, old, new, fraction=fraction)
        after = lay(z1)
    torch.testing.assert_close(after, (1 - fraction) * moved + fraction * kept, rtol=0, atol=1e-12)


def test_absorbed_fraction_closed_form():
    assert absorbed_fraction(0.01, 0.01) == 0.0  # full information: the move is left alone
    assert absorbed_fraction(0.0025, 0.01) == pytest.approx(0.5)  # √(1/4)
    assert absorbed_fraction(0.0, 0.01) == 1.0  # no information: all absorbed
    assert absorbed_fraction(float("nan"), 0.01) == 1.0
    assert absorbed_fraction(0.02, 0.01) == 0.0  # never negative
    with pytest.raises(ValueError, match="max_kl"):
        absorbed_fraction(0.01, 0.0)


def _linear_policy_and_stats(seed: int):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    pol = GaussianPolicy(obs_dim=3, act_dim=2, hidden=())  # mean = W z + b: linear in z
    with torch.no_grad():
        pol.mean_net[0].weight.normal_()
        pol.log_std.fill_(-0.7)
    old, new = _stats(rng, 3), _stats(rng, 3)
    x = old[0] + rng.normal(size=(64, 3)) / old[1]  # inside the clip under both
    z0 = torch.from_numpy((x - old[0]) * old[1]).float()
    return pol, old, new, x, z0


def test_move_kl_against_the_closed_form_gaussian_kl():
    """KL of the unabsorbed move, against ½ Σ Δm²/σ² computed from the raw observations; and,
    the mean being linear, the share α leaves (1 − α)² of it: with α = 1 − √(δ'/δ) the move's
    KL shrinks by exactly δ'/δ, as the trust region does."""
    pol, old, new, x, z0 = _linear_policy_and_stats(5)
    lay = pol.mean_net[0]
    w = lay.weight.detach().double().numpy()
    b = lay.bias.detach().double().numpy()
    m0 = ((x - old[0]) * old[1]) @ w.T + b
    m1 = ((x - new[0]) * new[1]) @ w.T + b
    sigma2 = np.exp(-1.4)
    exact = float((0.5 * ((m1 - m0) ** 2).sum(1) / sigma2).mean())
    with torch.no_grad():
        before = pol(z0)
    assert move_kl(pol, before, z0, old, new, clip=100.0) == pytest.approx(exact, rel=1e-4)
    fraction = absorbed_fraction(0.0016, 0.01)  # δ'/δ = 0.16
    preserve_function(lay, old, new, clip=100.0, fraction=fraction)
    got = move_kl(pol, before, z0, old, new, clip=100.0)
    assert got == pytest.approx(0.16 * exact, rel=1e-4)


def test_floor_absorption_needs_a_trust_region_with_a_floor():
    import dataclasses

    from optexp.errors import ConfigError

    # without a floor the config refuses floor as inert (below); the build guards a config
    # made around that check
    off = make_config({"obs_norm_preserve": True, "adv_scale_floor": 0.0})
    with pytest.raises(ConfigError, match="obs_norm_absorb=floor"):
        build(dataclasses.replace(off, obs_norm_absorb="floor"))
    with pytest.raises(ConfigError, match=r"'floor' has no effect .* --adv-scale-floor > 0"):
        make_config({"obs_norm_preserve": True, "obs_norm_absorb": "floor",
                     "adv_scale_floor": 0.0})  # fmt: skip
    with pytest.raises(ConfigError, match="--obs-norm-absorb 'floor' has no effect"):
        make_config({"obs_norm_absorb": "floor"})  # without obs_norm_preserve


@pytest.mark.parametrize(("absorb", "floor"), [("all", 0.02), ("floor", 0.02), ("floor", 1.0)])
def test_the_move_is_logged_and_absorbed_as_the_floor_says(absorb, floor):
    """progress.csv's obs_norm_absorbed is 1 − √(δ'/δ) of the iteration's kl_limit (1 with
    all) and kl_obs_norm the KL the move left: ≈ 0 when all is absorbed, > 0 where a share is
    left (a floor of 1 makes these batches look half uninformed, 0.5 < α < 0.7: the share must
    reach the layers, not only the log)."""
    kw = {"progress": False, "num_envs": 4, "steps_per_iter": 400, "obs_norm_preserve": True}
    res = optexp.train(iters=4, obs_norm_absorb=absorb, adv_scale_floor=floor, **kw)
    for row in res.rows:
        want = 1.0 if absorb == "all" else absorbed_fraction(row["kl_limit"], 0.01)
        assert row["obs_norm_absorbed"] == pytest.approx(want, abs=1e-12)
        if want == 1.0:
            assert row["kl_obs_norm"] < 1e-9
    later = res.rows[1:]  # the first sync moves nothing (the statistics followed the batch)
    if absorb == "floor" and floor == 0.02:
        assert max(r["obs_norm_absorbed"] for r in later) == 0.0  # batches with information
        assert min(r["kl_obs_norm"] for r in later) > 1e-7
    if floor == 1.0:
        assert all(0.3 < r["obs_norm_absorbed"] < 0.9 for r in later)
        assert min(r["kl_obs_norm"] for r in later) > 1e-8  # ≈ 0 if all were absorbed


def test_the_move_is_measured_on_unclipped_states_only():
    """A clipped row's raw observation cannot be recovered (z/s + μ): move_kl refuses it, and
    unclipped() keeps the rows without a feature at ±clip; no rows → NaN, not 0."""
    pol, old, new, _, z0 = _linear_policy_and_stats(5)
    z = z0.clone()
    z[3, 1] = 10.0  # at the clip
    rows = unclipped(z, clip=10.0)
    assert rows.shape[0] == z.shape[0] - 1 and not bool((rows == 10.0).any())
    with torch.no_grad():
        before = pol(z)
    with pytest.raises(ValueError, match="unclipped rows"):
        move_kl(pol, before, z, old, new, clip=10.0)
    assert math.isnan(move_kl(pol, None, z[:0], old, new, clip=10.0))


# ---- obs_norm_absorb=floor_live: live statistics after batches the floor left whole


def test_release_makes_the_running_statistics_act_again():
    rng = np.random.default_rng(3)
    norm = RunningNormalizer(2)
    norm.update(rng.normal(size=(50, 2)))
    norm.sync()
    frozen = norm.stats()
    norm.update(rng.normal(loc=3.0, size=(50, 2)))
    np.testing.assert_array_equal(norm.stats()[0], frozen[0])  # frozen: the update is not seen
    norm.release()
    np.testing.assert_array_equal(norm.stats()[0], norm.mean)  # live again
    norm.update(rng.normal(loc=-3.0, size=(50, 2)))
    np.testing.assert_array_equal(norm.stats()[0], norm.mean)
    assert "frozen" not in norm.state_dict()  # a resumed run is live too


def _final_policy(tmp_path, name, **kw):
    """The policy's parameters after 4 cart-pole iterations, and the run's progress rows."""
    out = tmp_path / name
    res = optexp.train(iters=4, progress=False, num_envs=4, steps_per_iter=400, out=str(out), **kw)
    net = optexp.load(str(out)).net
    return torch.cat([p.detach().flatten() for p in net.policy.parameters()]), res.rows


def test_floor_live_is_the_plain_normalizer_while_the_floor_leaves_the_trust_region_whole(
    tmp_path,
):
    """With a floor that never binds (α = 0 on every batch) floor_live acts with live
    statistics throughout: bit for bit the run without obs_norm_preserve. floor keeps them
    frozen per batch and so differs; with a floor that binds on every batch (α > 0) floor_live
    freezes as floor does and equals it bit for bit."""
    never = {"adv_scale_floor": 1e-12}
    plain, _ = _final_policy(tmp_path, "plain", obs_norm_preserve=False, **never)
    live, rows = _final_policy(
        tmp_path, "live", obs_norm_preserve=True, obs_norm_absorb="floor_live", **never
    )
    frozen, _ = _final_policy(
        tmp_path, "frozen", obs_norm_preserve=True, obs_norm_absorb="floor", **never
    )
    assert all(r["obs_norm_absorbed"] == 0.0 for r in rows)  # the floor never bound
    assert torch.equal(live, plain)
    assert not torch.equal(frozen, plain)
    always = {"adv_scale_floor": 1.0, "obs_norm_preserve": True}
    a, rows = _final_policy(tmp_path, "live1", obs_norm_absorb="floor_live", **always)
    assert all(r["obs_norm_absorbed"] > 0.0 for r in rows)  # the floor bound every batch
    b, _ = _final_policy(tmp_path, "floor1", obs_norm_absorb="floor", **always)
    assert torch.equal(a, b)


def test_a_live_batchs_drift_is_absorbed_from_the_statistics_it_started_with():
    """sync_preserving(start=S₀) after live updates moved the statistics S₀ → S₁: the layer's
    output on raw observations is (1 − α)·(output under S₁) + α·(output under S₀), as for a
    frozen batch's move; without ``start`` the acting statistics were already S₁ and nothing
    is absorbed."""
    rng = np.random.default_rng(11)
    for with_start in (True, False):
        torch.manual_seed(0)
        net = GaussianPolicy(obs_dim=3, act_dim=2, hidden=())  # mean = W z + b
        norm = RunningNormalizer(3, clip=100.0)
        norm.update(rng.normal(size=(200, 3)))
        norm.sync()
        norm.release()  # live
        s0 = tuple(a.copy() for a in norm.stats())
        norm.update(rng.normal(loc=2.0, scale=3.0, size=(200, 3)))  # the batch's drift
        s1 = norm.stats()
        x = rng.normal(size=(16, 3))

        def out(stats, net=net, x=x):
            with torch.no_grad():
                return net.mean_net(torch.from_numpy((x - stats[0]) * stats[1]).float()).double()

        under0, under1 = out(s0), out(s1)
        sync_preserving(norm, [net], 0.4, start=s0 if with_start else None)
        after = out(norm.stats())
        want = 0.6 * under1 + 0.4 * under0 if with_start else under1
        torch.testing.assert_close(after, want, rtol=0, atol=1e-5)


def test_released_survives_a_checkpoint():
    norm = RunningNormalizer(2)
    norm.update(np.ones((3, 2)))
    norm.sync()
    norm.release()
    back = RunningNormalizer(2)
    back.load_state_dict(norm.state_dict())
    assert back.released and not RunningNormalizer(2).released
    back.sync()
    assert not back.released


def test_floor_live_hands_the_live_batchs_start_to_the_sync(monkeypatch):
    """The wiring: a batch after one the floor left whole (α = 0) acts live, and its sync
    measures the move from the statistics it started with (its move KL is not measured: NaN);
    a frozen batch's sync gets no start."""
    import optexp.algos.policy_gradient as pg

    seen = []
    real = pg.sync_preserving

    def spy(norm, nets, fraction=1.0, start=None):
        seen.append(start)
        return real(norm, nets, fraction, start=start)

    monkeypatch.setattr(pg, "sync_preserving", spy)
    cfg = make_config(
        {"obs_norm_preserve": True, "obs_norm_absorb": "floor_live", "adv_scale_floor": 1e-12,
         "num_envs": 4, "steps_per_iter": 400}
    )  # fmt: skip
    algo = build(cfg).algo
    norm = algo.source.normalizer
    first = algo.iteration()  # never released before: not live
    assert seen[-1] is None and norm.released  # α = 0: released for the next batch
    before = tuple(a.copy() for a in norm.stats())
    second = algo.iteration()
    assert seen[-1] is not None
    for a, b in zip(seen[-1], before, strict=True):
        np.testing.assert_array_equal(a, b)
    assert math.isnan(second.extra["kl_obs_norm"]) and not math.isnan(first.extra["kl_obs_norm"])
    algo.rule.adv_scale_floor = 1.0  # the floor binds: α > 0, frozen for the next batch
    algo.iteration()
    assert not norm.released
    algo.iteration()
    assert seen[-1] is None  # a frozen batch: the acting statistics are its start
