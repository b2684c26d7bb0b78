"""Atari (sec. 3.8.2, 3.13): preprocessing, factored actions, CNN, uint8 storage, state cloning.

The long replay checks (1000 steps on each Table 1 game) run with OPTEXP_SLOW=1; CI runs Pong.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os

import numpy as np
import pytest
import torch

ale_py = pytest.importorskip("ale_py")
cv2 = pytest.importorskip("cv2")

import gymnasium as gym  # noqa: E402

from optexp.core.distributions import FactoredCategorical  # noqa: E402
from optexp.data import FrameStacks  # noqa: E402
from optexp.envs.atari import episode_seed  # noqa: E402
from optexp.envs.atari_actions import FactoredActions  # noqa: E402
from optexp.envs.atari_ids import TABLE1_GAMES, resolve_alias  # noqa: E402
from optexp.envs.make import make_env  # noqa: E402
from optexp.errors import EnvError  # noqa: E402
from optexp.models.policies import make_policy  # noqa: E402
from optexp.models.values import ValueFunction  # noqa: E402
from optexp.sampling.single_path import SinglePathSampler  # noqa: E402

SLOW = pytest.mark.skipif(not os.environ.get("OPTEXP_SLOW"), reason="slow: set OPTEXP_SLOW=1")
SIZES = {
    "BeamRider": (3, 2, 2),
    "Breakout": (3, 2),
    "Enduro": (3, 2, 2),
    "Pong": (3, 2),
    "Qbert": (3, 3, 2),
    "Seaquest": (3, 3, 2),
    "SpaceInvaders": (3, 2),
}


def _random_actions(space: gym.spaces.MultiDiscrete, n: int, rng: np.random.Generator):
    return rng.integers(space.nvec, size=(n, len(space.nvec)))


def _gym_pipeline(game: str, noop_max: int = 0) -> gym.Env:
    """Gymnasium's own Mnih pipeline, built independently of optexp."""
    gym.register_envs(ale_py)
    env = gym.make(
        f"ALE/{game}-v5", frameskip=1, repeat_action_probability=0.0, full_action_space=True
    )
    env = gym.wrappers.AtariPreprocessing(env, noop_max=noop_max, frame_skip=4, screen_size=84)
    return gym.wrappers.FrameStackObservation(env, 4, padding_type="zero")


# --- ids and the action mapping -------------------------------------------------------------


def test_short_names_resolve_to_ale_ids():
    assert resolve_alias("pong") == "ALE/Pong-v5"
    assert resolve_alias("space_invaders") == "ALE/SpaceInvaders-v5"
    assert resolve_alias("BeamRider") == "ALE/BeamRider-v5"
    assert resolve_alias("ALE/Qbert-v5") == "ALE/Qbert-v5"
    assert resolve_alias("Hopper-v5") is None and resolve_alias("nogame") is None


@pytest.mark.parametrize("game", TABLE1_GAMES)
def test_factored_actions_for_every_table1_game(game):
    from ale_py import Action, AtariEnv

    fa = FactoredActions.for_game(f"ALE/{game}-v5")
    assert fa.sizes == SIZES[game]
    full = list(Action)
    env = gym.make(f"ALE/{game}-v5")
    minimal = set(env.unwrapped.ale.getMinimalActionSet())
    env.close()
    # every factored action maps to the ALE action with exactly its (h, v, fire) components
    for flat, combo in enumerate(itertools.product(*fa.values)):
        hvf = dict(zip(fa.names, combo, strict=True))
        want = AtariEnv.map_action_idx(
            hvf.get("horizontal", 0), hvf.get("vertical", 0), bool(hvf.get("fire", 0))
        )
        assert full[fa.table[flat]] == want
        idx = np.array([np.unravel_index(flat, fa.sizes)])
        assert fa.to_ale(idx)[0] == fa.table[flat]
    # the reduced product covers the game's minimal action set
    assert minimal <= {full[i] for i in fa.table}
    assert len(set(fa.table.tolist())) == len(fa.table)


def test_unfactored_option_is_the_full_action_set():
    env = make_env("pong", 2, seed=0, factored=False)
    assert env.single_action_space.nvec.tolist() == [18]
    env.step(np.array([[3], [17]]))
    env.close()


