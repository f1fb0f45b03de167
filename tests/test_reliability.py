"""Nothing lost, nothing faked: one test per fault of issue 12, each failing on the code before.

Numbered as the issue: 1 a killed sweep worker, 2 a refused resume, 3 a reused run folder,
4 repeated seeds, 5 the report's folder, 6 a planted symlink, 7 a corrupted checkpoint, 8 input
that slipped through or failed late, 9 a signal swallowed during the imports, 10 file modes.
Most run ``main()`` in this process (see ``tests/conftest.py``); the signal and sweep cases run
real subprocesses and synchronise on events they can observe (a file, a line), never on sleeps.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import re
import shutil
import signal
import stat
import struct
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import pytest
import torch
from conftest import assert_one_line_error
from test_faults import NAN_PPO, TINY, compose_cfg, nan_gradients_after, train_in_process

from rl4eng import cli as cli_module
from rl4eng import evaluate as ev_cli
from rl4eng import report as rep
from rl4eng import train as train_cli
from rl4eng.cli import ConfigError
from rl4eng.plants import build_env
from rl4eng.run import checkpoint as checkpoint_module
from rl4eng.run.checkpoint import CHECKPOINT_NAME
from rl4eng.run.logs import CSV_HEADER, truncate_csv_logs


@pytest.fixture
def cli(in_process_cli):
    """``python -m rl4eng.<module> ARGS`` in this process (conftest.in_process_cli)."""
    return in_process_cli


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield 0o644
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.lstat().st_mode)


# ------------------------------------------------------------------ 6. a planted symlink
def test_a_symlink_planted_at_a_temporary_name_redirects_no_write(tmp_path, cli):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".config.yaml.tmp").symlink_to(victim)
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 0, err
    assert victim.read_text() == "precious\n"
    assert not (run / "config.yaml").is_symlink()
    assert "algo:" in (run / "config.yaml").read_text()

    # The CSV trim of a resume: a planted link at the old fixed name is never followed either.
    log = run / "logs" / "scalars" / "train" / "reward.csv"
    log.write_text("64,1.0\n128,2.0\n")
    (log.parent / ".reward.csv.tmp").symlink_to(victim)
    truncate_csv_logs(run, 64)
    assert victim.read_text() == "precious\n"
    assert not log.is_symlink() and log.read_text() == "64,1.0\n"


# ------------------------------------------------------------------------ 10. file modes
@pytest.mark.slow
def test_results_and_failure_records_get_the_umasks_mode(tmp_path, umask_022, monkeypatch, cli):
    ev_cli.write_json(tmp_path / "x.json", {"a": 1})
    assert mode(tmp_path / "x.json") == umask_022
    run = tmp_path / "run"
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 0, err
    for name in ("results.json", "config.yaml", "checkpoint.pt", "comparison.md"):
        assert mode(run / name) == umask_022, name

    nan_gradients_after(monkeypatch, calls=1)
    failed = tmp_path / "failed"
    code, _, err = cli(
        "train",
        [
            *NAN_PPO,
            f"hydra.run.dir={failed}",
        ],
    )
    assert code == 1, err
    assert mode(failed / "failed.json") == umask_022


# ------------------------------------------------------------------ 7. a corrupted checkpoint
@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished grid world Q-learning run (seed 3), never modified by the tests."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train_in_process(["env=gridworld", "algo=qlearning", "seed=3", *TINY], out)
    return out


def reorder_rows(checkpoint: Path) -> None:
    """Swap the two halves of the largest tensor's bytes in place: a valid file, other weights."""
    with zipfile.ZipFile(checkpoint) as archive:
        tensors = [i for i in archive.infolist() if "/data/" in i.filename]
        entry = max(tensors, key=lambda i: i.file_size)
    data = bytearray(checkpoint.read_bytes())
    # The entry's bytes follow its local header (30 bytes, then the name and the extra field).
    name_len, extra_len = struct.unpack(
        "<HH", data[entry.header_offset + 26 : entry.header_offset + 30]
    )
    start = entry.header_offset + 30 + name_len + extra_len
    half = entry.file_size // 2
    block = data[start : start + 2 * half]
    data[start : start + 2 * half] = block[half:] + block[:half]
    checkpoint.write_bytes(bytes(data))


