"""The thesis's locomotion tasks: each reward term and termination against values computed by hand
from recorded simulator states, lazy registration, and bit-exact state restore."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import optexp.envs  # noqa: F401  (registers the ids)
from optexp.envs.locomotion import THESIS_ENV_IDS
from optexp.envs.make import make_env

try:
    import mujoco
except ImportError:  # the registration test runs without it
    mujoco = None
needs_mujoco = pytest.mark.skipif(mujoco is None, reason="needs pip install 'optexp[mujoco]'")

# control step (s) and weights as the thesis states them (sec. 3.8.1, 4.6.2); the 2D tasks keep
# their v5 control steps
DT = {
    "ThesisSwimmer-v0": 0.04,
    "ThesisHopper-v0": 0.008,
    "ThesisWalker2d-v0": 0.008,
    "ThesisHumanoid-v0": 0.01,
    "ThesisAnt-v0": 0.01,
    "ThesisHumanoidStandup-v0": 0.01,
}
CTRL_W = {
    "ThesisSwimmer-v0": 1e-5,
    "ThesisHopper-v0": 1e-5,
    "ThesisWalker2d-v0": 1e-5,
    "ThesisHumanoid-v0": 1e-5,
    "ThesisAnt-v0": 1e-6,
    "ThesisHumanoidStandup-v0": 1e-5,
}
IMPACT_W = {"ThesisWalker2d-v0": 1e-5, "ThesisHumanoid-v0": 1e-5, "ThesisAnt-v0": 1e-3}
# each force component is clipped to ±1 N (rllab's convention)
IMPACT_CLIP = {"ThesisWalker2d-v0": 1.0, "ThesisHumanoid-v0": 1.0, "ThesisAnt-v0": 1.0}


def test_import_registers_without_mujoco():
    code = (
        "import sys; sys.modules['mujoco'] = None\n"  # any `import mujoco` now raises ImportError
        "import gymnasium as gym, optexp.envs\n"
        "from optexp.envs.locomotion import THESIS_ENV_IDS\n"
        "assert all(i in gym.registry for i in THESIS_ENV_IDS), THESIS_ENV_IDS\n"
        "assert 'optexp.envs.locomotion_envs' not in sys.modules\n"
        "print(gym.spec('ThesisHumanoid-v0').max_episode_steps)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2000"


@needs_mujoco
def test_ids_time_limits_and_timestep():
    assert tuple(DT) == THESIS_ENV_IDS
    for env_id, dt in DT.items():
        steps = 2000 if dt == 0.01 else 1000  # sec. 4.6.2: 2000 steps; Table 2: paths of 1000
        assert gym.spec(env_id).max_episode_steps == steps
        env = gym.make(env_id)
        assert env.unwrapped.dt == pytest.approx(dt, rel=1e-12)  # sec. 4.6.2: 0.01 s
        env.close()


def _fresh(model, qpos):
    """A new MjData at ``qpos`` with all position-dependent quantities computed."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    return d


def _torques_by_hand(model, data, action):
    lo, hi = model.actuator_ctrlrange.T
    u = model.actuator_gear[:, 0] * np.clip(action, lo, hi)
    # the same torques act on the actuated joints' degrees of freedom
    dofs = model.jnt_dofadr[model.actuator_trnid[:, 0]]
    np.testing.assert_allclose(data.qfrc_actuator[dofs], u, rtol=1e-12, atol=1e-9)
    return u


def _self_contact(model, data):
    return any(
        model.geom_bodyid[data.contact[i].geom1] != 0
        and model.geom_bodyid[data.contact[i].geom2] != 0
        for i in range(data.ncon)
    )