def test_bad_options_are_refused_in_one_line():
    with pytest.raises(EnvError, match="unknown Atari option 'frame_skip'"):
        make_env("pong", 1, frame_skip=2)
    with pytest.raises(EnvError, match="sticky must be in"):
        make_env("pong", 1, sticky=2.0)
    with pytest.raises(EnvError, match="ale_clone"):
        make_env("pong", 1, backend="ale_clone", fire_reset=True)


# --- preprocessing on real frames -----------------------------------------------------------


@pytest.mark.parametrize("backend", ["ale", "ale_clone"])
@pytest.mark.parametrize("game", ["Pong", "Breakout"])
def test_preprocessing_matches_gymnasium(backend, game):
    """Frames, stacking, max over frames and rewards equal Gymnasium's AtariPreprocessing +
    FrameStackObservation on the same emulator seed (no-op starts off: they draw from
    different RNGs)."""
    env = make_env(game, 1, seed=5, backend=backend, noop_max=0)
    ref = _gym_pipeline(game)
    o_ref, _ = ref.reset(seed=episode_seed(5, 0, 0))
    o = env.reset(seed=5)
    assert o.shape == (1, 4, 84, 84) and o.dtype == np.uint8
    assert np.array_equal(o[0], o_ref)
    assert not o[0, :3].any()  # the first stack: three zero frames, then the reset frame
    rng = np.random.default_rng(1)
    table, sizes = env.actions.table, env.actions.sizes
    prev = o
    for _ in range(150):
        a = _random_actions(env.single_action_space, 1, rng)
        res = env.step(a)
        o_ref, r_ref, term, trunc, _ = ref.step(int(table[np.ravel_multi_index(a[0], sizes)]))
        assert np.array_equal(res.final_obs[0], o_ref)
        assert res.score[0] == r_ref and res.rewards[0] == np.sign(r_ref)
        assert res.terminated[0] == term and res.truncated[0] == trunc
        assert np.array_equal(res.final_obs[0, :3], prev[0, 1:])  # the last 4 frames
        prev = res.obs
        if term or trunc:
            break
    env.close()


def test_rewards_clipped_for_learning_scores_kept():
    """Space Invaders pays 5-30 points an invader: learning sees sign(r), returns the score."""
    for clip in (True, False):
        env = make_env("space_invaders", 2, seed=0, noop_max=0, clip_rewards=clip)
        rng = np.random.default_rng(0)
        scores, rewards = [], []
        for _ in range(300):
            r = env.step(_random_actions(env.single_action_space, 2, rng))
            scores.append(r.score)
            rewards.append(r.rewards)
        s, rw = np.concatenate(scores), np.concatenate(rewards)
        assert s.max() > 1
        assert np.array_equal(rw, np.sign(s) if clip else s)
        env.close()


def test_newest_frame_is_the_max_of_the_last_two_frames_resized():
    """One agent step = 4 emulator frames; the frame is the pixel-wise max of the last two
    grayscale frames, resized to 84×84 (INTER_AREA), computed here from the raw emulator."""
    env = make_env("breakout", 1, seed=2, noop_max=0)
    env.reset(seed=2)
    gym.register_envs(ale_py)
    raw = gym.make(
        "ALE/Breakout-v5", frameskip=1, repeat_action_probability=0.0, full_action_space=True
    )
    raw.reset(seed=episode_seed(2, 0, 0))
    ale = raw.unwrapped.ale
    rng = np.random.default_rng(3)
    for _ in range(60):
        a = _random_actions(env.single_action_space, 1, rng)
        res = env.step(a)
        frames = []
        for _ in range(4):
            raw.step(int(env.actions.to_ale(a)[0]))
            frames.append(ale.getScreenGrayscale())
        pooled = np.maximum(frames[-2], frames[-1])
        want = cv2.resize(pooled, (84, 84), interpolation=cv2.INTER_AREA)
        assert np.array_equal(res.obs[0, -1], want)
    env.close()