def test_a_corrupted_checkpoint_is_refused_naming_the_file(tmp_path, finished, cli):
    run = tmp_path / "copy"
    shutil.copytree(finished, run)
    reorder_rows(run / CHECKPOINT_NAME)
    torch.load(run / CHECKPOINT_NAME, weights_only=True)  # torch itself loads it without a word
    code, _, err = cli(
        "evaluate", [f"checkpoint={run}", "eval.episodes=5", f"hydra.run.dir={tmp_path / 'e'}"]
    )
    assert code == 2
    assert_one_line_error(err, str(run / CHECKPOINT_NAME), "is corrupt", "checksum")
    assert not (tmp_path / "e").exists()
    code, _, err = cli("train", [f"resume={run}"])
    assert code == 2
    assert_one_line_error(err, str(run / CHECKPOINT_NAME), "is corrupt")


# ------------------------------------------------------------------ 5. the report's folder
def test_the_report_goes_into_the_first_path_as_help_says(tmp_path, finished, capsys):
    a, b = tmp_path / "disk1" / "A", tmp_path / "disk2" / "deep" / "B"
    shutil.copytree(finished, a)
    shutil.copytree(finished, b)
    assert rep.main([str(a), str(b / "results.json"), "--quiet", "--no-plots"]) == 0
    assert (a / "report.md").is_file() and (a / "report.csv").is_file()
    assert not list(tmp_path.glob("report.*")) and not list(b.glob("report.*"))
    assert rep.main([str(b / "results.json"), str(a), "--quiet", "--no-plots"]) == 0
    assert (b / "report.md").is_file()  # a results.json given first: its folder


# ------------------------------------------------------------------ 4. repeated seeds
def snapshot(folder: Path) -> list[tuple[str, int, bytes]]:
    """Every file below ``folder`` with its modification time and content."""
    return sorted(
        (str(p), p.stat().st_mtime_ns, p.read_bytes()) for p in folder.rglob("*") if p.is_file()
    )


def test_the_seed_cannot_change_on_resume(tmp_path, finished, cli):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    (run / "results.json").unlink()  # stopped before its final write: a finished run is refused
    before = snapshot(run)
    code, _, err = cli("train", [f"resume={run}", "seed=9"])
    assert code == 2
    assert_one_line_error(err, "seed=9", "identity", "seed 3")
    assert snapshot(run) == before
    code, _, err = cli("train", [f"resume={run}", "seed=3"])  # the same seed is no change
    assert code == 0, err
    assert json.loads((run / "results.json").read_text())["seed"] == 3


def test_each_command_reads_its_checkpoint_once(tmp_path, finished, cli, monkeypatch):
    # resume=: the preparer, the pre-flight and the run share one read (load_checkpoint's memo);
    # checkpoint=: the preparer, the pre-flight and the evaluation likewise.
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    (run / "results.json").unlink()  # stopped before its final write: a finished run is refused
    checkpoint = (run / CHECKPOINT_NAME).resolve()
    reads = []
    load = torch.load

    def counting_load(f, *args, **kwargs):
        if isinstance(f, (str, Path)) and Path(f).resolve() == checkpoint:
            reads.append(f)
        return load(f, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting_load)
    monkeypatch.setattr(checkpoint_module, "_last_read", None)  # nothing read before the command
    code, _, err = cli("train", [f"resume={run}"])
    assert code == 0, err
    assert len(reads) == 1
    reads.clear()
    monkeypatch.setattr(checkpoint_module, "_last_read", None)
    evaluated = ["eval.episodes=5", "eval.plots=false", f"hydra.run.dir={tmp_path / 'e'}"]
    code, _, err = cli("evaluate", [f"checkpoint={run}", *evaluated])
    assert code == 0, err
    assert len(reads) == 1