def _hand_terms(env_id, model, qpos_before, data, action, units="control"):
    """Each reward term and the termination flag from recorded states, by the thesis's formulas."""
    torque = _torques_by_hand(model, data, action)  # checks gear × clamp against qfrc_actuator
    lo, hi = model.actuator_ctrlrange.T
    u = np.clip(action, lo, hi) if units == "control" else torque  # the effort in ‖u‖²
    terms = {"reward_ctrl": -CTRL_W[env_id] * float(u @ u)}
    before, after = _fresh(model, qpos_before), _fresh(model, data.qpos)
    terminated = False
    if env_id in ("ThesisSwimmer-v0", "ThesisHopper-v0", "ThesisWalker2d-v0"):
        terms["reward_forward"] = (data.qpos[0] - qpos_before[0]) / DT[env_id]
    elif env_id != "ThesisHumanoidStandup-v0":  # centre of mass of the robot (body 1's subtree)
        terms["reward_forward"] = (after.subtree_com[1][0] - before.subtree_com[1][0]) / DT[env_id]
    if env_id == "ThesisHopper-v0":
        z, angle = data.qpos[1], data.qpos[2]
        terminated = not (z > 0.7 and abs(angle) < 0.2)
        terms["reward_alive"] = 0.0 if terminated else 1.0
    if env_id == "ThesisWalker2d-v0":
        z, angle = data.qpos[1], data.qpos[2]
        terminated = not (0.8 < z < 2.0 and -1.0 < angle < 1.0)
        terms["reward_alive"] = 0.0 if terminated else 1.0
    if env_id in IMPACT_W:
        # cfrc_ext[:, 3:]: MuJoCo's total external force on each body (world frame); without
        # robot-robot contacts it is the ground's force alone
        bodies = (
            [model.body("foot").id, model.body("foot_left").id]
            if env_id == "ThesisWalker2d-v0"
            else list(range(1, model.nbody))
        )
        f = data.cfrc_ext[bodies, 3:]
        if IMPACT_CLIP[env_id] is not None:
            f = np.clip(f, -IMPACT_CLIP[env_id], IMPACT_CLIP[env_id])
        terms["reward_impact"] = -IMPACT_W[env_id] * float(np.sum(f**2))
    if env_id == "ThesisHumanoid-v0":
        terminated = after.subtree_com[1][2] < 0.8
        terms["reward_alive"] = 0.2
    if env_id == "ThesisAnt-v0":
        terminated = after.subtree_com[1][2] < 0.2
        terms["reward_alive"] = 0.05
    if env_id == "ThesisHumanoidStandup-v0":
        torso = model.body("torso").id
        head = (
            after.xpos[torso]
            + after.xmat[torso].reshape(3, 3) @ model.geom_pos[model.geom("head").id]
        )
        terms["reward_height"] = -((head[2] - 1.5) ** 2)
    return terms, bool(terminated)


@needs_mujoco
@pytest.mark.parametrize("units", ["control", "torque"])
@pytest.mark.parametrize("env_id", THESIS_ENV_IDS)
def test_reward_terms_and_termination_by_hand(env_id, units):
    env = gym.make(env_id, effort_units=units)
    u = env.unwrapped
    model, data = u.model, u.data
    rng = np.random.default_rng(0)
    checked_impacts = ended = 0
    steps = 0
    for episode in range(3):
        env.reset(seed=episode)
        if env_id in ("ThesisAnt-v0", "ThesisHumanoid-v0") and episode == 2:
            qpos = data.qpos.copy()  # drop the robot into the floor: the first step must end it
            qpos[2] = 0.05
            u.set_state(qpos, data.qvel.copy())
        for _ in range(60):
            lo, hi = env.action_space.low, env.action_space.high
            action = rng.uniform(1.2 * lo, 1.2 * hi)  # some beyond the range: torques clamp
            qpos_before = data.qpos.copy()
            _, reward, terminated, _, info = env.step(action)
            steps += 1
            expected, expected_end = _hand_terms(env_id, model, qpos_before, data, action, units)
            assert terminated == expected_end
            if "reward_impact" in expected and _self_contact(model, data):
                expected.pop("reward_impact")  # cfrc_ext would count the robot's own contacts
                assert set(info) - {"x_velocity"} - set(expected) == {"reward_impact"}
                total = sum(expected.values()) + info["reward_impact"]
            else:
                assert set(info) - {"x_velocity"} == set(expected)
                total = sum(expected.values())
                checked_impacts += info.get("reward_impact", 0.0) < 0
            for key, value in expected.items():
                assert info[key] == pytest.approx(value, rel=1e-9, abs=1e-9), key
            assert reward == pytest.approx(total, rel=1e-9, abs=1e-9)
            if terminated:
                ended += 1
                break
    if env_id in IMPACT_W:
        assert checked_impacts >= 5  # the impact term was compared on states with contacts
    if env_id in ("ThesisHopper-v0", "ThesisWalker2d-v0", "ThesisHumanoid-v0", "ThesisAnt-v0"):
        assert ended >= 1  # the termination branch was exercised
    env.close()


@needs_mujoco
def test_ground_forces_leave_out_self_contacts():
    """On the humanoid the robot touches itself: those forces are not impacts."""
    env = gym.make("ThesisHumanoid-v0", impact_clip=None)
    u = env.unwrapped
    model, data = u.model, u.data
    from optexp.envs.locomotion_envs import ground_contact_forces

    rng = np.random.default_rng(1)
    seen = 0
    for seed in range(20):  # about 400 steps, of which about 9 have a self-contact with force
        env.reset(seed=seed)
        for _ in range(100):
            _, _, term, _, info = env.step(rng.uniform(-0.4, 0.4, model.nu))
            ground = ground_contact_forces(model, data)
            total = data.cfrc_ext[:, 3:]
            if not np.allclose(ground, total):  # a robot-robot contact carries force
                assert _self_contact(model, data)
                # what is left over is a sum of equal and opposite pairs
                np.testing.assert_allclose((total - ground).sum(0), 0.0, atol=1e-6)
                f2 = float(np.sum(ground[1:] ** 2))
                assert info["reward_impact"] == pytest.approx(-1e-5 * f2, rel=1e-12)
                seen += 1
            if term:
                break
    assert seen >= 1