@pytest.mark.parametrize("backend", ["ale", "ale_clone"])
def test_noop_starts_are_states_reached_by_noops(backend):
    """With noop_max = 30 each episode starts k ∈ [0, 30] no-op *frames* after the emulator's
    reset (Gymnasium's convention); the reset stack is three zero frames and that frame; different
    seeds give different k."""
    gym.register_envs(ale_py)
    # Seaquest: its screen changes every frame from the start (Pong's is still for ~60 frames)
    raw = gym.make(
        "ALE/Seaquest-v5", frameskip=1, repeat_action_probability=0.0, full_action_space=True
    )
    raw.reset(seed=0)
    ale = raw.unwrapped.ale

    def frame() -> np.ndarray:
        return cv2.resize(ale.getScreenGrayscale(), (84, 84), interpolation=cv2.INTER_AREA)

    cands = [frame()]
    for _ in range(30):
        raw.step(0)
        cands.append(frame())
    ks = set()
    for seed in range(8):
        env = make_env("seaquest", 1, seed=seed, noop_max=30, backend=backend)
        o = env.reset(seed=seed)[0]
        assert not o[:3].any()
        k = [i for i, c in enumerate(cands) if np.array_equal(c, o[-1])]
        assert k, f"seed {seed}: the reset frame is no state reached by <= 30 no-op frames"
        ks.add(k[0])
        env.close()
    assert len(ks) >= 3


# --- the network and the distribution ---------------------------------------------------------


