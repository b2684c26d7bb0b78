"""Every bad input: exit status 2, one line on stderr naming the value, no traceback, and no
folder or file left behind (issue 7's table, one row per case).

The cases run ``optexp.cli.main`` in-process (an uncaught exception fails the case just as a
traceback would); a few run as real subprocesses at the end.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import pytest

import optexp
from optexp.cli import main
from optexp.config import TrainConfig, constraint
from optexp.run.build import build_algorithm

SMALL = ["--steps-per-iter", "200", "--num-envs", "2", "--no-progress"]
TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    """A finished 2-iteration cart-pole run to corrupt copies of."""
    d = tmp_path_factory.mktemp("good") / "run"
    optexp.train(out=str(d), iters=2, steps_per_iter=200, num_envs=2, progress=False)
    return d


def _copy(good: Path, dst: Path) -> Path:
    shutil.copytree(good, dst)
    return dst


def _edit_config(d: Path, **changes) -> None:
    cfg = json.loads((d / "config.json").read_text())
    cfg.update(changes)
    (d / "config.json").write_text(json.dumps(cfg))


def _ckpts(d: Path) -> list[Path]:
    return sorted((d / "checkpoints").glob("iter-*.pt"))


def _write(name: str, data: str | bytes) -> Callable[[Path, Path], list[str]]:
    def setup(tmp: Path, good: Path) -> list[str]:
        p = tmp / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
        return []

    return setup


def _corrupt_all(how: str) -> Callable[[Path], None]:
    def f(d: Path) -> None:
        for p in _ckpts(d):
            if how == "empty":
                p.write_bytes(b"")
            elif how == "truncate":
                p.write_bytes(p.read_bytes()[:100])
            elif how == "garbage":
                p.write_bytes(os.urandom(2000))
            elif how == "bitflip":
                b = bytearray(p.read_bytes())
                b[len(b) // 2] ^= 0x10
                p.write_bytes(bytes(b))

    return f


# --- numeric flags: values no numeric field accepts, and field-specific bad values ----------
NUMERIC = [
    f.name
    for f in __import__("dataclasses").fields(TrainConfig)
    if type(constraint(f.name)).__name__ in ("Int", "Real")
]
ALWAYS_BAD = ["nan", "inf", "-inf", "abc", "1e400"]
NUMERIC_CASES = [  # --flag=value: argparse would take "-inf" for an option
    (["train", f"--{n.replace('_', '-')}={v}"], n) for n in NUMERIC for v in ALWAYS_BAD
]
HUGE = [
    (["train", "--" + n.replace("_", "-"), "1e300"], n) for n in NUMERIC if n != "target_return"
]

FLAG_CASES = [
    (["train", "--max-kl", "0"], "max_kl must be a number in (0, 10], got '0'"),
    (["train", "--max-kl", "-0.1"], "max_kl must be"),
    (["train", "--max-kl", "inf"], "max_kl must be"),
    (["train", "--cg-damping", "nan"], "cg_damping must be"),
    (["train", "--cg-damping", "-1"], "cg_damping must be"),
    (["train", "--gamma", "1.5"], "gamma must be a number in [0, 1], got '1.5'"),
    (["train", "--lam", "-0.1"], "lam must be"),
    (["train", "--steps-per-iter", "0"], "steps_per_iter must be an integer in [1,"),
    (["train", "--iters", "ten"], "iters must be an integer"),
    (["train", "--iters", "2.5"], "iters must be an integer"),
    (["train", "--iters", "0"], "iters must be"),
    (["train", "--seed", "-1"], "seed must be an integer in [0, 2,147,483,647], got '-1'"),
    (["train", "--seed", "99999999999999999999"], "seed must be"),
    (["train", "--torch-threads", "100000"], "torch_threads must be an integer in [0, 256]"),
    (["train", "--torch-threads", "-2"], "torch_threads must be"),
    (["train", "--num-envs", "0"], "num_envs must be"),
    (["train", "--num-envs", "100000"], "num_envs must be"),
    (["train", "--fvp-subsample", "0"], "fvp_subsample must be"),
    (["train", "--fvp-subsample", "1.5"], "fvp_subsample must be"),
    (["train", "--backtrack-ratio", "1"], "backtrack_ratio must be"),
    (["train", "--obs-clip", "0"], "obs_clip must be"),
    (["train", "--vf-lr", "0"], "vf_lr must be"),
    (["train", "--vf-max-kl", "-1"], "vf_max_kl must be"),
    (["train", "--target-return", "nan"], "target_return must be a finite number, got 'nan'"),
    (["train", "--target-return", "inf"], "target_return must be"),
    (["train", "--total-steps", "0"], "total_steps must be"),
    (["train", "--total-steps", "1000", "--iters", "5"], "give iters or total_steps, not both"),
    (["train", "--log-std-init", "100"], "log_std_init must be"),
    (["train", "--policy-hidden", "0"], "policy_hidden must be a list"),
    (["train", "--policy-hidden", "64", "-5"], "policy_hidden must be"),
    (["train", "--vf-hidden", "2.5"], "vf_hidden must be"),
    (["train", "--policy-hidden", *["8"] * 17], "policy_hidden must be a list of at most 16"),
    (
        ["train", "--steps-per-iter", "2001", "--num-envs", "4"],
        "steps_per_iter 2001 cannot be split evenly over num_envs 4: use a multiple of "
        "num_envs, e.g. 2000 or 2004",
    ),
    (["train", "--algo", "ppo"], "unknown algorithm 'ppo': use one of trpo, npg, vpg, cem, cma"),
    (
        ["train", "--fisher", "exact"],
        "unknown fisher 'exact': use one of analytic, hessian, empirical",
    ),
    (["train", "--vf-fit", "sgd"], "unknown vf_fit 'sgd'"),
    # flags the chosen algorithm does not read: an explicit non-default value is refused
    (
        ["train", "--algo", "npg", "--kl", "max"],
        "--kl 'max' has no effect with --algo npg --sampling single_path --baseline "
        "value_function: "
        "no selected component reads it (it belongs to TrustRegionOptions); it is read by --algo "
        "trpo",
    ),
    (["train", "--algo", "vpg", "--kl", "max"], "it is read by --algo trpo; leave it at 'mean'"),
    (
        ["train", "--algo", "vpg", "--fisher", "empirical"],
        "--fisher 'empirical' has no effect with --algo vpg",
    ),
    (
        ["train", "--algo", "cem", "--sampling", "vine"],
        "--sampling 'vine' has no effect with --algo cem: no selected component reads it",
    ),
    (["train", "--algo", "cma", "--fisher", "hessian"], "--fisher 'hessian' has no effect"),
    (["train", "--algo", "cem", "--baseline", "time"], "leave it at 'value_function'"),
    (
        ["train", "--algo", "cma", "--vf-target", "monte_carlo"],
        "--vf-target 'monte_carlo' has no effect with --algo cma",
    ),
    (["train", "--algo", "cem", "--kl", "max"], "(it belongs to TrustRegionOptions)"),
    (["train", "--algo", "cem", "--vf-fit", "adam"], "--vf-fit 'adam' has no effect"),
    (["train", "--env-kwargs", "{bad json"], "env_kwargs must be a JSON object"),
    (["train", "--env-kwargs", "[1, 2]"], "env_kwargs must be a JSON object"),
    (["train", "--env-kwargs", '{"x": NaN}'], "env_kwargs must hold only finite JSON values"),
    (["train", "--bogus"], "unrecognized arguments: --bogus"),
    (["train", "--normalize-obs", "yes"], "unrecognized arguments: yes"),
    (["evaluate", "nowhere", "--episodes", "x"], "invalid int value: 'x'"),
    (["plot"], "the following arguments are required: DIR"),
]

ENV_CASES = [
    (["train", "--env", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    (["train", "--env", "Hoper-v5"], "did you mean Hopper-v5"),
    (["train", "--env", "no_such_pkg_xyz:Foo-v0"], "cannot import module 'no_such_pkg_xyz'"),
    (["train", "--env", "math:Nope-v0"], "module 'math' registers no environment 'Nope-v0'"),
    (["train", "--env", "Blackjack-v1"], "observation space Tuple("),
    (["train", "--env", "FrozenLake-v1"], "optexp supports Box observations of any shape"),
    (
        ["train", "--env", "optexp_test_envs:optexp_test_envs/DictActions-v0"],
        "optexp supports Box, Discrete and MultiDiscrete actions",
    ),
    (
        ["train", "--env", "optexp_test_envs:make_drift", "--env-kwargs", '{"nope": 1}'],
        "bad option for optexp_test_envs:make_drift",
    ),
    (["train", "--env-kwargs", '{"nope": 1}'], "bad option for ContinuousCartPole-v0"),
    # issue 23, item 8: accepted without a word before
    (
        ["train", "--env-kwargs", '{"max_steps": -5}'],
        "bad option for ContinuousCartPole-v0: max_steps must be an integer >= 1 (the episode's "
        "time limit), got -5",
    ),
    (["train", "--env-kwargs", '{"max_steps": 2.5}'], "max_steps must be an integer >= 1"),
    (["train", "--env-kwargs", '{"hide_velocities": 1}'], "hide_velocities must be true or"),
    (["train", "--out", ""], "--out '' is empty: give a folder"),
    (["train", "--out", "  "], "--out '  ' is empty"),
    (
        ["train", "--env", "optexp_test_envs:make_huge_reward"],
        "returned a reward of 1e+300 in sub-environment 0: finite, but beyond float32's range",
    ),
]
try:
    import Box2D  # noqa: F401
except ImportError:
    ENV_CASES.append((["train", "--env", "LunarLander-v3"], "pip install 'optexp[box2d]'"))

CONFIG_CASES = [
    (
        ["train", "--config", "c.toml", "--algo", "cem"],
        "--sampling 'vine' has no effect with --algo cem",
        _write("c.toml", 'sampling = "vine"\n'),  # the user's own file is explicit
    ),
    (
        ["train", "--config", "c.json"],
        "unknown config key 'max_kll' in 'c.json' (did you mean",
        _write("c.json", '{"max_kll": 0.02}'),
    ),
    (
        ["train", "--config", "c.json"],
        "cg_iters must be an integer",
        _write("c.json", '{"cg_iters": "many"}'),
    ),
    (
        ["train", "--config", "c.json"],
        "normalize_obs must be true or false",
        _write("c.json", '{"normalize_obs": 3}'),
    ),
    (["train", "--config", "c.toml"], "max_kl must be", _write("c.toml", 'max_kl = "big"\n')),
    (["train", "--config", "c.toml"], "max_kl must be", _write("c.toml", "max_kl = nan\n")),
    (
        ["train", "--config", "c.toml"],
        "policy_hidden must be",
        _write("c.toml", "[policy_hidden]\na = 1\n"),
    ),
    (["train", "--config", "c.toml"], "is not valid TOML", _write("c.toml", "max_kl = = 1\n")),
    (["train", "--config", "c.json"], "is not valid JSON", _write("c.json", "{max_kl: 1")),
    (["train", "--config", "c.json"], "must hold a table of keys", _write("c.json", "[1, 2]")),
    (
        ["train", "--config", "c.toml"],
        "is not UTF-8 text",
        _write("c.toml", b"\xff\xfe\x00\x81binary"),
    ),
    (["train", "--config", "c.json"], "is not text", _write("c.json", b"{\x00\x00}")),
    (
        ["train", "--config", "c.yaml"],
        "unsupported extension '.yaml': optexp reads .toml and .json",
        _write("c.yaml", "max_kl: 0.1\n"),
    ),
    (["train", "--config", "missing.toml"], "does not exist and is not a preset name", None),
]


# --- run folders: (command, mutation of a copy of the good run, expected text) -------------
RUN_MUTATIONS: list[tuple[str, Callable[[Path], None] | None, str]] = [
    ("not-a-run", None, "not an optexp run folder (no config.json)"),
    ("missing", None, "no such folder"),
    (
        "config-garbage",
        lambda d: (d / "config.json").write_bytes(b"\x80\x04garbage"),
        "is not valid JSON",
    ),
    ("config-list", lambda d: (d / "config.json").write_text("[1]"), "must hold a JSON object"),
    ("config-unknown", lambda d: _edit_config(d, max_kll=1), "unknown config key 'max_kll'"),
    ("config-badvalue", lambda d: _edit_config(d, max_kl=-1), "max_kl must be"),
    (
        "config-edited",
        lambda d: _edit_config(d, max_kl=0.02),
        "disagrees with checkpoint iter-000002.pt on max_kl",
    ),
    (
        "config-env",
        lambda d: _edit_config(d, env="Pendulum-v1"),
        "disagrees with checkpoint iter-000002.pt on env",
    ),
    ("config-size", lambda d: _edit_config(d, vf_hidden=[7]), "on vf_hidden"),
    ("ckpt-empty", _corrupt_all("empty"), "no usable checkpoint"),
    ("ckpt-truncated", _corrupt_all("truncate"), "no usable checkpoint"),
    ("ckpt-garbage", _corrupt_all("garbage"), "checksum mismatch"),
    ("ckpt-bitflip", _corrupt_all("bitflip"), "checksum mismatch"),
    (
        "ckpt-no-sha",
        lambda d: [p.with_name(p.name + ".sha256").unlink() for p in _ckpts(d)],
        "has no checksum file",
    ),
    ("ckpt-legacy", lambda d: _legacy(d), "written by an older optexp"),
]


def _legacy(d: Path) -> None:
    """A run folder of the old format: one full-pickle checkpoints/latest.pt."""
    newest = _ckpts(d)[-1]
    newest.rename(newest.with_name("latest.pt"))
    for p in (d / "checkpoints").glob("iter-*"):
        p.unlink()


RUN_COMMANDS = [
    (["train", "--resume", "{d}", "--iters", "3"], "resume"),
    (["evaluate", "{d}", "--episodes", "1"], "load"),
    (["plot", "{d}", "--out", "{tmp}/p.png"], "plot"),
]


def _snapshot(root: Path) -> dict[str, bytes | None]:
    out: dict[str, bytes | None] = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = p.read_bytes() if p.is_file() else None
    return out


def _expect_one_line(argv: list[str], needle: str, capsys, root: Path) -> None:
    before = _snapshot(root)
    with warnings.catch_warnings(record=True) as caught, pytest.raises(SystemExit) as e:
        warnings.simplefilter("always")
        main(argv)
    err = capsys.readouterr().err
    shown = [w for w in caught if not issubclass(w.category, DeprecationWarning)]
    assert not shown, (argv, [str(w.message) for w in shown])  # the CLI would print these
    assert e.value.code == 2, (argv, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith("optexp: error: ") and "Traceback" not in err
    assert needle in lines[0], (argv, lines[0])
    after = _snapshot(root)
    assert after == before, (argv, set(after) ^ set(before))  # nothing created or changed


def _train_argv(args: list[str]) -> list[str]:
    if args[0] != "train":
        return args
    small = SMALL
    if any(a in ("cem", "cma") for a in args):  # population methods have no batch size
        small = SMALL[2:]
    return [args[0], *small, *args[1:]]


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize(
    "args,needle", NUMERIC_CASES + HUGE, ids=lambda a: " ".join(a) if isinstance(a, list) else None
)
def test_numeric_flag_rejected(args, needle, in_tmp, capsys):
    _expect_one_line(_train_argv(args), needle + " must be", capsys, in_tmp)


@pytest.mark.parametrize(
    "args,needle",
    FLAG_CASES + ENV_CASES,
    ids=lambda a: " ".join(a) if isinstance(a, list) else None,
)
def test_bad_flag_or_env(args, needle, in_tmp, capsys):
    _expect_one_line(_train_argv(args), needle, capsys, in_tmp)


@pytest.mark.parametrize(
    "args,needle,setup", CONFIG_CASES, ids=lambda a: " ".join(a) if isinstance(a, list) else None
)
def test_bad_config_file(args, needle, setup, in_tmp, capsys):
    if setup is not None:
        setup(in_tmp, in_tmp)
    _expect_one_line(_train_argv(args), needle, capsys, in_tmp)


def test_inert_flags_set_by_defaults_or_presets_are_not_errors(tmp_path):
    """Only an explicit non-default value of a flag the algorithm ignores is refused: field
    defaults, an environment's preset (Hopper-v5's vf_fit adam), a named preset file
    (thesis-hopper-vine's sampling vine), every Figure 4 cell, and saved run folders (resume,
    evaluate and plot read config.json as saved) all pass."""
    from optexp.config import config_from_dict, make_config
    from optexp.experiments.figure4 import SETTINGS, TASKS, expand_settings, setting_config
    from optexp.run.resume import apply_resume_overrides

    assert make_config({"algo": "cem"}, "thesis-hopper-vine").sampling == "vine"
    # the MuJoCo preset's value-fit keys are dropped for cma, which fits no value function
    assert make_config({"algo": "cma", "env": "Hopper-v5"}).vf_fit == "trust_region"
    assert make_config({"algo": "npg", "kl": "mean", "fisher": "hessian"}).kl == "mean"
    from optexp.config import owned_only

    for task in TASKS:
        for setting in expand_settings(SETTINGS, task):
            make_config(owned_only(setting_config(task, setting, "small")))  # as grid cells run
    saved = {**TrainConfig().to_dict(), "algo": "cem", "baseline": "time", "kl": "max"}
    cfg = config_from_dict(saved, "config.json")
    assert (cfg.algo, cfg.baseline, cfg.kl) == ("cem", "time", "max")
    resumed, _ = apply_resume_overrides(tmp_path, cfg, {"iters": 80}, log=False)
    assert resumed.iters == 80 and resumed.kl == "max"
    with pytest.raises(optexp.ConfigError, match="--kl 'max' has no effect with --algo cem"):
        TrainConfig(**{k: v for k, v in saved.items() if k != "baseline"}).validate()


def _other_value(name: str):
    """A valid value of field ``name`` other than its default."""
    from optexp.config import Choice, Flag, Int, _default

    c, d = constraint(name), _default(name)
    if isinstance(c, Choice):
        return next(o for o in c.choices() if o != d)
    if isinstance(c, Flag):
        return not d
    if isinstance(c, Int):
        if d is None:  # an optional count, off by default
            return max(c.lo, 1000)
        return d + 1 if d + 1 <= c.hi else d - 1
    if isinstance(d, tuple):
        return (*d, 7)
    if d is None:
        return c.coerce(name, 5)
    if isinstance(d, str):  # a text option (e.g. ray_address)
        return c.coerce(name, d + "x")
    return c.coerce(name, d * 0.5)


def _combinations() -> list[dict]:
    """Every (algorithm, sampler, baseline) a run can select."""
    from optexp.algos.base import algorithm_names, get_algorithm
    from optexp.sampling.registry import sampler_names

    out: list[dict] = []
    for algo in algorithm_names():
        if not get_algorithm(algo).uses_sampler:
            out.append({"algo": algo})
            continue
        for sampling in sampler_names():
            baselines = ("value_function", "time", "none") if sampling == "single_path" else ()
            for b in baselines or (None,):
                c = {"algo": algo, "sampling": sampling, **({"baseline": b} if b else {})}
                if b == "none":
                    c["advantage"] = "returns"  # raw Q̂ (GAE needs V)
                out.append(c)
    return out


def _unowned_cases() -> list[tuple[dict, str]]:
    from optexp.config import FIELD_NAMES, TrainConfig, owned_keys

    cases = []
    for combo in _combinations():
        owned = owned_keys(TrainConfig(**combo))
        cases += [(combo, k) for k in FIELD_NAMES if k not in owned]
    return cases


INERT_CASES = _unowned_cases()


def _run_cases() -> list[tuple[dict, str]]:
    """Per key, the first combination of each family (policy gradient, population) where it
    is unowned: the bit-for-bit "does nothing" runs (every case gets the refusal check)."""
    seen: set[tuple[str, bool]] = set()
    out = []
    for combo, key in INERT_CASES:
        fam = (key, "sampling" in combo)
        if fam not in seen:
            seen.add(fam)
            out.append((combo, key))
    return out


RUN_INERT = {(tuple(sorted(c.items())), k) for c, k in _run_cases()}


def test_the_ownership_map_covers_the_old_inert_gaps():
    """The gaps the hand-written table left (issue #18) are all refused now."""
    got = {(tuple(sorted(c.items())), k) for c, k in INERT_CASES}
    sp = {"sampling": "single_path", "baseline": "value_function"}
    for combo, key in [
        ({"algo": "trpo", "sampling": "vine"}, "lam"),
        ({"algo": "trpo", "sampling": "vine"}, "normalize_rewards"),
        ({"algo": "trpo", "sampling": "vine"}, "vf_target"),
        ({"algo": "trpo", "sampling": "vine"}, "steps_per_iter"),
        ({"algo": "cem"}, "lam"),
        ({"algo": "cma"}, "gamma"),
        ({"algo": "cem"}, "normalize_rewards"),
        ({"algo": "cma"}, "normalize_advantages"),
        ({"algo": "cem"}, "steps_per_iter"),
        ({"algo": "trpo", "sampling": "single_path", "baseline": "time"}, "vf_iters"),
        ({"algo": "npg", **sp}, "max_kl"),
    ]:
        assert (tuple(sorted(combo.items())), key) in got, (combo, key)


@pytest.mark.parametrize(("combo", "name"), INERT_CASES, ids=lambda x: str(x))
def test_every_unowned_key_is_refused_and_really_does_nothing(combo, name):
    """For every (algorithm, sampler, baseline) and every key no selected component owns: an
    explicit non-default value is one ConfigError naming the flag and the value; the default
    passes; and the ownership map is true — with the check off, the value leaves one iteration's
    policy (and V) bit for bit unchanged."""
    import dataclasses

    import torch

    from optexp.config import make_config
    from optexp.envs.make import make_env

    algo = combo["algo"]
    base: dict = {**combo, "num_envs": 2}
    if combo.get("sampling") == "single_path":
        base["steps_per_iter"] = 400 if combo.get("baseline") == "time" else 60
    if algo in ("cem", "cma"):
        base["population"] = 3  # small; population is no inert field for them
    if name in ("out", "env", "env_kwargs", "vec_env", "seed"):
        pytest.skip("owned by every run")
    import re

    try:
        value = _other_value(name)
    except StopIteration:
        pytest.skip(f"{name} has no second valid value")
    flag = "--" + name.replace("_", "-")
    with pytest.raises(
        optexp.ConfigError, match="^" + re.escape(f"{flag} {value!r} has no effect with --")
    ):
        make_config({**base, name: value})
    ref_cfg = make_config(base)
    if (tuple(sorted(combo.items())), name) not in RUN_INERT or (
        name == "baseline" and combo.get("sampling") == "vine"  # refused outright
    ):
        return  # refused; the bit-for-bit run is made for one combination per key and family

    def after_one_iteration(cfg):
        torch.manual_seed(0)
        a = build_algorithm(cfg, make_env(cfg.env, cfg.num_envs, seed=cfg.seed))[0]
        a.iteration()
        return {k: v for k, v in a.state_dict().items() if k in ("policy", "vf")}

    changed = dataclasses.replace(ref_cfg, **{name: value}).validate(check_inert=False)
    ref, got = after_one_iteration(ref_cfg), after_one_iteration(changed)
    for part in ref:
        for k in ref[part]:
            assert torch.equal(ref[part][k], got[part][k]), (part, k)


PLOT_SKIPS = ("ckpt", "config-edited", "config-env", "config-size")  # plot reads no checkpoint
RUN_CASES = [
    (m, c)
    for c in RUN_COMMANDS
    for m in RUN_MUTATIONS
    if not (c[0][0] == "plot" and m[0].startswith(PLOT_SKIPS))
]


@pytest.mark.parametrize(
    "mutation,command", RUN_CASES, ids=[f"{c[1]}-{m[0]}" for m, c in RUN_CASES]
)
def test_bad_run_folder(mutation, command, good_run, in_tmp, capsys):
    name, mutate, needle = mutation
    d = in_tmp / "run"
    if name == "not-a-run":
        d.mkdir()
    elif name != "missing":
        _copy(good_run, d)
        assert mutate is not None
        mutate(d)
    argv = [a.format(d=d, tmp=in_tmp) for a in command[0]]
    _expect_one_line(argv, needle, capsys, in_tmp)


def test_bad_resume_flags_and_outputs(good_run, in_tmp, capsys):
    d = _copy(good_run, in_tmp / "run")
    d2 = _copy(good_run, in_tmp / "copy-of-run")
    cases = [
        (
            ["train", "--resume", str(d), "--max-kl", "0.02", "--seed", "3"],
            "cannot change --max-kl, --seed when resuming",
        ),
        (["train", "--resume", str(d), "--env", "Pendulum-v1"], "cannot change --env"),
        (
            ["train", "--resume", str(d), "--config", "x.toml"],
            "--config cannot be combined with --resume",
        ),
        (["train", "--resume", str(d), "--out", str(in_tmp / "elsewhere")], "cannot change --out"),
        (["train", "--out", str(d)], "already holds a run: resume it with --resume"),
        (["train", "--out", str(d / "config.json")], "is an existing file"),
        (["train", "--out", str(d / "config.json" / "sub")], "is not writable"),
        (["train", "--out", str(d / "checkpoints")], "exists and is not empty"),
        (["plot", str(d), "--out", str(in_tmp / "c.xyz")], "unsupported format '.xyz'"),
        (["plot", str(d), "--out", str(d / "config.json" / "c.png")], "is not writable"),
        (["plot", str(d), "--out", str(d)], "is a folder"),
        (
            ["plot", str(d), "--out", str(in_tmp / "p.png"), "--y", "reward"],
            "column 'reward' is not in",
        ),
        (
            ["plot", str(d), "--out", str(in_tmp / "p.png"), "--x", "time"],
            "column 'time' is not in",
        ),
        (["plot", str(d), str(d), "--out", str(in_tmp / "p.png")], "is given twice"),
        (
            ["plot", str(d), str(d2), "--out", str(in_tmp / "p.png")],
            "would hold seed 0 more than once",
        ),
        (
            ["plot", str(d), "--out", str(in_tmp / "p.png"), "--label", "a", "b"],
            "--label needs one label per run folder: got 2 labels for 1 folders",
        ),
        (
            ["plot", str(d), "--out", str(in_tmp / "p.png"), "--group-by", "colour"],
            "--group-by 'colour' is not a config field",
        ),
        (["evaluate", str(d), "--episodes", "0"], "episodes must be an integer in [1,"),
        (["evaluate", str(d), "--video", str(in_tmp / "v.avi")], "unsupported format '.avi'"),
        (
            ["evaluate", str(d), "--video", str(in_tmp / "v.mp4"), "--video-episodes", "0"],
            "--video-episodes must be",
        ),
        (["export", str(d), str(in_tmp / "p.onnx")], "must end in .pt2"),
    ]
    for argv, needle in cases:
        _expect_one_line(
            _train_argv(argv) if "--resume" not in argv else argv, needle, capsys, in_tmp
        )


def test_progress_csv_garbage_for_plot(good_run, in_tmp, capsys):
    d = _copy(good_run, in_tmp / "run")
    (d / "progress.csv").write_bytes(b"\x80\x04\x95garbage,\n1,2,3\x00")
    _expect_one_line(
        ["plot", str(d), "--out", str(in_tmp / "p.png")],
        "is not a valid progress.csv",
        capsys,
        in_tmp,
    )


def test_nonfinite_env_keeps_last_good_checkpoint(in_tmp, capsys):
    """NaN reward from sub-environment 1 in iteration 2: one line naming both; 1-2 stay."""
    d = in_tmp / "nan"
    argv = [
        "train",
        "--env",
        "optexp_test_envs:make_bad_second",
        "--out",
        str(d),
        "--iters",
        "4",
        "--steps-per-iter",
        "200",
        "--num-envs",
        "2",
        "--no-progress",
    ]
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1
    assert "iteration 2" in err[0] and "non-finite reward" in err[0]
    assert "sub-environment 1;" in err[0] and "(2 iterations done) is kept" in err[0]
    assert [p.name for p in _ckpts(d)] == ["iter-000001.pt", "iter-000002.pt"]
    assert len(optexp.run.logger.read_progress(d / "progress.csv")) == 2


def test_nan_at_first_iteration_leaves_no_folder(in_tmp, capsys):
    argv = [
        "train",
        "--env",
        "optexp_test_envs:make_bad_second",
        "--env-kwargs",
        '{"bad_step": 3}',
        "--out",
        str(in_tmp / "nan0"),
        *SMALL,
    ]
    _expect_one_line(argv, "iteration 0", capsys, in_tmp)


def test_vine_q_values_below_k_is_refused(in_tmp, capsys):
    argv = ["train", "--sampling", "vine", "--vine-q-values", "3", "--no-progress"]
    needle = "vine_q_values 3 gives no rollout-set state: each state takes K = 4 Q-values"
    _expect_one_line([*argv, "--num-envs", "2"], needle, capsys, in_tmp)


def test_failed_start_removes_the_empty_parents_it_made(in_tmp, capsys):
    """--out x/y/z/run and the default runs/...: a start that fails leaves no empty folders."""
    base = ["train", "--env", "optexp_test_envs:make_bad_second", "--env-kwargs"]
    argv = [*base, '{"bad_step": 3}', *SMALL]
    _expect_one_line(
        [*argv, "--out", str(in_tmp / "x" / "y" / "z" / "run")], "iteration 0", capsys, in_tmp
    )
    _expect_one_line(argv, "iteration 0", capsys, in_tmp)  # runs/<name>
    (in_tmp / "x").mkdir()  # a parent that existed before stays
    _expect_one_line([*argv, "--out", str(in_tmp / "x" / "run")], "iteration 0", capsys, in_tmp)
    assert (in_tmp / "x").is_dir()


def test_nonfinite_parameters_stop_the_update(in_tmp, capsys, monkeypatch):
    """An update that writes NaN parameters stops the run; nothing NaN is checkpointed."""
    import torch

    from optexp.run import trainer

    real = trainer.iteration
    calls = []

    def poisoned(c):
        stats = real(c)
        calls.append(1)
        if len(calls) == 2:
            with torch.no_grad():
                next(c.policy.parameters()).fill_(math.nan)
        return stats

    monkeypatch.setattr(trainer, "iteration", poisoned)
    d = in_tmp / "p"
    with pytest.raises(SystemExit) as e:
        main(["train", *SMALL, "--iters", "3", "--out", str(d)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1
    assert "iteration 1" in err[0] and "policy update produced non-finite parameters" in err[0]
    assert [p.name for p in _ckpts(d)] == ["iter-000001.pt"]


def test_real_subprocess_one_line(tmp_path):
    """Through a real process: no traceback, exit 2 (and no segfault) for a few cases."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent / "src"), str(TESTS)])}
    for args in (["--max-kl", "inf"], ["--num-envs", "1e9"], ["--policy-hidden", "99999999"]):
        r = subprocess.run(
            [sys.executable, "-m", "optexp.cli", "train", *args],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "normalize,where",
    [
        ("--no-normalize-obs", "at step 24 in sub-environment 1;"),
        ("--normalize-obs", "at step 24 in every sub-environment (0-1; a running normalizer"),
    ],
)
def test_nonfinite_observation_names_the_sub_environment(normalize, where, in_tmp, capsys):
    kw = '{"bad_step": 25, "bad_value": "inf", "bad_what": "obs"}'
    argv = ["train", *SMALL, "--env", "optexp_test_envs:make_bad_second", "--env-kwargs", kw]
    argv += [normalize, "--out", str(in_tmp / "o")]
    _expect_one_line(argv, "non-finite observation " + where, capsys, in_tmp)


def test_empirical_fisher_with_enumerated_vine_actions_is_one_line(tmp_path, capsys):
    argv = ["train", "--env", "CartPole-v1", "--sampling", "vine", "--fisher", "empirical"]
    argv += ["--iters", "1", "--out", str(tmp_path / "r"), "--no-progress"]
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "enumerates them" in err[0]
    assert not (tmp_path / "r").exists()


def test_max_kl_with_empirical_fisher_is_one_line(tmp_path, capsys):
    argv = ["train", "--kl", "max", "--fisher", "empirical", "--iters", "1"]
    argv += ["--out", str(tmp_path / "r"), "--no-progress"]
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--fisher analytic" in err[0]
    assert not (tmp_path / "r").exists()


RESUME_REFUSALS = [  # issue 23, items 2-3: (mutation, extra flags, expected text)
    (
        lambda d: (d / "progress.csv").unlink(),
        [],
        "is missing but the newest checkpoint has done 2",
    ),
    (
        lambda d: (d / "progress.csv").write_bytes(
            b"".join((d / "progress.csv").read_bytes().splitlines(keepends=True)[:-1])
        ),
        ["--iters", "3"],
        "holds rows for 1 of the 2 iterations the newest checkpoint has done",
    ),
    (None, ["--target-return", "60"], "target_return None -> 60.0 would not continue it"),
    (None, ["--keep-checkpoints", "1"], "keep_checkpoints 3 -> 1 would not continue it"),
    (None, ["--iters", "1"], "iters 2 -> 1 would not continue it, so nothing was changed"),
]


@pytest.mark.parametrize(
    "mutate,flags,needle", RESUME_REFUSALS, ids=[c[2][:30] for c in RESUME_REFUSALS]
)
def test_resume_refusals(mutate, flags, needle, good_run, in_tmp, capsys):
    d = _copy(good_run, in_tmp / "run")
    if mutate is not None:
        mutate(d)
    _expect_one_line(["train", "--resume", str(d), *flags], needle, capsys, in_tmp)


# --- issue 23, item 5: the last tracebacks, each through a real process --------------------

FAULTY = "optexp_test_envs:make_faulty"
SUBPROCESS_CASES = [
    (
        ["train", "--env", FAULTY, "--env-kwargs", '{"fault": "reset"}'],
        "optexp_test_envs:make_faulty: reset() raised RuntimeError: the simulator failed to start",
    ),
    (
        ["train", "--env", FAULTY, "--env-kwargs", '{"fault": "step"}'],
        "step() raised RuntimeError: the simulator diverged",
    ),
    (
        ["train", "--env", FAULTY, "--env-kwargs", '{"fault": "obs"}'],
        "(its observation does not match its observation_space Box(-inf, inf, (2,), float32))",
    ),
    (
        ["train", "--env", FAULTY, "--env-kwargs", '{"fault": "reward"}'],
        "could not convert string to float: 'high' (its reward must be a number)",
    ),
    (["evaluate", "{d}", "--episodes", "1", "--video", "/proc/x.gif"], "folder '/proc' is"),
    (["export", "{d}", "/proc/x.pt2"], "cannot write '/proc/x.pt2': folder '/proc' is not"),
    (["export", "{d}", "/proc/sub/x.pt2"], "cannot write '/proc/sub/x.pt2': folder '/proc' is"),
    (
        ["train", "--policy-hidden", "65536", "65536"],
        "--policy-hidden 65536 65536 makes a network of 4.3e+09 parameters (17.2 GB as float32",
    ),
]


def _run_cli(args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    path = os.pathsep.join([str(TESTS.parent / "src"), str(TESTS)])
    return subprocess.run(
        [sys.executable, "-m", "optexp.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": path, **env},
    )


def _assert_one_line(r: subprocess.CompletedProcess, needle: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("optexp: error: "), r.stderr
    assert needle in lines[0], lines[0]


SUBPROCESS_IDS = [
    "env-reset",
    "env-step",
    "env-obs",
    "env-reward",
    "video-proc",
    "export-proc",
    "export-proc-sub",
    "huge-net",
]


@pytest.mark.parametrize("args,needle", SUBPROCESS_CASES, ids=SUBPROCESS_IDS)
def test_former_tracebacks_are_one_line_in_a_real_process(args, needle, good_run, tmp_path):
    if "65536" in args:
        from optexp.run.resources import available_memory

        mem = available_memory()
        if mem is None or mem > 100e9:  # the check would pass, and the test allocate 17 GB
            pytest.skip("this machine could hold a 65536x65536 network")
    d = _copy(good_run, tmp_path / "run")
    before = _snapshot(tmp_path)
    argv = [a.replace("{d}", str(d)) for a in args]
    if argv[0] == "train":
        argv += [*SMALL, "--out", str(tmp_path / "new")]
    _assert_one_line(_run_cli(argv, tmp_path), needle)
    assert _snapshot(tmp_path) == before  # nothing left behind, eval.json not written


def test_network_memory_check_counts_the_parameters(tmp_path):
    """The estimate is the networks' real parameter count (policy mean net + log-std aside)."""
    from optexp.config import make_config
    from optexp.run import resources
    from optexp.run.trainer import build

    cfg = make_config({"policy_hidden": (7, 5), "vf_hidden": (6,), "num_envs": 2})
    c = build(cfg)
    obs, act = 4, 1
    assert resources.mlp_parameters([obs, 7, 5, act]) == (4 * 7 + 7) + (7 * 5 + 5) + (5 + 1)
    n_policy = sum(p.numel() for p in c.policy.parameters())
    assert n_policy <= resources.mlp_parameters([obs, 7, 5, 2 * act])
    need = (
        4
        * resources.TRAINING_COPIES
        * (resources.mlp_parameters([obs, 7, 5, 2]) + resources.mlp_parameters([obs + 1, 6, 1]))
    )
    resources.check_network_memory(cfg, c.env, available=need)
    with pytest.raises(optexp.ConfigError, match="--policy-hidden 7 5 makes a network of 87 par"):
        resources.check_network_memory(cfg, c.env, available=need - 1)
    c.env.close()


def test_train_checks_network_memory_before_building(tmp_path, monkeypatch):
    from optexp.run import resources

    monkeypatch.setattr(resources, "available_memory", lambda: 1000)
    with pytest.raises(optexp.ConfigError, match="GB of memory is available: use smaller layers"):
        optexp.train(out=str(tmp_path / "r"), policy_hidden=(7, 5), num_envs=2, progress=False)
    assert not (tmp_path / "r").exists()


def test_video_failures_come_before_any_episode(good_run, tmp_path):
    """A classic-control task without pygame, and MuJoCo with a GL backend that is missing:
    one line with the right hint, before evaluation (eval.json untouched), and none of
    MuJoCo's "Exception ignored" tracebacks at exit."""
    import importlib.util

    if importlib.util.find_spec("pygame") is None:
        d = tmp_path / "cp"
        optexp.train(out=str(d), env="CartPole-v1", iters=1, steps_per_iter=200, num_envs=2)
        r = _run_cli(["evaluate", str(d), "--video", str(tmp_path / "v.gif")], tmp_path)
        _assert_one_line(r, "pip install 'optexp[video]' (pygame draws Gymnasium's classic")
        assert not (d / "eval.json").exists() and not (tmp_path / "v.gif").exists()
    d = tmp_path / "hop"
    hopper = {"env": "Hopper-v5", "steps_per_iter": 64, "num_envs": 2, "policy_hidden": (4,)}
    optexp.train(out=str(d), iters=1, vf_hidden=(4,), progress=False, **hopper)
    r = _run_cli(
        ["evaluate", str(d), "--video", str(tmp_path / "h.gif")], tmp_path, MUJOCO_GL="osmesa"
    )
    if r.returncode == 0:
        pytest.skip("OSMesa renders on this machine")
    _assert_one_line(r, "Hopper-v5 could not render (")
    assert "MUJOCO_GL=egl (MUJOCO_GL is 'osmesa' here)" in r.stderr
    assert "Exception ignored" not in r.stderr + r.stdout
    assert not (d / "eval.json").exists()


def test_predict_on_an_empty_batch_and_a_nan_observation(good_run):
    import numpy as np

    from optexp.errors import NonFiniteError

    agent = optexp.load(good_run)
    empty = agent.predict(np.zeros((0, 4), np.float32))
    assert empty.shape == (0, 1) and empty.dtype == agent.predict(np.zeros(4)).dtype
    with pytest.raises(NonFiniteError, match=r"obs holds a non-finite value \(nan at"):
        agent.predict(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(NonFiniteError, match="inf at index"):
        agent.predict(np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, np.inf, 0.0]]))