@needs_mujoco
@pytest.mark.parametrize("env_id", ["ThesisWalker2d-v0", "ThesisHumanoid-v0", "ThesisAnt-v0"])
def test_impact_clip_makes_standing_still_pay(env_id):
    """The thesis's offsets reward long episodes: with the ±1 N clip a robot standing still on the
    v5 model earns more than it pays; with the raw forces the humanoid's support force outweighs
    the +0.2 (docs/tasks.md), which is why the clip is the default."""
    totals = {}
    for clip in (1.0, None):
        env = gym.make(env_id, impact_clip=clip)
        env.reset(seed=0)
        n = 2 if env_id == "ThesisWalker2d-v0" else env.unwrapped.model.nbody - 1
        impacts = []
        for _ in range(30):  # let it settle onto the floor
            _, _, term, _, info = env.step(np.zeros(env.action_space.shape))
            impacts.append(info["reward_impact"])
            assert not term
        totals[clip] = float(np.mean(impacts[10:]))
        if clip is not None:  # at most 3 clipped components per body
            assert -IMPACT_W[env_id] * 3 * n * clip**2 <= totals[clip] < 0
        env.close()
    alive = {"ThesisWalker2d-v0": 1.0, "ThesisHumanoid-v0": 0.2, "ThesisAnt-v0": 0.05}[env_id]
    assert totals[1.0] + alive > 0.9 * alive
    if env_id == "ThesisHumanoid-v0":
        assert totals[None] + alive < 0  # unclipped, standing still loses reward


@needs_mujoco
def test_walker_random_policy_is_not_paid_to_fall():
    """Unclipped, the walker's impact term under random actions outweighs its +1 alive bonus, so
    ending the episode early pays; clipped, a step of staying up is worth more than falling."""
    for clip, pays_to_fall in ((1.0, False), (None, True)):
        env = gym.make("ThesisWalker2d-v0", impact_clip=clip)
        env.action_space.seed(0)
        impacts, alive = [], []
        for ep in range(5):
            env.reset(seed=ep)
            while True:
                _, _, term, trunc, info = env.step(env.action_space.sample())
                impacts.append(info["reward_impact"])
                alive.append(info["reward_alive"])
                if term or trunc:
                    break
        assert (np.mean(impacts) + np.mean(alive) < 0) == pays_to_fall
        env.close()


@needs_mujoco
@pytest.mark.parametrize("clip", [0.0, -1.0, float("nan")])
def test_impact_clip_rejects_bad_values(clip):
    with pytest.raises(ValueError, match="impact_clip"):
        gym.make("ThesisAnt-v0", impact_clip=clip)


@needs_mujoco
def test_standup_starts_on_its_back():
    env = gym.make("ThesisHumanoidStandup-v0")
    env.reset(seed=0)
    model, data = env.unwrapped.model, env.unwrapped.data
    head = data.geom_xpos[model.geom("head").id]
    feet = data.xpos[model.body("left_foot").id]
    # lying: head and feet near the ground and far apart along x
    assert head[2] < 0.2 and abs(feet[0] - head[0]) > 1.0
    # on its back: with the head at -x and the feet at +x, the left leg is at +y when facing up
    assert data.xpos[model.body("left_thigh").id][1] > data.xpos[model.body("right_thigh").id][1]
    assert head[0] < feet[0]