def test_cnn_parameter_count():
    torch.manual_seed(0)
    space = gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    pi = make_policy(space, gym.spaces.MultiDiscrete([3, 3, 2]), (20,), torso="cnn")
    n = sum(p.numel() for p in pi.parameters())
    # conv 4→16 4×4/2: 1,040; conv 16→16 4×4/2: 4,112; fc 16·9·9→20: 25,940; logits 20→8: 168
    assert n == 1_040 + 4_112 + 25_940 + 168 == 31_260
    assert abs(n - 33_500) / 33_500 < 0.07  # the thesis: about 33,500
    vf = ValueFunction(1, hidden=(20,), torso="cnn", obs_shape=(4, 84, 84))
    assert sum(p.numel() for p in vf.parameters()) == 31_113
    x = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    d = pi(x)
    assert d.logits.shape == (3, 8)
    # chunked inference equals one pass
    from optexp.models import cnn

    big = torch.randint(0, 256, (cnn.CHUNK + 7, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        chunked = vf(big)
    with torch.no_grad():
        parts = torch.cat([vf(big[:5]), vf(big[5:])])
    # float32 rounding differs with the batch size of the conv kernels, nothing more
    assert torch.allclose(chunked, parts, rtol=1e-4, atol=1e-5)


def test_cnn_reads_frame_stacks_chunk_by_chunk():
    """FrameStacks through the CNN equal their gathered tensor, bit for bit, in the chunked
    no-grad path (more than CHUNK rows) and with autograd."""
    from optexp.models import cnn

    torch.manual_seed(0)
    frames = torch.randint(0, 256, (50, 84, 84), dtype=torch.uint8)
    index = torch.randint(0, 50, (cnn.CHUNK + 7, 4))
    fs = FrameStacks(frames=frames, index=index)
    vf = ValueFunction(1, hidden=(20,), torso="cnn", obs_shape=(4, 84, 84))
    with torch.no_grad():
        assert torch.equal(vf(fs), vf(fs.tensor()))
    assert torch.equal(vf(fs[:9]), vf(fs.tensor()[:9]))
    assert fs.reshape(-1, 4, 84, 84).shape == fs.shape
    with pytest.raises(ValueError, match="keeps the stack and frame dimensions"):
        fs.reshape(-1, 84, 84)
    with pytest.raises(TypeError, match="single stack"):
        fs[0]


def test_cnn_pooling_is_avg_pool2d_bit_for_bit():
    from optexp.models.cnn import avg_pool_2x2

    g = torch.Generator().manual_seed(0)
    for shape in ((3, 4, 84, 84), (2, 1, 7, 9)):
        x = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8).float() / 255.0
        assert torch.equal(avg_pool_2x2(x), torch.nn.functional.avg_pool2d(x, 2))


def test_cnn_checkpointed_chunks_with_autograd(monkeypatch):
    """With autograd a batch above GRAD_CHUNK rows runs in checkpointed chunks: the same
    values, gradient and Fisher-vector product (double backprop) as one pass, to float32
    rounding (the conv kernels' sums depend on the batch size)."""
    from optexp.core.optim.fisher import analytic_fvp
    from optexp.models import cnn

    torch.manual_seed(0)
    space = gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    pi = make_policy(space, gym.spaces.MultiDiscrete([3, 2]), (20,), torso="cnn")
    frames = torch.randint(0, 256, (30, 84, 84), dtype=torch.uint8)
    fs = FrameStacks(frames=frames, index=torch.randint(0, 30, (40, 4)))
    params = list(pi.parameters())
    v = torch.randn(sum(p.numel() for p in params))

    def run(x):
        lp = pi(x).log_prob(torch.zeros(40, 2, dtype=torch.int64))
        g = torch.autograd.grad(lp.sum(), params)
        return lp.detach(), torch.cat([t.reshape(-1) for t in g]), analytic_fvp(pi, x, 0.1)(v)

    one = run(fs.tensor())
    monkeypatch.setattr(cnn, "GRAD_CHUNK", 16)
    for x in (fs, fs.tensor()):
        for a, b in zip(one, run(x), strict=True):
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("sizes", [(3, 3, 2), (3, 2)])
def test_factored_kl_and_fisher_against_explicit_joint_and_hessian(sizes):
    """KL over factors = KL of the explicit product distribution (enumeration); the Fisher
    product = the Hessian of kl(μ_old ‖ μ) at μ_old (double autograd) times v."""
    g = torch.Generator().manual_seed(0)
    z0 = torch.randn(4, sum(sizes), generator=g, dtype=torch.float64)
    z1 = torch.randn(4, sum(sizes), generator=g, dtype=torch.float64)
    p, q = FactoredCategorical(z0, sizes), FactoredCategorical(z1, sizes)
    joint = torch.tensor(list(itertools.product(*[range(s) for s in sizes])))
    lp = torch.stack([p.log_prob(joint.expand(4, -1, -1)[:, j]) for j in range(len(joint))], 1)
    lq = torch.stack([q.log_prob(joint.expand(4, -1, -1)[:, j]) for j in range(len(joint))], 1)
    assert torch.allclose(lp.exp().sum(1), torch.ones(4, dtype=torch.float64))
    assert torch.allclose(p.kl(q), (lp.exp() * (lp - lq)).sum(1))
    v = torch.randn(4, sum(sizes), generator=g, dtype=torch.float64)
    (mv,) = p.fisher_product((v,))
    for b in range(4):
        hess = torch.autograd.functional.hessian(
            lambda z, b=b: (
                FactoredCategorical(z0[b : b + 1], sizes)
                .kl(FactoredCategorical(z[None], sizes))
                .sum()
            ),
            z0[b],
        )
        assert torch.allclose(mv[b], hess @ v[b], atol=1e-12)


# --- uint8 storage ------------------------------------------------------------------------------


@functools.cache
def _frame_batches(store: bool, *, batches: int = 2, steps: int = 128, n: int = 2):
    """Two consecutive batches of random-policy Pong (episodes cut at 200 frames = 50 agent
    steps, so resets and truncations fall inside them), stored with or without frames."""
    torch.manual_seed(0)
    env = make_env("pong", n, seed=0, max_frames=200)
    pi = make_policy(env.single_observation_space, env.single_action_space, (20,), torso="cnn")
    sampler = SinglePathSampler(env=env, seed=0, store_frames=store)
    out = [sampler.collect(pi, steps) for _ in range(batches)]
    env.close()
    return pi, out


def test_frame_storage_gives_the_same_observations():
    """Frames stored once (FrameStacks) gather to exactly the stacks of the full layout, in
    obs and next_obs, across resets, truncations and the carry-over into the next batch."""
    _, full = _frame_batches(False)
    _, once = _frame_batches(True)
    for a, b in zip(full, once, strict=True):
        assert isinstance(b.obs, FrameStacks) and isinstance(b.next_obs, FrameStacks)
        assert not isinstance(a.obs, FrameStacks)
        assert b.obs.shape == a.obs.shape == (64, 2, 4, 84, 84) and b.obs.dtype == torch.uint8
        assert bool((a.terminated | a.truncated).any())  # resets inside the batch
        assert torch.equal(b.obs.tensor(), a.obs) and torch.equal(b.next_obs.tensor(), a.next_obs)
        for k in ("actions", "log_probs", "rewards", "terminated", "truncated", "timesteps"):
            assert torch.equal(getattr(a, k), getattr(b, k)), k
        assert a.episode_returns == b.episode_returns
        # flat views and selections as the update takes them
        fa, fb = a.flat(a.obs), b.flat(b.obs)
        idx = torch.tensor([5, 0, 77, 3])
        assert torch.equal(fb[idx].tensor(), fa[idx]) and torch.equal(fb[2:9].tensor(), fa[2:9])
        keep = a.terminated | a.truncated
        assert torch.equal(b.obs[keep].tensor(), a.obs[keep])


def test_frame_storage_gives_the_same_update():
    """The update reads the same numbers: GAE, the surrogate's gradient, the Fisher-vector
    product on a subsample, the line search's evaluation and an Adam value fit, bit for bit."""
    import copy

    from optexp.algos.problem import PolicyGradientProblem
    from optexp.models.values import ValueFitter
    from optexp.sampling.gae import SinglePathGAE

    results = []
    for store in (False, True):
        torch.manual_seed(0)
        env = make_env("pong", 2, seed=0, max_frames=200)
        space = env.single_observation_space
        pi = make_policy(space, env.single_action_space, (20,), torso="cnn")
        vf = ValueFunction(1, hidden=(20,), torso="cnn", obs_shape=tuple(space.shape))
        sampler = SinglePathSampler(env=env, seed=0, store_frames=store)
        src = SinglePathGAE(sampler=sampler, vf=vf, steps=128, gamma=0.99, lam=0.95)
        src.collect(pi)
        sample = src.collect(pi)  # the second batch: frames carried over
        prob = PolicyGradientProblem(
            policy=pi, batch=sample.batch, fvp_subsample=0.5,
            generator=torch.Generator().manual_seed(1),
        )  # fmt: skip
        g = prob.gradient()
        fvp = prob.fisher_product()(torch.ones_like(g))
        with torch.no_grad():
            surr, kl = prob.evaluate()
        fit = copy.deepcopy(vf)
        stats = ValueFitter(fit, method="adam", iters=1, batch_size=32).fit(
            sample.value_obs, sample.value_targets
        )
        results.append((sample, g, fvp, surr, kl, stats, [p.detach() for p in fit.parameters()]))
        env.close()
    (s0, *r0), (s1, *r1) = results
    assert isinstance(s1.batch.obs, FrameStacks) and not isinstance(s0.batch.obs, FrameStacks)
    assert torch.equal(s0.batch.scores, s1.batch.scores)
    assert torch.equal(s0.value_targets, s1.value_targets)
    for x, y in zip(r0[:4], r1[:4], strict=True):
        assert torch.equal(x, y)
    np.testing.assert_equal(dataclasses.asdict(r0[4]), dataclasses.asdict(r1[4]))  # NaN == NaN
    for x, y in zip(r0[5], r1[5], strict=True):
        assert torch.equal(x, y)


FRAME = 84 * 84  # bytes of one uint8 frame


def test_batch_memory_fits_one_gigabyte_per_100k_steps():
    """A batch holds each frame once: about (T + S)·N frames plus ~100 bytes a step of indices,
    actions and rewards, i.e. < 10 KB a step (1 GB for Table 3's 100K steps; the full layout
    of obs and next_obs stacks is 2 · 4 · 7,056 = 56 KB a step, 5.6 GB)."""
    (_, (full, _)), (_, (once, _)) = _frame_batches(False), _frame_batches(True)
    steps, n, s = once.num_steps, 2, 4
    assert full.nbytes >= 2 * steps * s * FRAME  # the old layout
    resets = int((once.terminated | once.truncated).sum())
    frames_needed = (steps + s * n + s * resets) * FRAME
    overhead = once.nbytes - frames_needed
    assert 0 <= overhead <= steps * 100, overhead  # room never written is not counted
    per_step = (once.nbytes - s * n * FRAME) / steps
    assert per_step * 100_000 < 1e9, per_step
    assert once.nbytes * 5 < full.nbytes


@SLOW
def test_table3_batch_memory():
    """A real 100K-step batch (Table 3's single-path size) within 1 GB."""
    env = make_env("pong", 8, seed=0)
    pi = make_policy(env.single_observation_space, env.single_action_space, (20,), torso="cnn")
    batch = SinglePathSampler(env=env, seed=0).collect(pi, 100_000)
    assert batch.num_steps == 100_000 and batch.nbytes < 1e9, batch.nbytes
    env.close()


def test_halves_change_no_trajectory():
    """The ale backend's two halves (two AtariVectorEnv instances) give each copy the same
    episodes as one instance: same frames, rewards, ends and seeded resets."""
    out = []
    for halves in (False, True):
        env = make_env("pong", 3, seed=4, max_frames=200, halves=halves)
        assert len(env.parts) == (2 if halves else 1)
        rng = np.random.default_rng(0)
        steps = [env.step(_random_actions(env.single_action_space, 3, rng)) for _ in range(70)]
        out.append(steps)
        env.close()
    assert any(bool((r.terminated | r.truncated).any()) for r in out[0])
    for a, b in zip(*out, strict=True):
        for k in ("obs", "rewards", "terminated", "truncated", "final_obs", "scores"):
            assert np.array_equal(getattr(a, k), getattr(b, k)), k


def test_overlapped_sampling_is_the_sequential_batch():
    """Inferring for one half while the other emulates changes nothing: the overlapped
    sampler's batches equal those of stepping the halves one after the other, bit for bit."""
    out = []
    for overlap in (False, True):
        torch.manual_seed(0)
        env = make_env("pong", 3, seed=0, max_frames=200, halves=True)
        assert len(env.parts) == 2
        pi = make_policy(env.single_observation_space, env.single_action_space, (20,), torso="cnn")
        sampler = SinglePathSampler(env=env, seed=0, overlap=overlap)
        out.append([sampler.collect(pi, 3 * 40) for _ in range(2)] + [sampler.get_state()])
        env.close()
    (a1, a2, sa), (b1, b2, sb) = out
    assert bool((a2.terminated | a2.truncated).any())  # resets in the second batch
    for a, b in ((a1, b1), (a2, b2)):
        assert torch.equal(a.obs.tensor(), b.obs.tensor())
        assert torch.equal(a.next_obs.tensor(), b.next_obs.tensor())
        for k in ("actions", "log_probs", "rewards", "terminated", "truncated", "timesteps"):
            assert torch.equal(getattr(a, k), getattr(b, k)), k
        assert a.episode_returns == b.episode_returns and a.episode_lengths == b.episode_lengths
    np.testing.assert_equal(sa["ep_return"], sb["ep_return"])
    np.testing.assert_equal(sa["raw_obs"], sb["raw_obs"])


def test_logits_actor_draws_from_the_policy():
    """The sampler's numpy draws from the CNN's logits: log π(a|s) is the policy's own
    (FactoredCategorical.log_prob) and each factor's frequencies match its softmax within
    4 standard errors."""
    from optexp.sampling.numpy_actor import LogitsActor

    torch.manual_seed(0)
    space = gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    pi = make_policy(space, gym.spaces.MultiDiscrete([3, 3, 2]), (20,), torso="cnn")
    with torch.no_grad():
        pi.logits_net[-1].weight.mul_(300.0)  # logits far from uniform
    obs = np.random.default_rng(0).integers(0, 256, (2, 4, 84, 84), dtype=np.uint8)
    obs = np.repeat(obs, 3000, axis=0)
    actor = LogitsActor.from_policy(pi)
    assert actor is not None
    a, logp = actor.act(obs, np.random.default_rng(1))
    with torch.no_grad():
        dist = pi(torch.from_numpy(obs[[0, 3000]]))
        want = pi(torch.from_numpy(obs)).log_prob(torch.from_numpy(a))
    assert a.shape == (6000, 3) and np.allclose(logp, want.numpy(), atol=1e-5)
    for s, rows in enumerate((slice(0, 3000), slice(3000, 6000))):
        for j, f in enumerate(dist.factors()):
            p = torch.softmax(f.logits[s], -1).numpy()
            freq = np.bincount(a[rows, j], minlength=len(p)) / 3000
            assert np.all(np.abs(freq - p) <= 4 * np.sqrt(p * (1 - p) / 3000) + 1e-12), (p, freq)
    assert LogitsActor.from_policy(make_policy(space, gym.spaces.Discrete(4), (8,))) is None


def test_frame_buffer_is_reused_only_when_the_last_batch_is_gone():
    """The sampler writes a batch's frames over the previous batch's buffer only when nothing
    holds that batch any more; a batch still held keeps its frames."""
    env = make_env("pong", 2, seed=0)
    pi = make_policy(env.single_observation_space, env.single_action_space, (20,), torso="cnn")
    sampler = SinglePathSampler(env=env, seed=0)
    first = sampler.collect(pi, 16)
    kept = first.obs.tensor().clone()
    ptr = first.obs.frames.data_ptr()
    second = sampler.collect(pi, 16)  # first is alive: a new buffer
    assert second.obs.frames.data_ptr() != ptr and torch.equal(first.obs.tensor(), kept)
    ptr2 = second.obs.frames.data_ptr()
    del first, second
    third = sampler.collect(pi, 16)  # second is gone: its buffer is written over
    assert third.obs.frames.data_ptr() == ptr2
    env.close()


def test_frame_recorder_grows_with_many_resets():
    """A batch with more resets than the recorder has room for grows its buffer and still
    gives every stack (a synthetic env: a new random frame a step, resets half the time)."""
    from optexp.sampling.frames import FrameRecorder

    rng = np.random.default_rng(0)
    n, s, T = 3, 4, 40
    obs = rng.integers(0, 255, (n, s, 5, 5), dtype=np.uint8)
    rec = FrameRecorder(first_obs=obs, steps=T)
    size0 = rec.frames.shape[0]
    want_obs, want_next = [], []
    for t in range(T):
        want_obs.append(obs.copy())
        reached = np.concatenate([obs[:, 1:], rng.integers(0, 255, (n, 1, 5, 5), np.uint8)], 1)
        done = rng.random(n) < 0.5
        nxt = reached.copy()
        nxt[done] = rng.integers(0, 255, (int(done.sum()), s, 5, 5), np.uint8)
        want_next.append(reached)
        rec.record(t, slice(0, n), reached, nxt, done)
        obs = nxt
    assert rec.frames.shape[0] > size0  # it grew
    o, x = rec.stacks()
    assert np.array_equal(o.tensor().numpy(), np.stack(want_obs))
    assert np.array_equal(x.tensor().numpy(), np.stack(want_next))


def test_frame_storage_refuses_stacks_that_do_not_shift():
    """A backend whose stacks are not shifted by a frame each step raises, never guesses."""
    from optexp.sampling.frames import FrameRecorder

    rng = np.random.default_rng(0)
    first = rng.integers(0, 255, (2, 4, 8, 8), dtype=np.uint8)
    new = rng.integers(0, 255, (2, 1, 8, 8), dtype=np.uint8)
    ok = np.concatenate([first[:, 1:], new], 1)
    wrong = ok.copy()
    wrong[0, 0] += 1  # the first step checks whole stacks: copy 0's oldest frame is off
    with pytest.raises(EnvError, match=r"copies \[0\] at step 0"):
        FrameRecorder(first_obs=first, steps=3).record(
            0, slice(0, 2), wrong, wrong, np.zeros(2, bool)
        )
    rec = FrameRecorder(first_obs=first, steps=3)
    rec.record(0, slice(0, 2), ok, ok, np.zeros(2, bool))
    bad = np.concatenate([ok[:, 1:], ok[:, :1]], 1)
    bad[1, -2] += 1  # then the newest carried frame: copy 1's is not its previous newest
    with pytest.raises(EnvError, match=r"copies \[1\] at step 1"):
        rec.record(1, slice(0, 2), bad, bad, np.zeros(2, bool))
    env = make_env("CartPole-v1", 2, seed=0)
    with pytest.raises(ValueError, match="store_frames=True needs uint8 frame stacks"):
        SinglePathSampler(env=env, seed=0, store_frames=True)


# --- state cloning --------------------------------------------------------------------------


def _replay_same_instance(game: str, steps: int) -> None:
    env = make_env(game, 1, seed=0, backend="ale_clone", sticky=0.25)
    rng = np.random.default_rng(0)
    for _ in range(37):
        env.step(_random_actions(env.single_action_space, 1, rng))
    s = env.get_env_state(0)
    acts = _random_actions(env.single_action_space, steps, rng)
    first = [env.step(acts[t : t + 1]) for t in range(steps)]
    env.set_env_state(0, s)
    for t in range(steps):
        r = env.step(acts[t : t + 1])
        assert np.array_equal(r.obs, first[t].obs), f"{game}: frames differ at step {t}"
        assert r.score[0] == first[t].score[0] and r.terminated[0] == first[t].terminated[0]
    env.close()


def test_clone_restore_replays_pong():
    _replay_same_instance("Pong", 300)


@SLOW
@pytest.mark.parametrize("game", TABLE1_GAMES)
def test_clone_restore_replays_1000_steps(game):
    _replay_same_instance(game, 1000)


def test_cross_instance_restore_is_refused():
    a = make_env("qbert", 1, seed=0, backend="ale_clone")
    b = make_env("qbert", 1, seed=0, backend="ale_clone")
    with pytest.raises(EnvError, match="restores only into the instance"):
        b.set_env_state(0, a.get_env_state(0))
    c = make_env("qbert", 1, seed=0, backend="ale_clone", allow_cross_instance=True)
    c.set_env_state(0, a.get_env_state(0))  # allowed, with a warning on stderr
    assert a.restores_same_instance_only() and not c.restores_same_instance_only()


@pytest.mark.parametrize("backend", ["ale", "ale_clone"])
def test_resume_replays_episodes_in_progress(backend):
    """get_state in one process, set_state into fresh emulators: the same frames and future."""
    a = make_env("breakout", 3, seed=4, backend=backend, episodic_life=True)
    rng = np.random.default_rng(2)
    for _ in range(120):
        a.step(_random_actions(a.single_action_space, 3, rng))
    state = a.get_state()
    lens = {len(x) for x in state["log"]["actions"]}
    assert len(lens) > 1  # the copies are at different points of their episodes
    b = make_env("breakout", 3, seed=99, backend=backend, episodic_life=True)
    b.set_state(state)
    for _ in range(40):
        act = _random_actions(a.single_action_space, 3, rng)
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra.obs, rb.obs) and np.array_equal(ra.score, rb.score)
    a.close()
    b.close()