def test_the_report_counts_each_run_once_and_says_what_it_dropped(tmp_path, finished, capsys):
    copies = [tmp_path / name for name in ("A", "B", "C")]
    for copy in copies:
        shutil.copytree(finished, copy)
    # B as a resumed copy writes it: its config.yaml names the checkpoint it resumed from.
    config = (copies[1] / "config.yaml").read_text()
    (copies[1] / "config.yaml").write_text(config.replace("resume: null", f"resume: {finished}"))
    report = rep.load_report([str(c) for c in copies])
    (row,) = [r for g in report.groups for r in g.rows if r.kind == "agent"]
    assert row.seeds == 1
    assert {s.path.name for s in report.skipped} == {"B", "C"}
    assert all(f"a duplicate of {copies[0]}" in s.reason for s in report.skipped)
    assert any("fewer than 3 seeds means little" in n for n in report.groups[0].notes)
    assert rep.main([str(c) for c in copies] + ["--quiet", "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert f"skipped {copies[2]}: a duplicate of {copies[0]}" in out
    assert "1 runs in 1 env config(s), 2 skipped" in out
    md = (copies[0] / "report.md").read_text()
    assert "fewer than 3 seeds means little" in md and "a duplicate of" in md


@pytest.mark.parametrize(
    ("returns", "why"),
    [(["-1.0", -2.0], '"-1.0"'), ([math.nan, -2.0], "NaN"), ([-1.0, math.inf], "Infinity")],
)
def test_a_results_json_with_a_bad_return_is_skipped_with_its_reason(
    tmp_path, finished, capsys, returns, why
):
    good, bad = tmp_path / "good", tmp_path / "bad"
    shutil.copytree(finished, good)
    shutil.copytree(finished, bad)
    results = json.loads((bad / "results.json").read_text())
    results["seed"] = 4  # another run, so that it is not dropped as a duplicate
    results["policies"]["qlearning"]["returns"][:2] = returns
    (bad / "results.json").write_text(json.dumps(results))
    assert rep.main([str(good), str(bad), "--quiet", "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert f"skipped {bad}: unusable results.json: 'qlearning' has a return of {why}" in out


# ------------------------------------------------------------------ 2. a refused resume
DQN_TINY = ["env=gridworld", "algo=dqn", "algo.hidden=[16]", "algo.learning_starts=0", *TINY]


@pytest.fixture(scope="module")
def finished_dqn(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("finished_dqn") / "run"
    train_in_process(DQN_TINY, out)
    return out


@pytest.mark.parametrize("preflight", [True, False], ids=["preflight", "in-the-run"])
def test_a_refused_resume_leaves_a_finished_run_untouched(
    tmp_path, finished_dqn, cli, monkeypatch, preflight
):
    run = tmp_path / "fin"
    shutil.copytree(finished_dqn, run)
    if not preflight:  # the run's own checks, should a refusal ever get past the pre-flight
        monkeypatch.setitem(cli_module._VALIDATORS, "config", lambda cfg: None)
    before = snapshot(run)
    code, _, err = cli("train", [f"resume={run}", "algo.hidden=[64,64]"])
    assert code == 2
    assert_one_line_error(err, "does not fit algo=dqn")
    after = snapshot(run)
    if not preflight:  # Hydra's own records of the attempt, made before the run starts
        after = [f for f in after if "/.hydra/resume/" not in f[0] and "train.log" not in f[0]]
    assert after == before
    assert not (run / "failed.json").exists()


# ------------------------------------------------------------------ 3. a reused run folder
def test_a_new_run_refuses_a_folder_holding_another_run(tmp_path, finished, cli):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    before = snapshot(run)
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 2
    assert_one_line_error(err, f"hydra.run.dir={run} holds another run", f"resume={run}", "fresh")
    assert snapshot(run) == before  # not even Hydra's .hydra/ was rewritten

    # A folder the command line cannot name in advance (an interpolated hydra.run.dir): the run
    # itself refuses it, before it writes anything.
    with pytest.raises(ConfigError, match="holds another run"):
        train_in_process(["env=gridworld", "algo=qlearning", *TINY], run)
    assert snapshot(run) == before


LOCK_NAME = ".rl4eng.lock"  # rl4eng.run.folder.LOCK_NAME


def test_two_processes_never_write_one_run_folder(tmp_path, finished, cli):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    (run / "results.json").unlink()  # stopped before its final write: a finished run is refused
    before = snapshot(run)
    # Another process writing into the folder holds its lock (flock: a second open file of the
    # same lock conflicts as a second process would, so this is the same event, without timing).
    with open(run / LOCK_NAME, "ab") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        code, _, err = cli("train", [f"resume={run}", "algo.total_frames=1024"])
        assert code == 2
        assert_one_line_error(err, f"{run} is in use", "another process")
        # The run's own lock, should the command line not name the folder in advance.
        with pytest.raises(ConfigError, match="is in use"):
            train_cli.run(compose_cfg([f"resume={run}"]))
    empty = tmp_path / "empty"
    empty.mkdir()
    with open(empty / LOCK_NAME, "ab") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        code, _, err = cli(
            "train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={empty}"]
        )
        assert code == 2
        assert_one_line_error(err, f"{empty} is in use")
    assert snapshot(run) == before
    assert [p.name for p in empty.iterdir()] == [LOCK_NAME]
    # Once the other process is done, the resume goes ahead.
    code, _, err = cli("train", [f"resume={run}", "algo.total_frames=1024"])
    assert code == 0, err


# ------------------------------------------------------- 8. input that slipped through or failed late
def test_the_readmes_setpoint_steps_work_and_a_fractional_step_is_refused():
    cfg = compose_cfg(["env=tank", "algo=ppo", "env.setpoint_steps=[[50,6.0]]"])
    train_cli.validate(cfg)
    env = build_env(cfg.env, batch_size=1)
    assert float(env.setpoint_schedule[49]) == 5.0 and float(env.setpoint_schedule[50]) == 6.0


BAD_INPUT = [
    (
        "train",
        ["env=tank", "env.setpoint_steps=[[50.5,6.0]]"],
        ["env.setpoint_steps", "whole step"],
    ),
    ("train", ["env=tank", "env.setpoint_steps=[[50,x]]"], ["env.setpoint_steps"]),
    ("train", ["env=../env/tank"], ["env=../env/tank", "not a choice", "tank"]),
    ("train", ["env=battery/../tank"], ["not a choice"]),
    ("train", ["env=tank,../env/tank", "-m"], ["../env/tank", "not a choice"]),
    ("train", ["algo=../algo/dqn"], ["algo=../algo/dqn", "not a choice"]),
    ("train", ["logger=/etc/csv"], ["logger=/etc/csv", "not a choice"]),
    ("train", ["+nope=1"], ["+nope=1", "never reads"]),
    ("train", ["~env"], ["~env", "env=NAME"]),
    ("train", ["seed=-1"], ["seed=-1", ">= 0"]),
    ("train", ["tune_seed=-5"], ["tune_seed=-5"]),
    ("train", ["eval.seed=-1"], ["eval.seed=-1"]),
    ("train", ["algo=dqn", "algo.hidden=[0]"], ["algo.hidden=[0]", "> 0"]),
    ("train", ["algo=ppo", "algo.hidden=[64,-1]"], ["algo.hidden=[64, -1]"]),
    ("train", ["algo=dqn", "algo.loss_function=foo"], ["algo.loss_function='foo'", "l2"]),
    ("train", ["algo=dqn", "algo.target_update=foo"], ["algo.target_update='foo'", "soft"]),
    ("train", ["algo=ppo", "algo.clip_epsilon=-1"], ["algo.clip_epsilon=-1.0", "> 0"]),
    ("train", ["algo=ppo", "algo.entropy_coeff=-1"], ["algo.entropy_coeff=-1.0"]),
    ("evaluate", ["device=cuda"], ["device=cuda", "no CUDA device", "device=cpu"]),
    ("evaluate", ["device=gpu"], ["device='gpu'", "cpu or cuda"]),
    ("evaluate", ["~env"], ["~env", "env=NAME"]),
    ("evaluate", ["env=../env/tank"], ["not a choice"]),
    ("evaluate", ["eval.seed=-1"], ["eval.seed=-1", ">= 0"]),
    ("evaluate", ["tune_seed=-1"], ["tune_seed=-1"]),
    ("evaluate", ["env=tank", "env.setpoint_steps=[[50.5,6.0]]"], ["env.setpoint_steps"]),
]


@pytest.mark.parametrize(
    ("command", "args", "named"), BAD_INPUT, ids=[f"{c} {' '.join(a)}" for c, a, _ in BAD_INPUT]
)
def test_bad_input_is_one_line_before_any_work(tmp_path, cli, command, args, named):
    if command == "evaluate" and args == ["device=cuda"] and torch.cuda.is_available():
        pytest.skip("a CUDA device is visible here")
    out = tmp_path / "out"
    folder = "hydra.sweep.dir" if "-m" in args else "hydra.run.dir"
    budget = [*TINY] if command == "train" else ["eval.episodes=5", "eval.plots=false"]
    code, _, err = cli(command, [*args, *budget, f"{folder}={out}"])
    assert code == 2, err
    assert_one_line_error(err, *named)
    assert not out.exists()  # before any work: not even a run folder


def hand_edit(run: Path, edit) -> None:
    payload = torch.load(run / CHECKPOINT_NAME, weights_only=True)
    edit(payload)
    torch.save(payload, run / CHECKPOINT_NAME)


# edit -> (the edit, whether resume= refuses it too: a resumed run never reads env_config).
HAND_EDITS = {
    "no env_config": (lambda p: p.pop("env_config"), False),
    "no train": (lambda p: p.pop("train"), True),
    "frames a string": (lambda p: p["train"].__setitem__("frames", "many"), True),
    "alpha a string": (lambda p: p["config"]["algo"].__setitem__("alpha", "abc"), True),
    "seed a list": (lambda p: p["config"].__setitem__("seed", [1, 2]), True),
    "a missing weight": (lambda p: p["agent"].clear(), True),
}


@pytest.mark.parametrize("edit", list(HAND_EDITS))
def test_a_hand_edited_checkpoint_is_one_line(tmp_path, finished, cli, edit):
    run = tmp_path / "edited"
    shutil.copytree(finished, run)
    change, resume_refuses = HAND_EDITS[edit]
    hand_edit(run, change)
    out = tmp_path / "e"
    code, _, err = cli("evaluate", [f"checkpoint={run}", "eval.episodes=5", f"hydra.run.dir={out}"])
    assert code == 2, err
    assert_one_line_error(err, str(run / CHECKPOINT_NAME))
    assert not out.exists()
    if resume_refuses:
        before = snapshot(run)
        code, _, err = cli("train", [f"resume={run}"])
        assert code == 2, err
        assert_one_line_error(err, str(run / CHECKPOINT_NAME))
        assert snapshot(run) == before


def test_a_continuous_action_of_the_wrong_shape_is_named_before_the_rollout():
    from tensordict.nn import TensorDictModule

    from rl4eng.plants import make_env

    class Flat(torch.nn.Module):
        def forward(self, observation):
            return torch.ones(observation.shape[:-1])  # (B,), where the tank takes (B, 1)

    env = make_env("tank", batch_size=1)
    policy = TensorDictModule(Flat(), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"policy 'flat'.*shape \(5,\).*shape \(5, 1\)") as info:
        ev_cli.evaluate({"flat": policy}, env, episodes=5)
    assert "\n" not in str(info.value)


class _FullDisk:
    """A file on a full disk: every write fails with ENOSPC, as the kernel reports it."""

    def __init__(self, f) -> None:
        self._f = f

    def write(self, data) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._f.close()


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs Linux /proc")
def test_a_full_disk_is_one_line_naming_the_file(tmp_path, cli, monkeypatch):
    from rl4eng import io as rl4eng_io

    fdopen = os.fdopen

    def full_for_checkpoints(fd, *args, **kwargs):
        f = fdopen(fd, *args, **kwargs)
        return _FullDisk(f) if ".checkpoint.pt." in os.readlink(f"/proc/self/fd/{fd}") else f

    proxy = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os) if not k.startswith("__")})
    proxy.fdopen = full_for_checkpoints
    monkeypatch.setattr(rl4eng_io, "os", proxy)
    run = tmp_path / "run"
    code, _, err = cli("train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"])
    assert code == 1
    assert_one_line_error(err, "No space left on device", str(run / CHECKPOINT_NAME))
    assert "inline_container" not in err
    assert not (run / "results.json").exists()
    assert not list(run.glob(".checkpoint.pt.*"))  # the temporary file is removed


