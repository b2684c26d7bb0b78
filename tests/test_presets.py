"""Every named preset loads and validates; Table 2's values are what the thesis lists."""

import pytest

from optexp.config import make_config, named_presets


@pytest.mark.parametrize("name", sorted(named_presets()))
def test_preset_loads(name):
    cfg = make_config(config_file=name)
    assert cfg.env


@pytest.mark.parametrize(
    "name,hidden,H,q",
    [("swimmer", (30,), 50, 500), ("hopper", (50,), 100, 2500), ("walker", (50,), 100, 2500)],
)
def test_table2_values(name, hidden, H, q):
    sp = make_config(config_file=f"thesis-{name}")
    vine = make_config(config_file=f"thesis-{name}-vine")
    assert sp.policy_hidden == vine.policy_hidden == hidden
    assert sp.max_kl == vine.max_kl == 0.01 and sp.gamma == 0.99 and sp.iters == 200
    assert sp.steps_per_iter == (50_000 if name == "swimmer" else 1_000_000)
    assert vine.sampling == "vine" and vine.vine_rollout_len == H and vine.vine_q_values == q
    assert vine.vine_actions_per_state == 4 and vine.num_envs == 16
    assert vine.vine_trunk_len == 1000


THESIS_AND_SMALL = [
    f"{scale}-{task}{v}"
    for scale in ("thesis", "small")
    for task in ("hopper", "swimmer", "walker")
    for v in ("", "-vine")
] + ["thesis-cartpole"]


def test_presets_command_prints_each_file_path(capsys, tmp_path):
    """``optexp presets`` shows where each preset file is, so an installed user can copy it; the
    copy, edited, is a config file like any other."""
    import json
    from pathlib import Path

    from optexp.cli import main

    main(["presets"])
    lines = capsys.readouterr().out.splitlines()
    named = lines[next(i for i, line in enumerate(lines) if line.startswith("Named presets")) :]
    paths = {Path(line.strip()).stem: Path(line.strip()) for line in named if ".toml" in line}
    for name in THESIS_AND_SMALL:
        assert name in paths, name
        assert paths[name].is_absolute() and paths[name].is_file(), paths[name]
    copy = tmp_path / "mine.toml"
    copy.write_text(paths["small-hopper"].read_text().replace("iters = 25", "iters = 3"))
    main(["train", "--config", str(copy), "--print-config"])
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["env"] == "ThesisHopper-v0" and cfg["iters"] == 3


@pytest.mark.parametrize(
    "env,source",
    [
        ("Pusher-v5", "the mujoco family's shared preset"),  # issue #24: was the generic one
        ("Walker2d-v5", "the mujoco family's shared preset"),
        ("Hopper-v5", "the mujoco family's shared preset"),  # its own preset went in #24
        ("Swimmer-v5", "its own preset over the mujoco family's"),
        ("CartPole-v1", "its own preset"),
        ("Acrobot-v1", "the generic preset"),
    ],
)
def test_which_preset_a_task_gets(env, source):
    """Issue #24: a development-set task without a preset of its own (Pusher-v5) gets the
    shared MuJoCo default, and ``optexp presets`` can say so."""
    from optexp.config.presets import preset_for, preset_source

    assert preset_source(env) == source
    if env == "Pusher-v5":
        assert preset_for(env) == preset_for("Walker2d-v5")
        assert make_config({"env": env}).steps_per_iter == 2048


def test_trpo_on_mujoco_gets_the_shared_trust_region_and_its_conditional_keys():
    """Issue #24's shared default: TRPO on a MuJoCo task without a preset of its own (and on the
    tasks whose presets went) takes δ and damping per action dimension and the floor-shared
    absorption of the observation statistics. ``obs_norm_absorb`` is read only with
    ``obs_norm_preserve``: the preset's value must reach the run (it did not while the key
    filter saw only the selectors), and a run that turns preservation off must not be refused
    for the preset's absorb value."""
    for env in ("Ant-v5", "Hopper-v5", "Pusher-v5", "HalfCheetah-v5"):
        cfg = make_config({"env": env})
        assert (cfg.kl_units, cfg.obs_norm_preserve, cfg.obs_norm_absorb) == (
            "per_factor",
            True,
            "floor_live",
        ), env
        assert (cfg.lam, cfg.log_std_init, cfg.max_kl, cfg.cg_damping) == (0.9, -0.5, 0.01, 0.1)
    off = make_config({"env": "Ant-v5", "obs_norm_preserve": False})
    assert not off.obs_norm_preserve and off.obs_norm_absorb == "all"
    sw = make_config({"env": "Swimmer-v5"})
    assert (sw.gamma, sw.lam, sw.kl_units) == (0.9999, 0.99, "per_factor")
    # the TRPO-only keys stay TRPO's: other algorithms keep the thesis's units and no preservation
    npg = make_config({"env": "Ant-v5", "algo": "npg"})
    assert (npg.kl_units, npg.obs_norm_preserve) == ("sum", False)


def test_trpo_on_mujoco_without_the_floor_gives_up_the_presets_floor_share():
    """``--adv-scale-floor 0`` on MuJoCo: the TRPO preset's ``obs_norm_absorb = floor_live`` needs a
    floor (the build refuses it without one), so the key is not read and the run keeps
    preservation with all of each move absorbed (it used to fail only at the build, after
    ``--print-config`` had shown it as valid)."""
    from optexp.run.build import build

    cfg = make_config({"env": "Hopper-v5", "adv_scale_floor": 0.0, "num_envs": 1})
    assert (cfg.obs_norm_preserve, cfg.obs_norm_absorb) == (True, "all")
    build(cfg)  # no ConfigError


def test_presets_command_shows_what_an_algorithm_only_entry_adds(capsys):
    """``optexp presets`` lists the TRPO-only MuJoCo keys under each MuJoCo id (not the
    others), as flags, and not in the line every algorithm gets."""
    from optexp.cli import main
    from optexp.config.presets import algo_additions

    want = "trpo adds: --kl-units per_factor --obs-norm-preserve --obs-norm-absorb floor_live"
    assert algo_additions("Ant-v5") == {
        "trpo": {
            "kl_units": "per_factor",
            "obs_norm_preserve": True,
            "obs_norm_absorb": "floor_live",
        }
    }
    assert algo_additions("CartPole-v1") == {}
    main(["presets"])
    lines = capsys.readouterr().out.splitlines()

    def block(env: str) -> list[str]:
        i = next(i for i, line in enumerate(lines) if line.split()[:1] == [env])
        j = next(j for j in range(i + 1, len(lines)) if "(gets " in lines[j])
        return lines[i : j + 1]

    for env in ("Ant-v5", "Hopper-v5", "Swimmer-v5"):
        b = block(env)
        assert any(line.strip() == want for line in b), b
        assert "--kl-units" not in b[0], b[0]
    assert not any("adds:" in line for line in block("CartPole-v1"))


def test_without_observation_normalization_preservation_is_not_read():
    """No running statistics, nothing to preserve: MuJoCo TRPO's preset value gives way (the
    saved config says what ran), and an explicit --obs-norm-preserve is refused as inert."""
    from optexp.errors import ConfigError

    cfg = make_config({"env": "Hopper-v5", "normalize_obs": False})
    assert (cfg.obs_norm_preserve, cfg.obs_norm_absorb) == (False, "all")
    with pytest.raises(ConfigError, match="it is read with --normalize-obs"):
        make_config({"normalize_obs": False, "obs_norm_preserve": True})  # the cart-pole