@needs_mujoco
@pytest.mark.parametrize("env_id", [*THESIS_ENV_IDS, "Hopper-v5"])
def test_state_restore_replays_exactly(env_id):
    """Full simulator state (mjSTATE_INTEGRATION) + np_random + TimeLimit steps → identical replay.

    The time limit is cut to 10 steps so that the 40 replayed steps cross a truncation and (for
    the falling robots) terminations, whose resets draw from the restored np_random.
    """
    env = make_env(env_id, num_envs=2, seed=3, max_episode_steps=10)
    space = env.single_action_space
    rng = np.random.default_rng(0)
    for _ in range(7):
        env.step(rng.uniform(space.low, space.high, (2, *space.shape)))
    saved = env.get_state()
    actions = rng.uniform(space.low, space.high, (40, 2, *space.shape))

    def run():
        out = []
        for a in actions:
            r = env.step(a)
            out.append((r.obs.copy(), r.rewards.copy(), r.terminated, r.truncated, r.final_obs))
        return out

    first = run()
    env.set_state(saved)
    second = run()
    assert any(step[3].any() for step in first)  # a truncation happened inside the replay
    for a, b in zip(first, second, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
    env.close()


@needs_mujoco
@pytest.mark.parametrize(
    "env_id,scale",
    [("ThesisHumanoid-v0", 0.01), ("ThesisAnt-v0", 0.1), ("ThesisHumanoidStandup-v0", 0.01)],
)
def test_initial_state_uniform_around_reference(env_id, scale):
    """Sec. 4.6.2: qpos and qvel uniform on ±scale around the reference configuration."""
    env = gym.make(env_id)
    u = env.unwrapped
    dev = []
    for seed in range(30):
        env.reset(seed=seed)
        dev.append(np.concatenate([u.data.qpos - u.init_qpos, u.data.qvel - u.init_qvel]))
    dev = np.abs(np.array(dev))
    assert dev.max() <= scale  # a normal draw of this scale would exceed it in ~1/3 of entries
    assert dev.max() > 0.95 * scale and dev.mean() == pytest.approx(scale / 2, rel=0.1)
    env.close()


@needs_mujoco
def test_observation_is_the_full_state():
    """Sec. 3.8.1: the state is all generalized positions and velocities (its dimensions: swimmer
    10, hopper 12, walker 18, quadruped 29 include the root's position)."""
    dims = {
        "ThesisSwimmer-v0": 10,
        "ThesisHopper-v0": 12,
        "ThesisWalker2d-v0": 18,
        "ThesisAnt-v0": 29,
        "ThesisHumanoid-v0": 47,
        "ThesisHumanoidStandup-v0": 47,
    }
    for env_id, dim in dims.items():
        env = gym.make(env_id)
        obs, _ = env.reset(seed=0)
        d = env.unwrapped.data
        assert obs.shape == (dim,) == env.observation_space.shape
        np.testing.assert_array_equal(obs[: d.qpos.size], d.qpos)
        env.close()


def test_impact_penalty_excess_form_by_hand():
    """impact_form='excess': −w Σ_b max(‖F_b‖ − W, 0)², by hand on three bodies."""
    from optexp.envs.locomotion_envs import impact_penalty

    f = np.array([[0.0, 0.0, 300.0], [30.0, 0.0, 40.0], [0.0, 600.0, 800.0]])  # ‖F‖ 300, 50, 1000
    want = -1e-5 * ((300.0 - 100.0) ** 2 + 0.0 + (1000.0 - 100.0) ** 2)
    assert impact_penalty(f, 1e-5, 1.0, excess_over=100.0) == pytest.approx(want, rel=1e-12)
    assert impact_penalty(f, 1e-5, 1.0) == pytest.approx(-1e-5 * 5.0, rel=1e-12)  # clipped: 5 comps


@needs_mujoco
@pytest.mark.parametrize("env_id", ["ThesisWalker2d-v0", "ThesisAnt-v0"])
def test_impact_excess_form_costs_nothing_standing_still(env_id):
    """The zero action (the v5 humanoid falls within 36 steps of it, so it is left out): every
    step's term is −w Σ_b max(‖F_b‖ − m·g, 0)² of the ground forces. The walker drops onto the
    floor, then stands on less than its 232 N weight and pays 0; the 0.9 kg ant's limp legs keep
    striking the floor above its 8.9 N weight, and those strikes are charged."""
    from optexp.envs.locomotion_envs import ground_contact_forces

    env = gym.make(env_id, impact_form="excess")
    u = env.unwrapped
    weight = u.model.body_mass.sum() * 9.81
    assert u._impact_excess == pytest.approx(weight, rel=1e-6)
    env.reset(seed=0)
    impacts = []
    for _ in range(60):
        _, _, term, _, info = env.step(np.zeros(env.action_space.shape))
        f = ground_contact_forces(u.model, u.data)
        f = f[u._feet] if env_id == "ThesisWalker2d-v0" else f
        over = np.maximum(np.linalg.norm(f, axis=1) - weight, 0.0)
        assert info["reward_impact"] == pytest.approx(-IMPACT_W[env_id] * np.sum(over**2), abs=1e-9)
        impacts.append(info["reward_impact"])
        assert not term
    if env_id == "ThesisWalker2d-v0":
        assert all(x == 0.0 for x in impacts[30:])
    else:
        assert min(impacts) < -1.0 and impacts.count(0.0) > 30  # strikes charged, rest free
    env.close()


@needs_mujoco
def test_impact_form_rejects_bad_values():
    with pytest.raises(ValueError, match="impact_form must be one of clip, excess"):
        gym.make("ThesisWalker2d-v0", impact_form="soft")
    with pytest.raises(ValueError, match="does not clip"):
        gym.make("ThesisWalker2d-v0", impact_form="excess", impact_clip=2.0)