# ------------------------------------------------------- 9. a signal swallowed during the imports
SWALLOWING_IMPORT = """
import os, signal
from rl4eng._startup import exit_quietly_on_interrupt

exit_quietly_on_interrupt()  # what `python -m rl4eng.train` does before its imports


class Finalizer:
    def __del__(self):  # the garbage collector runs such code at any point of an import
        os.write(1, b"ready\\n")
        signal.pause()


Finalizer()
print("the imports went on", flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_the_imports_cannot_be_swallowed(tmp_path, sig):
    """The flaky ``[15]`` case of test_faults: the run went on after the signal and exited 0.

    The signal lands while Python runs a finalizer, where a ``SystemExit`` is "ignored"; the
    child says when it is there (a line on stdout), and only then is it signalled: no timing.
    """
    proc = subprocess.Popen(
        [sys.executable, "-c", SWALLOWING_IMPORT],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline() == "ready\n"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + sig, (out, err)
    assert err.strip() == f"rl4eng: interrupted by {signal.Signals(sig).name}", err
    assert "went on" not in out


# ------------------------------------------------------------- 1. a killed worker, a Ctrl-C'd sweep
SWEEP = [
    "-m",
    "rl4eng.train",
    "-m",
    "hydra/launcher=joblib",
    "env=gridworld",
    "algo=qlearning",
    "algo.total_frames=2048",
    "checkpoint_interval=512",
    "algo.eval_interval=0",
    "eval.episodes=5",
    "periodic_eval_episodes=2",
    "progress=false",
    "eval.plots=false",
]


def run_sweep(args: list[str], cwd: Path, *, fault: bool) -> subprocess.CompletedProcess:
    env = dict(os.environ, RL_WARNINGS="False", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parent), env.get("PYTHONPATH", "")])
    env.pop("RL4ENG_TEST_FAULT", None)
    if fault:
        env["RL4ENG_TEST_FAULT"] = str(os.getpid())  # this process: never signalled
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


@pytest.mark.slow
def test_a_killed_worker_fails_its_job_only_and_the_sweep_resumes(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    sweep = tmp_path / "sw"
    fault = [
        "+hydra.callbacks.fault._target_=sweep_faults.KillAfterFirstCheckpoint",
        "+hydra.callbacks.fault.job=1",
    ]
    args = [*SWEEP, "hydra.launcher.n_jobs=2", "seed=0,1,2", *fault, f"hydra.sweep.dir={sweep}"]
    proc = run_sweep(args, tmp_path, fault=True)
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "TerminatedWorkerError" not in proc.stderr and "Traceback" not in proc.stderr
    assert (
        "rl4eng: error: 1 job(s) of the sweep failed (1_gridworld_qlearning_seed1)" in proc.stderr
    )
    jobs = {p.name: p for p in sweep.iterdir() if p.is_dir()}
    killed = jobs.pop("1_gridworld_qlearning_seed1")
    assert sorted(jobs) == ["0_gridworld_qlearning_seed0", "2_gridworld_qlearning_seed2"]
    assert all((p / "results.json").is_file() for p in jobs.values())  # the others finished
    record = json.loads((killed / "failed.json").read_text())
    assert record["error"] == "WorkerKilled: the job's worker process was killed by SIGKILL"
    assert not (killed / "results.json").exists()
    assert torch.load(killed / CHECKPOINT_NAME, weights_only=True)["train"]["frames"] == 512
    finished = {name: snapshot(p) for name, p in jobs.items()}

    resumed = run_sweep(["-m", "rl4eng.train", "-m", f"resume={sweep}"], tmp_path, fault=False)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"{killed}/checkpoint.pt from frame 512 of 2,048" in resumed.stdout
    assert resumed.stdout.count("finished before: skipped") == 2
    results = json.loads((killed / "results.json").read_text())
    assert results["resumed_from_frame"] == 512 and results["train"]["frames"] == 2048
    assert not (killed / "failed.json").exists()
    header, *rows = (killed / "logs/scalars/time/fps.csv").read_text().splitlines()
    assert header == CSV_HEADER
    assert [int(r.split(",")[0]) for r in rows] == list(range(64, 2049, 64))  # each step once
    for name, p in jobs.items():  # skipped: not one byte changed
        assert [f for f in snapshot(p) if "/.hydra/" not in f[0] and "train.log" not in f[0]] == [
            f for f in finished[name] if "/.hydra/" not in f[0] and "train.log" not in f[0]
        ]


@pytest.mark.slow
def test_ctrl_c_to_a_parallel_sweep_checkpoints_its_jobs_and_prints_the_resume_command(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    sweep = tmp_path / "sw"
    fault = [
        "+hydra.callbacks.fault._target_=sweep_faults.InterruptAfterFirstCheckpoint",
        "+hydra.callbacks.fault.job=0",
    ]
    args = [*SWEEP, "hydra.launcher.n_jobs=1", "seed=0,1", *fault, f"hydra.sweep.dir={sweep}"]
    proc = run_sweep(args, tmp_path, fault=True)
    assert proc.returncode == 130, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr
    stopped = re.search(
        r"a job interrupted by SIGINT at frame ([\d,]+): checkpoint saved", proc.stderr
    )
    assert stopped, proc.stderr
    frame = int(stopped.group(1).replace(",", ""))
    job = sweep / "0_gridworld_qlearning_seed0"
    # The checkpoint is at the frame it stopped at, past the periodic one (512).
    assert torch.load(job / CHECKPOINT_NAME, weights_only=True)["train"]["frames"] == frame > 512
    assert lines[-1].endswith(f"resume with: python -m rl4eng.train -m resume={sweep}")
    assert sum("resume" in line for line in lines) == 1  # one command, the sweep's
    assert not (sweep / "1_gridworld_qlearning_seed1").exists()  # queued: never started

    resumed = run_sweep(["-m", "rl4eng.train", "-m", f"resume={sweep}"], tmp_path, fault=False)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"from frame {frame:,} of 2,048" in resumed.stdout
    for seed in (0, 1):
        results = json.loads(
            (sweep / f"{seed}_gridworld_qlearning_seed{seed}/results.json").read_text()
        )
        assert results["seed"] == seed and results["train"]["frames"] == 2048


def test_resume_and_multirun_say_what_they_take(tmp_path, finished, cli):
    code, _, err = cli("train", ["-m", f"resume={finished}"])
    assert code == 2
    assert_one_line_error(err, "holds no multirun.yaml", "without -m")
    sweep = tmp_path / "sw"
    sweep.mkdir()
    (sweep / "multirun.yaml").write_text("hydra:\n  overrides:\n    task: []\n    hydra: []\n")
    code, _, err = cli("train", [f"resume={sweep}"])
    assert code == 2
    assert_one_line_error(err, "is a sweep", f"-m resume={sweep}")
    code, _, err = cli("train", ["-m", f"resume={sweep}", "seed=4"])
    assert code == 2
    assert_one_line_error(err, "its own overrides", "seed=4")
    code, _, err = cli("train", ["-m", "seed=0,1", f"hydra.sweep.dir={sweep}"])
    assert code == 2
    assert_one_line_error(err, "holds another sweep", f"-m resume={sweep}", "fresh")
