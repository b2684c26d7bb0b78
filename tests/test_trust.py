"""Trust: safe loading, permissions, checksums and fallback, the run-folder lock, and resume
behaviour that never lies (issue 7)."""

from __future__ import annotations

import io
import json
import os
import pickle
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import optexp
from optexp.cli import main
from optexp.errors import CheckpointError
from optexp.run.checkpoint import list_checkpoints, load_latest
from optexp.run.logger import is_timing, read_progress
from optexp.run.run_dir import folder_name

SMALL = {"steps_per_iter": 200, "num_envs": 2, "progress": False}
TESTS = Path(__file__).parent
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent / "src"), str(TESTS)])}


def _strip(rows):
    return [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]


def _params(d: Path):
    return load_latest(d).state["components"]["policy"]


@pytest.fixture(scope="module")
def run3(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("r3") / "run"
    optexp.train(out=str(d), iters=3, **SMALL)
    return d


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# --- security -----------------------------------------------------------------------------


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_payloads(marker: Path) -> dict[str, bytes]:
    raw = pickle.dumps(_Evil(marker))
    buf = io.BytesIO()
    torch.save({"next_iter": 3, "x": _Evil(marker)}, buf)
    return {"raw pickle": raw, "torch.save zip": buf.getvalue()}


# (file, command) pairs where the command reads the file (config.json: every command)
READS = {
    ("checkpoint", "train"),
    ("checkpoint", "evaluate"),
    ("checkpoint", "export"),
    ("progress.csv", "plot"),
    ("progress.csv", "train"),
}


@pytest.mark.parametrize("kind", ["raw pickle", "torch.save zip"])
def test_malicious_pickle_in_every_file_is_never_run(kind, run3, tmp_path, monkeypatch, capsys):
    """A crafted pickle (with a matching checksum) in each file optexp reads: refused with one
    line by train --resume, evaluate, plot, export and optexp.load; the payload never runs."""
    import hashlib

    monkeypatch.chdir(tmp_path)
    marker = tmp_path / "pwned"
    payload = _evil_payloads(marker)[kind]
    targets = ["checkpoint", "config.json", "progress.csv", "run.lock", "--config file"]
    commands = [
        ["train", "--resume", "{d}", "--iters", "4"],
        ["evaluate", "{d}", "--episodes", "1"],
        ["plot", "{d}", "--out", str(tmp_path / "p.png")],
        ["export", "{d}", str(tmp_path / "a.pt2")],
    ]
    for i, target in enumerate(targets):
        d = _copy(run3, tmp_path / f"run{i}")
        if target == "checkpoint":
            for p in list_checkpoints(d):
                p.write_bytes(payload)
                sha = hashlib.sha256(payload).hexdigest()
                p.with_name(p.name + ".sha256").write_text(sha)
        elif target == "--config file":
            (tmp_path / "evil.toml").write_bytes(payload)
            (tmp_path / "evil.json").write_bytes(payload)
        else:
            (d / target).write_bytes(payload)
        argvs = [[a.format(d=d) for a in c] for c in commands]
        if target == "--config file":
            argvs = [["train", "--config", str(tmp_path / f"evil.{x}")] for x in ("toml", "json")]
        for argv in argvs:
            try:
                main(argv)
                code = 0
            except SystemExit as e:
                code = e.code
            err = capsys.readouterr().err.strip().splitlines()
            reads = target in ("config.json", "--config file") or (target, argv[0]) in READS
            if reads:
                assert code == 2 and len(err) == 1 and "error" in err[0], (target, argv, err)
            else:
                assert code == 0, (target, argv, err)
            assert not marker.exists(), (target, argv)
        if target == "checkpoint":
            with pytest.raises(CheckpointError):
                optexp.load(d)
            assert not marker.exists()
    if kind == "torch.save zip":  # the payload is live: unrestricted unpickling would run it
        torch.load(io.BytesIO(payload), weights_only=False)
        assert marker.exists()


def test_run_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        d = tmp_path / "r"
        optexp.train(out=str(d), iters=1, **SMALL)
        optexp.run.evaluate.evaluate(d, episodes=1)
    finally:
        os.umask(old)
    files = [d / "config.json", d / "progress.csv", d / "eval.json", *d.glob("checkpoints/*")]
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o644, f


# --- checksums, last K, fallback --------------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncated", "empty", "bitflip", "garbage"])
def test_bad_newest_checkpoint_falls_back(damage, run3, tmp_path, capsys):
    """A damaged newest checkpoint: one warning line, the previous one is used, and resuming
    from it reproduces the undamaged run bit for bit."""
    d = _copy(run3, tmp_path / "run")
    newest = list_checkpoints(d)[0]
    data = newest.read_bytes()
    bad = {
        "truncated": data[: len(data) // 2],
        "empty": b"",
        "bitflip": data[:500] + bytes([data[500] ^ 1]) + data[501:],
        "garbage": os.urandom(len(data)),
    }[damage]
    newest.write_bytes(bad)
    loaded = load_latest(d)
    err = capsys.readouterr().err.strip().splitlines()
    assert loaded.path.name == "iter-000002.pt"
    assert len(err) == 1 and "iter-000003.pt" in err[0] and "using iter-000002.pt" in err[0]
    res = optexp.train(resume=d, progress=False)
    assert _strip(res.rows) == _strip(read_progress(run3 / "progress.csv"))
    for k, v in _params(run3).items():
        assert torch.equal(v, _params(d)[k])


def test_keeps_the_last_k_checkpoints(tmp_path):
    d = tmp_path / "r"
    optexp.train(out=str(d), iters=5, keep_checkpoints=2, **SMALL)
    names = sorted(p.name for p in (d / "checkpoints").iterdir())
    assert names == [
        "iter-000004.pt",
        "iter-000004.pt.sha256",
        "iter-000005.pt",
        "iter-000005.pt.sha256",
    ]


# --- lock ----------------------------------------------------------------------------------

_HOLD = (
    "import sys, time; from optexp.run.run_dir import RunLock; "
    "RunLock(run_dir=sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(120)"
)


def test_live_lock_is_refused_and_stale_lock_taken_over(run3, tmp_path, capsys):
    d = _copy(run3, tmp_path / "run")
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(d)], stdout=subprocess.PIPE, text=True, env=ENV
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        for argv in (["train", "--resume", str(d), "--iters", "4"],):
            with pytest.raises(SystemExit) as e:
                main(argv)
            err = capsys.readouterr().err.strip().splitlines()
            assert e.value.code == 2 and len(err) == 1
            assert f"is in use by a live run (pid {holder.pid})" in err[0]
        empty = tmp_path / "empty"
        empty.mkdir()
        h2 = subprocess.Popen(
            [sys.executable, "-c", _HOLD, str(empty)], stdout=subprocess.PIPE, text=True, env=ENV
        )
        assert h2.stdout.readline().strip() == "locked"
        with pytest.raises(optexp.ConfigError, match="in use by a live run"):
            optexp.train(out=str(empty), iters=1, **SMALL)
        assert [p.name for p in empty.iterdir()] == ["run.lock"]  # the live run's files stay
        h2.kill()
        h2.wait()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    res = optexp.train(resume=d, iters=4, progress=False)  # the dead holder's lock is stale
    assert res.status == "completed" and len(res.rows) == 4


# --- resume that never lies -----------------------------------------------------------------


def test_resume_extends_updates_config_and_logs(run3, tmp_path, capsys):
    d = _copy(run3, tmp_path / "run")
    optexp.train(resume=d, iters=5, progress=False)
    assert json.loads((d / "config.json").read_text())["iters"] == 5
    assert "resume: iters 3 -> 5" in (d / "changes.log").read_text()
    res = optexp.train(resume=d, progress=False)
    assert res.status == "already_finished"
    assert "is already finished (5 of 5 iterations done; to continue it" in capsys.readouterr().out
    # the same value as saved is not a change, and is accepted
    assert optexp.train(resume=d, seed=0, max_kl=0.01, progress=False).status == "already_finished"
    with pytest.raises(optexp.ConfigError, match="cannot change --max-kl when resuming"):
        optexp.train(resume=d, max_kl=0.02, iters=9)


def test_total_steps_sets_iterations(tmp_path):
    res = optexp.train(out=str(tmp_path / "r"), total_steps=500, **SMALL)
    assert len(res.rows) == 2 and res.rows[-1]["env_steps"] == 400  # ⌊500 / 200⌋: never past
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    assert cfg["total_steps"] == 500 and cfg["iters"] == 2
    res = optexp.train(resume=tmp_path / "r", total_steps=1000, progress=False)
    assert len(res.rows) == 5


def test_target_return_stops_and_resume_says_finished(tmp_path, capsys):
    d = tmp_path / "r"
    res = optexp.train(out=str(d), iters=10, target_return=-1e9, **SMALL)
    assert res.status == "target_reached" and len(res.rows) == 1
    assert optexp.train(resume=d, progress=False).status == "already_finished"
    assert "reached target_return" in capsys.readouterr().out


def test_failed_start_leaves_nothing_and_alias_names_the_same_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert folder_name("cartpole", "trpo", 0) == folder_name("ContinuousCartPole-v0", "trpo", 0)
    with pytest.raises(Exception, match="non-finite"):
        optexp.train(env="optexp_test_envs:make_bad_second", env_kwargs={"bad_step": 3}, **SMALL)
    assert not (tmp_path / "runs").exists()  # nor the empty runs/ it made
    res = optexp.train(env="cartpole", iters=1, **SMALL)
    assert res.run_dir == Path("runs/ContinuousCartPole-v0-trpo-s0")  # not ...-2
    res2 = optexp.train(env="ContinuousCartPole-v0", iters=1, **SMALL)
    assert res2.run_dir == Path("runs/ContinuousCartPole-v0-trpo-s0-2")


def test_killed_before_first_checkpoint_resumes_from_zero(tmp_path, capsys):
    d = tmp_path / "r"
    optexp.train(out=str(d), iters=2, **SMALL)
    for p in (d / "checkpoints").iterdir():
        p.unlink()
    res = optexp.train(resume=d, progress=False)
    assert "no checkpoint yet: starting it again from iteration 0" in capsys.readouterr().err
    ref = optexp.train(out=str(tmp_path / "ref"), iters=2, **SMALL)
    assert _strip(res.rows) == _strip(ref.rows)


def test_ctrl_c_prints_folder_and_resume_command(tmp_path):
    d = tmp_path / "r"
    cmd = [sys.executable, "-m", "optexp.cli", "train", "--out", str(d), "--iters", "100000"]
    cmd += ["--steps-per-iter", "200", "--num-envs", "2", "--no-progress"]
    # a shell that starts jobs in the background (`cmd &`, as CI runners may) makes its children
    # ignore SIGINT, and Python then installs no KeyboardInterrupt handler: restore the default
    proc = subprocess.Popen(
        cmd,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=ENV,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 60
    # wait for a second checkpoint: the first is then complete (its checksum written and
    # counted by the trainer), whatever the disk's latency
    while time.time() < deadline and len(list_checkpoints(d)) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"resume with: optexp train --resume {d}" in lines[0], err
    assert "Traceback" not in err


# --- custom environments --------------------------------------------------------------------


def test_custom_env_callable_module_id_and_kwargs(tmp_path):
    import optexp_test_envs as te

    a = optexp.train(
        env=te.make_drift, env_kwargs={"scale": 2.0}, out=str(tmp_path / "a"), iters=2, **SMALL
    )
    cfg = json.loads((a.run_dir / "config.json").read_text())
    assert cfg["env"] == "optexp_test_envs:make_drift" and cfg["env_kwargs"] == {"scale": 2.0}
    b = optexp.train(
        env="optexp_test_envs:make_drift",
        env_kwargs={"scale": 2.0},
        out=str(tmp_path / "b"),
        iters=2,
        **SMALL,
    )
    assert _strip(a.rows) == _strip(b.rows)
    c = optexp.train(env="optexp_test_envs:make_drift", out=str(tmp_path / "c"), iters=2, **SMALL)
    assert _strip(c.rows) != _strip(a.rows)  # the kwargs reached the constructor
    m = optexp.train(
        env="optexp_test_envs:optexp_test_envs/Drift-v0", out=str(tmp_path / "m"), iters=1, **SMALL
    )
    assert len(m.rows) == 1
    local = optexp.train(env=lambda: te.Drift(scale=2.0), out=str(tmp_path / "l"), iters=2, **SMALL)
    assert _strip(local.rows) == _strip(a.rows)


def test_custom_env_state_protocol_resumes_bit_for_bit(tmp_path, capsys):
    kw = {"env": "optexp_test_envs:make_drift", **SMALL}
    full = optexp.train(out=str(tmp_path / "full"), iters=4, **kw)
    optexp.train(out=str(tmp_path / "part"), iters=2, **kw)
    part = optexp.train(resume=tmp_path / "part", iters=4, progress=False)
    assert _strip(part.rows) == _strip(full.rows)
    optexp.train(env="optexp_test_envs:make_opaque", out=str(tmp_path / "o"), iters=1, **SMALL)
    optexp.train(resume=tmp_path / "o", iters=2, progress=False)
    assert "is not bit-for-bit identical" in capsys.readouterr().err


# --- CLI daily use -------------------------------------------------------------------------


def test_help_version_print_config(tmp_path, monkeypatch, capsys):
    from optexp.cli import build_parser

    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, sub in subs.choices.items():
        for action in sub._actions:
            assert action.help, (name, action.dest)  # every argument has help text
    train_help = subs.choices["train"].format_help()
    for choice in ("{trpo,npg,vpg,cem,cma}", "{analytic,hessian,empirical}", "{trust_region,adam}"):
        assert choice in train_help
    assert "2048 for the MuJoCo tasks" in " ".join(train_help.split())
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"optexp {optexp.__version__}"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text("max_kl = 0.02\ncg_iters = 7\n")
    main(
        ["train", "--env", "Hopper-v5", "--config", "c.toml", "--cg-iters", "12", "--print-config"]
    )
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["policy_hidden"] == [64, 64] and cfg["max_kl"] == 0.02 and cfg["cg_iters"] == 12
    assert cfg["out"] == "runs/Hopper-v5-trpo-s0"
    assert not (tmp_path / "runs").exists()


def test_presets_lists_env_presets_and_files(capsys):
    main(["presets"])
    out = capsys.readouterr().out
    assert "Hopper-v5" in out and "--steps-per-iter 2048" in out
    assert "--policy-hidden 64 64 " in out and "--normalize-obs" in out  # as the flags take them
    assert "cartpole-quick" in out and "a quick check" in out
    cfg = optexp.make_config(config_file="cartpole-quick")
    assert cfg.iters == 20 and cfg.target_return == 950.0


def test_tensorboard_x_axis_is_env_steps(tmp_path, monkeypatch):
    """Scalars are logged at step = env_steps; a resume purges events after its start step."""
    import types

    calls: list[tuple[str, float, int]] = []
    purges: list[int] = []

    class FakeWriter:
        def __init__(self, logdir: str, purge_step: int = 0) -> None:
            purges.append(purge_step)

        def add_scalar(self, tag: str, value: float, step: int) -> None:
            calls.append((tag, value, step))

        def flush(self) -> None: ...

        def close(self) -> None: ...

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = FakeWriter  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    d = tmp_path / "tb"
    optexp.train(out=str(d), iters=2, **SMALL)
    optexp.train(resume=d, iters=3, progress=False)
    assert purges == [0, 400]
    steps = sorted({s for tag, _, s in calls if tag == "return_mean"})
    assert steps == [200, 400, 600]
    assert ("iteration", 1.0, 400) in calls


def test_print_config_with_resume_changes_nothing(run3, tmp_path, capsys):
    d = _copy(run3, tmp_path / "run")
    before = (d / "config.json").read_bytes()
    main(["train", "--resume", str(d), "--iters", "7", "--print-config"])
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["iters"] == 7 and cfg["out"] == str(d)
    assert (d / "config.json").read_bytes() == before and not (d / "changes.log").exists()


def test_missing_dependency_names_the_right_extra():
    from optexp.envs.make import _extra_for

    assert _extra_for("Hopper-v5") == "pip install 'optexp[mujoco]'"
    assert _extra_for("LunarLander-v3") == "pip install 'optexp[box2d]'"
    assert _extra_for("CarRacing-v3") == "pip install 'optexp[box2d]'"