def test_vine_on_atari_branches_in_the_trunk(tmp_path):
    """Vine on Pong: branches run in the trunk's own emulators (no second env), the trunk
    continues where it was, and q is uniform over the factored actions."""
    from optexp.config import make_config
    from optexp.envs.atari_clone import AtariCloneVecEnv
    from optexp.run.trainer import build

    cfg = make_config(
        {
            "env": "pong",
            "sampling": "vine",
            "num_envs": 2,
            "vine_trunk_len": 16,
            "vine_q_values": 16,
            "vine_rollout_len": 5,
            "out": str(tmp_path / "r"),
        }
    )
    c = build(cfg)
    src = c.algo.source
    assert isinstance(c.env, AtariCloneVecEnv) and src.branch_env is None
    before = c.env.get_state()
    sample = src.collect(c.algo.policy)
    b = sample.batch
    assert b.estimator == "self_normalized" and b.group_size == 4 and b.size == 16
    assert torch.allclose(b.behavior_log_prob, torch.full((16,), -float(np.log(6.0))))
    assert b.obs.dtype == torch.uint8
    after = c.env.get_state()
    # the trunk advanced by its 16 steps only (the branches' steps were undone)
    pairs = zip(after["log"]["actions"], before["log"]["actions"], strict=True)
    steps = [len(x) - len(y) for x, y in pairs]
    assert all(s == 16 or after["log"]["episode"][i] > 0 for i, s in enumerate(steps))
    assert sample.env_steps > 2 * 16
    c.env.close()
