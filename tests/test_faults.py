"""Reliability: interrupted runs resume exactly, bad input gets a clear answer, nothing is lost.

* Interruption: a real ``python -m rl4eng.train`` subprocess gets SIGINT, SIGTERM or SIGKILL at a
  random frame (drawn from a seeded RNG once its CSV log shows training under way); ``resume=``
  then finishes it, and the results, the final weights, the training episode returns and the
  CSV metrics equal those of the same run never stopped (qlearning, ppo and dqn on the battery,
  whose short budgets leave the agents far from converged, so any difference would show).
* Bad input: one ``rl4eng: error: ...`` line, a non-zero status, no traceback, no results.json,
  for each case of the issue. These run ``main()`` in this process (a subprocess per case would
  spend seconds importing torch each time); the refused crafted pickle and the resumes run as
  real subprocesses, where nothing else may reach stderr.
* Numerical faults: NaN gradients injected through ``torch.nn.utils.clip_grad_norm_`` (which
  also shows ``algo.max_grad_norm`` is applied) stop training with the frame and the quantity,
  and the last good checkpoint is kept.
* Untrusted files: a pickle whose unpickling would create a file is refused, and the file never
  appears.
* Under load: 20 runs on the joblib launcher with 2 workers each write their own folder.
"""

from __future__ import annotations

import json
import math
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import assert_one_line_error
from helpers import run_cli, subprocess_env
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from rl4eng import report as rep
from rl4eng import train as train_cli
from rl4eng.cli import CONF_DIR, ConfigError
from rl4eng.config import conf_dir, register_configs
from rl4eng.run import run as run_module
from rl4eng.run.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from rl4eng.run.logs import CSV_HEADER
from rl4eng.run.loop import NonFiniteError, _check_finite

QUIET = ["progress=false", "eval.plots=false"]
SMALL_EVAL = ["eval.episodes=10", "periodic_eval_episodes=3"]
TINY = [
    "algo.total_frames=512",
    "algo.eval_interval=0",
    "eval.episodes=5",
    "periodic_eval_episodes=2",
    *QUIET,
]

# The three exact-resume cases: (signal, overrides). Budgets of about a second of training,
# frames per batch dividing the checkpoint interval.
EXACT = {
    "qlearning": (
        signal.SIGINT,
        [
            "algo=qlearning",
            "algo.total_frames=49152",  # 16 batches of 128 plants x 24 hours
            "algo.num_envs=128",
            "algo.eval_interval=12288",
            "checkpoint_interval=12288",
        ],
    ),
    "ppo": (
        signal.SIGTERM,
        [
            "algo=ppo",
            "algo.total_frames=15360",  # 10 batches of 64 plants x 24 hours
            "algo.num_envs=64",
            "algo.epochs=4",
            "algo.minibatch_size=512",
            "algo.max_grad_norm=1.0",
            "algo.eval_interval=4608",
            "checkpoint_interval=3072",
        ],
    ),
    "dqn": (
        signal.SIGKILL,
        [
            "algo=dqn",
            "algo.total_frames=12288",  # 48 batches of 64 plants x 4 hours
            "algo.num_envs=64",
            "algo.steps_per_batch=4",
            "algo.learning_starts=1024",
            "algo.batch_size=128",
            "algo.buffer_size=8192",
            "algo.updates_per_batch=2",
            "algo.hidden=[32,32]",
            "algo.target_update=hard",  # its step counter is state too
            "algo.target_update_interval=7",
            "algo.max_grad_norm=10.0",
            "algo.keep_best=true",  # the best policy so far is loop state too
            "algo.eval_interval=3072",
            "checkpoint_interval=4096",
        ],
    ),
}

#: the env choices an unknown one is answered with: every conf/env/*.yaml, sorted.
ENV_CHOICES = ", ".join(sorted(p.stem for p in (conf_dir() / "env").glob("*.yaml")))


# ---------------------------------------------------------------------------------------- helpers
def compose_cfg(overrides: list[str], config_name: str = "config"):
    register_configs()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose(config_name=config_name, overrides=overrides)
    finally:
        GlobalHydra.instance().clear()


def train_in_process(overrides: list[str], out: Path) -> dict:
    """One run with :func:`rl4eng.train.run` (the reference of an interrupted run)."""
    cfg = compose_cfg(overrides)
    return train_cli.run(cfg, out)


def csv_rows(run: Path) -> dict[str, list[tuple[int, str]]]:
    """The CSV metric log of a run: file (relative) -> [(step, value), ...] in file order."""
    root = run / "logs" / "scalars"
    rows = {}
    for path in sorted(root.rglob("*.csv")):
        lines = path.read_text().splitlines()
        assert lines[0] == CSV_HEADER, path  # one header row, then step,value rows
        rows[str(path.relative_to(root))] = [
            (int(step), value) for step, value in (line.split(",") for line in lines[1:])
        ]
    return rows


def last_logged_frame(run: Path) -> int:
    path = run / "logs" / "scalars" / "time" / "fps.csv"
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return -1
    complete = [line for line in lines if re.fullmatch(r"\d+,[-+.\deE]+", line)]
    return int(complete[-1].split(",")[0]) if complete else -1


def interrupt_at(
    args: list[str], run: Path, cwd: Path, sig: int, frame: int, timeout: float = 120
) -> tuple[subprocess.Popen, str, str]:
    """Start a training subprocess and send ``sig`` once its log shows ``frame`` frames."""
    # Output to files, not pipes: a pipe nobody reads while polling could fill and block it.
    out_path, err_path = cwd / f"{run.name}.stdout", cwd / f"{run.name}.stderr"
    with out_path.open("w") as out, err_path.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rl4eng.train", *args, f"hydra.run.dir={run}"],
            cwd=cwd,
            env=subprocess_env(),
            stdout=out,
            stderr=err,
        )
        deadline = time.monotonic() + timeout
        try:
            while last_logged_frame(run) < frame:
                if proc.poll() is not None:
                    pytest.fail(
                        f"the run ended (status {proc.returncode}) before frame {frame}: "
                        f"{err_path.read_text()[-2000:]}"
                    )
                if time.monotonic() > deadline:
                    pytest.fail(f"no frame {frame} in the log after {timeout} s")
                time.sleep(0.01)
            proc.send_signal(sig)
            proc.wait(timeout=timeout)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return proc, out_path.read_text(), err_path.read_text()


def assert_same_run(reference: Path, resumed: Path) -> None:
    """Same results, final weights, training episode returns and CSV metrics (but the clock)."""
    ref = json.loads((reference / "results.json").read_text())
    res = json.loads((resumed / "results.json").read_text())
    assert res.pop("resumed_from_frame") > 0
    for results in (ref, res):
        del results["train"]["wall_s"], results["train"]["fps"]
        del results["provenance"]  # its time and command line are the run's own
    for name, entry in ref["policies"].items():
        assert res["policies"][name]["returns"] == entry["returns"], name
        assert res["policies"][name] == entry, name
    assert res == ref
    a = torch.load(reference / CHECKPOINT_NAME, weights_only=True)
    b = torch.load(resumed / CHECKPOINT_NAME, weights_only=True)
    assert a["agent"].keys() == b["agent"].keys()
    for key, tensor in a["agent"].items():
        assert torch.equal(tensor, b["agent"][key]), key
    assert a["train"]["episode_returns"] == b["train"]["episode_returns"]
    assert a["train"]["frames"] == b["train"]["frames"]
    ref_rows, res_rows = csv_rows(reference), csv_rows(resumed)
    assert ref_rows.keys() == res_rows.keys()
    for name, rows in ref_rows.items():
        steps = [s for s, _ in res_rows[name]]
        assert steps == sorted(set(steps)), f"{name}: repeated or unordered steps"
        assert steps == [s for s, _ in rows], f"{name}: missing or extra steps"
        if name != "time/fps.csv":
            assert res_rows[name] == rows, name


# ------------------------------------------------------------------ 1. interruption and resume
def catches(pid: int, sig: int) -> bool:
    """Whether process ``pid`` has a handler for ``sig`` (Linux: SigCgt in /proc/PID/status)."""
    status = Path(f"/proc/{pid}/status").read_text()
    mask = int(re.search(r"^SigCgt:\s*([0-9a-f]+)$", status, re.MULTILINE).group(1), 16)
    return bool(mask >> (sig - 1) & 1)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_the_command_imports_is_one_line(tmp_path, sig):
    """Ctrl-C or SIGTERM while torch and TorchRL load: one line, 130/143, no run folder."""
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rl4eng.train", "env=gridworld", f"hydra.run.dir={run}"],
        cwd=tmp_path,
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Python catches SIGINT from the start, SIGTERM only once the command's handler is in:
        # it is installed before the imports, which then take seconds.
        deadline = time.monotonic() + 30
        while not catches(proc.pid, signal.SIGTERM):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.005)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + sig
    assert err.strip() == f"rl4eng: interrupted by {signal.Signals(sig).name}", err
    assert not run.exists()


@pytest.mark.slow
@pytest.mark.parametrize("algo", list(EXACT))
def test_interrupted_run_resumes_to_the_results_of_an_uninterrupted_run(tmp_path, algo):
    sig, algo_args = EXACT[algo]
    args = ["env=battery", *algo_args, *SMALL_EVAL, *QUIET]
    cfg = compose_cfg(args)
    total, per_batch = cfg.algo.total_frames, cfg.algo.num_envs * cfg.algo.steps_per_batch
    interval = cfg.checkpoint_interval
    rng = random.Random(f"test_faults-{algo}")
    batches = total // per_batch
    if sig == signal.SIGKILL:
        # A few batches past the first periodic checkpoint: the kill leaves rows in the log that
        # the resumed run must drop.
        frame = interval + per_batch * rng.randrange(2, 7)
    else:  # between 20% and 45% of the budget
        frame = per_batch * rng.randrange(batches // 5, batches * 9 // 20 + 1)

    reference = tmp_path / "reference"
    train_in_process(args, reference)

    run = tmp_path / "run"
    proc, out, err = interrupt_at(args, run, tmp_path, sig, frame)
    assert not (run / "results.json").exists()
    saved = load_checkpoint(run)["train"]["frames"]
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
        assert saved % interval == 0 and 0 < saved < total
        logged = csv_rows(run)
        assert max(s for s, _ in logged["time/fps.csv"]) > saved  # rows past the checkpoint
    else:
        assert proc.returncode == 128 + sig  # 130 for SIGINT, 143 for SIGTERM
        assert "Traceback" not in err
        name = signal.Signals(sig).name
        stopped = re.search(rf"interrupted by {name} at frame ([\d,]+) of ([\d,]+)", err)
        assert stopped, err
        at = int(stopped.group(1).replace(",", ""))
        assert frame <= at < total and at % per_batch == 0
        assert at == saved  # the checkpoint is at the frame it stopped at
        assert f"resume with: python -m rl4eng.train resume={run}" in err
        assert len(err.strip().splitlines()) == 2, err

    resumed = run_cli(["-m", "rl4eng.train", f"resume={run}"], tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"from frame {saved:,} of {total:,}" in resumed.stdout
    assert "(no overrides)" in resumed.stdout
    assert not (run / "failed.json").exists()
    assert_same_run(reference, run)


@pytest.mark.slow
def test_the_plan_networks_terminal_td_resumes_exactly(tmp_path):
    # its pairs' replay buffer and each plant's steps waiting for their pair are state too
    args = [
        "env=battery_market",
        "env.price_info=day_ahead",
        "algo=dqn",
        "env_algo=battery_market_dqn_plan",
        "algo.total_frames=4096",  # 64 batches of 16 plants x 4 hours
        "algo.num_envs=16",
        "algo.learning_starts=512",
        "algo.batch_size=64",
        "algo.buffer_size=4096",
        "algo.updates_per_batch=2",
        "algo.hidden=[16,16]",
        "algo.eval_interval=2048",
        "checkpoint_interval=1024",
        *SMALL_EVAL,
        *QUIET,
    ]
    reference = tmp_path / "reference"
    train_in_process(args, reference)
    run = tmp_path / "run"
    proc, _, err = interrupt_at(args, run, tmp_path, signal.SIGTERM, 2560)
    assert proc.returncode == 128 + signal.SIGTERM, err
    saved = load_checkpoint(run)
    assert 2560 <= saved["train"]["frames"] < 4096
    assert len(saved["extra"]["pair_buffer"]) and "recent" in saved["extra"]
    resumed = run_cli(["-m", "rl4eng.train", f"resume={run}"], tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert_same_run(reference, run)


def tensorboard_scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """What TensorBoard shows of a run: tag -> [(step, value), ...] after its purges."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.slow
def test_a_resumed_tensorboard_log_shows_each_step_once(tmp_path, monkeypatch, in_process_cli):
    """The stopped attempt's TensorBoard events after its checkpoint are hidden on resume.

    The stopped attempt is made exactly: a whole run whose first checkpoint is kept and put back
    at the end, so its event file goes on past that checkpoint (as after a SIGKILL), then resumed.
    """
    pytest.importorskip("tensorboard")
    args = ["env=battery", *EXACT["dqn"][1], *SMALL_EVAL, *QUIET, "logger=tensorboard"]
    reference = tmp_path / "reference"
    train_in_process(args, reference)

    first: list[bytes] = []
    save = run_module.save_checkpoint

    def keep_first(path, payload):
        save(path, payload)
        if not first:
            first.append(Path(path).read_bytes())

    monkeypatch.setattr(run_module, "save_checkpoint", keep_first)
    run = tmp_path / "run"
    train_in_process(args, run)
    monkeypatch.setattr(run_module, "save_checkpoint", save)
    (run / CHECKPOINT_NAME).write_bytes(first[0])
    (run / "results.json").unlink()  # as after a SIGKILL: the attempt never finished
    saved = load_checkpoint(run)["train"]["frames"]
    ends = [steps[-1][0] for steps in tensorboard_scalars(run).values()]
    assert saved < min(ends)  # the "stopped" attempt logged past its checkpoint

    code, _, err = in_process_cli("train", [f"resume={run}"])
    assert code == 0, err
    ref, res = tensorboard_scalars(reference), tensorboard_scalars(run)
    assert res.keys() == ref.keys()
    for tag, points in ref.items():
        steps = [s for s, _ in res[tag]]
        assert steps == [s for s, _ in points], f"{tag}: repeated, missing or extra steps"
        if tag != "time/fps":
            assert res[tag] == points, tag


@pytest.mark.slow
def test_resume_applies_command_line_overrides_on_top_and_lists_them(tmp_path, in_process_cli):
    run = tmp_path / "run"
    code, out, err = in_process_cli(
        "train", ["env=gridworld", "algo=qlearning", *TINY, f"hydra.run.dir={run}"]
    )
    assert code == 0, err
    (run / "results.json").unlink()  # stopped before its final write: a finished run is refused
    code, out, err = in_process_cli(
        "train", [f"resume={run}", "algo.total_frames=1024", "eval.episodes=7"]
    )
    assert code == 0, err
    assert "overrides on top: algo.total_frames=1024 eval.episodes=7" in out
    results = json.loads((run / "results.json").read_text())
    assert results["train"]["frames"] == 1024 and results["eval"]["episodes"] == 7
    assert results["periodic_eval"]["episodes"] == 2  # the saved config's, not the default
    steps = [s for s, _ in csv_rows(run)["time/fps.csv"]]
    assert steps == list(range(64, 1025, 64))  # the log goes on, once per batch
    assert (run / ".hydra" / "resume" / "overrides.yaml").is_file()  # the original stays


def test_checkpoint_round_trips_through_weights_only_load(tmp_path, tiny_run):
    payload = torch.load(tiny_run / CHECKPOINT_NAME, weights_only=True)
    loop = payload["loop"]
    assert {"collector", "carrier", "plant", "global_rng", "replay_buffer"} <= set(loop)
    assert loop["collector"]["frames"] == payload["train"]["frames"]
    assert set(loop["plant"]) == {"step_count", "position", "rng"}
    assert not list(tiny_run.glob(".*.tmp"))  # writes are atomic: no temporary file left


# ------------------------------------------------------------------------------- 2. bad input
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A finished grid world Q-learning run (its checkpoint has the full loop state)."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    train_in_process(["env=gridworld", "algo=qlearning", *TINY], out)
    return out


@pytest.fixture
def bad_files(tmp_path, tiny_run) -> dict[str, Path]:
    good = (tiny_run / CHECKPOINT_NAME).read_bytes()
    files = {
        "truncated": tmp_path / "truncated.pt",
        "random": tmp_path / "random.pt",
        "empty": tmp_path / "empty.pt",
        "not-a-file": tmp_path / "afile",
    }
    files["truncated"].write_bytes(good[: len(good) // 2])
    files["random"].write_bytes(random.Random(7).randbytes(4096))
    files["empty"].write_bytes(b"")
    files["not-a-file"].write_text("a file, not a folder\n")
    return files


TRAIN_BAD_INPUT = [
    (["env=nope"], ["env/nope", ENV_CHOICES]),
    (["algo=nope"], ["algo/nope", "dqn, ppo, qlearning"]),
    (["logger=nope"], ["logger/nope"]),
    (["hydra/launcher=nope"], ["hydra/launcher/nope", "basic", "joblib"]),
    (["hydra/sweeper=nope"], ["hydra/sweeper/nope"]),
    (["foo=1"], ["'foo' is not a key"]),
    (["algo.nope=1"], ["'nope' is not a key"]),
    (["algo.total_frames=abc"], ["algo.total_frames"]),
    (["algo=dqn", "algo.lr=-0.001"], ["algo.lr=-0.001", "> 0"]),
    (["algo.total_frames=0"], ["algo.total_frames=0", "> 0"]),
    (["algo.total_frames=-100"], ["algo.total_frames=-100"]),
    (["algo=dqn", "algo.batch_size=0"], ["algo.batch_size=0"]),
    (["algo.gamma=1.5"], ["algo.gamma=1.5", "[0, 1]"]),
    (["algo.gamma=-0.1"], ["algo.gamma=-0.1"]),
    (["algo=ppo", "algo.max_grad_norm=-1"], ["algo.max_grad_norm"]),
    (["env=battery", "env.capacity=-1"], ["env.capacity=-1.0"]),
    (["env=tank", "env.setpoint=20"], ["env.setpoint=20.0", "out of range"]),
    (["env=gridworld", "env.size=1"], ["env.size=1"]),
    (["env=tank", "algo=dqn", "env.action_mode=continuous"], ["needs discrete actions"]),
    (["env=tank", "algo=qlearning", "env.action_mode=continuous"], ["needs discrete actions"]),
    (
        ["env=gridworld", "algo=ppo", "algo.obs_scale=[1,2,3]"],
        ["algo.obs_scale has 3 entries", "env=gridworld observes 16", "give 16"],
    ),
    (["env=tank", "algo=dqn", "algo.obs_scale=[1,2]"], ["algo.obs_scale has 2", "observes 3"]),
    (["resume={tmp}/nowhere"], ["nowhere", "does not exist"]),
    (["resume={truncated}"], ["truncated.pt", "corrupt"]),
    (["resume={random}"], ["random.pt", "corrupt"]),
    (["resume={empty}"], ["empty.pt", "corrupt"]),
    (["resume={run}", "env=battery"], ["env=gridworld algo=qlearning", "env=battery"]),
    (["resume={run}", "algo=dqn"], ["env=gridworld algo=qlearning", "algo=dqn"]),
    (["resume={run}", "algo.alpha=-1"], ["algo.alpha=-1.0"]),
    (["resume={run}", "-m"], ["holds no multirun.yaml", "without -m"]),
    (["hydra.run.dir={afile}/run"], ["hydra.run.dir", "is a file, not a folder"]),
    (["-m", "seed=0,1", "hydra.sweep.dir={afile}/sweep"], ["hydra.sweep.dir", "not a folder"]),
]


@pytest.mark.parametrize(
    ("args", "named"),
    TRAIN_BAD_INPUT,
    ids=[" ".join(a).replace("{", "").replace("}", "") for a, _ in TRAIN_BAD_INPUT],
)
def test_bad_train_input_is_a_one_line_error(
    tmp_path, in_process_cli, tiny_run, bad_files, args, named
):
    values = {
        "tmp": tmp_path,
        "run": tiny_run,
        "afile": bad_files["not-a-file"],
        **{k: v for k, v in bad_files.items() if k != "not-a-file"},
    }
    args = [a.format(**values) for a in args]
    given = {a.split("=", 1)[0] for a in args}
    args += [a for a in TINY if a.split("=", 1)[0] not in given]  # tiny, should it ever run
    out = tmp_path / "out"
    if not any(a.startswith("hydra.") for a in args) and "-m" not in args:
        args.append(f"hydra.run.dir={out}")
    before = sorted(tiny_run.rglob("*"))
    code, _, err = in_process_cli("train", args)
    assert code == 2
    assert_one_line_error(err, *named)
    assert not (out / "results.json").exists()
    assert sorted(tiny_run.rglob("*")) == before  # a refused resume touches nothing


def test_unwritable_run_folder_is_a_one_line_error(in_process_cli, tmp_path):
    # As root, permission bits do not stop a mkdir: /proc refuses new folders to everyone.
    if not Path("/proc").is_dir():
        pytest.skip("no /proc")
    code, _, err = in_process_cli("train", [*TINY, "hydra.run.dir=/proc/rl4eng-run"])
    assert code == 2
    assert_one_line_error(err, "hydra.run.dir=/proc/rl4eng-run", "cannot be created")


def test_bad_evaluate_and_report_input_is_a_one_line_error(tmp_path, in_process_cli, capsys):
    out = tmp_path / "out"
    missing = tmp_path / "nowhere" / CHECKPOINT_NAME
    code, _, err = in_process_cli("evaluate", [f"checkpoint={missing}", f"hydra.run.dir={out}"])
    assert code == 2
    assert_one_line_error(err, str(missing), "does not exist")
    assert not out.exists()  # refused before Hydra made the run folder
    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert rep.main([str(tmp_path / "empty"), "--quiet", "--no-plots"]) == 2
    assert_one_line_error(capsys.readouterr().err, "no runs")


@pytest.mark.slow
def test_a_config_error_in_one_multirun_job_is_recorded_and_the_sweep_goes_on(
    tmp_path, in_process_cli
):
    # algo=dqn with an explicit env.action_mode=continuous is a config error, but only in that
    # combination, which the pre-flight (every value of each sweep with the others at their
    # first value) does not try: the job itself meets it, and jobs after it still run.
    sweep = tmp_path / "sweep"
    args = [
        "-m",
        "env=tank",
        "algo=ppo,dqn,ppo",
        "env.action_mode=discrete,continuous",
        "algo.total_frames=64",
        "algo.num_envs=16",
        "algo.steps_per_batch=4",
        "algo.eval_interval=0",
        "env.max_steps=20",
        "eval.episodes=3",
        "periodic_eval_episodes=1",
        *QUIET,
        f"hydra.sweep.dir={sweep}",
    ]
    code, _, err = in_process_cli("train", args)
    # The sweep runs every job, then ends with one line naming the failed one and status 1.
    assert code == 1, err
    assert (
        err.strip()
        .splitlines()[-1]
        .startswith("rl4eng: error: 1 job(s) of the sweep failed (3_tank_dqn_seed0)")
    )
    folders = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(folders) == 6
    failed = [p for p in folders if (p / "failed.json").exists()]
    assert [p.name for p in failed] == ["3_tank_dqn_seed0"]
    record = json.loads((failed[0] / "failed.json").read_text())
    assert record["error"].startswith("ConfigError: algo=dqn needs discrete actions")
    assert not (failed[0] / "results.json").exists()
    assert all((p / "results.json").exists() for p in folders if p not in failed)


# ------------------------------------------------------------------------- 3. numerical faults
#: a grid world PPO run of 128-frame batches with gradient clipping: what nan_gradients_after breaks.
NAN_PPO = [
    "env=gridworld",
    "algo=ppo",
    "algo.num_envs=64",
    "algo.steps_per_batch=2",
    "algo.epochs=1",
    "algo.minibatch_size=128",
    "algo.max_grad_norm=1.0",
    *TINY,
]


def nan_gradients_after(monkeypatch, calls: int) -> list[float]:
    """Make ``clip_grad_norm_`` turn every gradient into NaN from its ``calls``-th call on."""
    original = torch.nn.utils.clip_grad_norm_
    seen: list[float] = []

    def clip(parameters, max_norm, *args, **kwargs):
        parameters = list(parameters)
        seen.append(float(max_norm))
        if len(seen) >= calls:
            for p in parameters:
                if p.grad is not None:
                    p.grad.fill_(math.nan)
        return original(parameters, max_norm, *args, **kwargs)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip)
    return seen


@pytest.mark.parametrize("algo", ["dqn", "ppo"])
def test_nan_gradient_stops_training_and_keeps_the_last_good_checkpoint(
    tmp_path, monkeypatch, algo
):
    extra = {
        "dqn": ["algo.learning_starts=0", "algo.batch_size=32", "algo.buffer_size=1024"],
        "ppo": ["algo.steps_per_batch=4", "algo.epochs=1", "algo.minibatch_size=256"],
    }[algo]
    args = [
        "env=gridworld",
        f"algo={algo}",
        "algo.total_frames=4096",
        "algo.num_envs=64",
        "algo.max_grad_norm=2.5",
        "algo.eval_interval=0",
        "checkpoint_interval=512",
        *extra,
        *TINY[2:],
    ]
    per_batch = 64 * (4 if algo == "ppo" else 1)
    seen = nan_gradients_after(monkeypatch, calls=1500 // per_batch)
    out = tmp_path / "run"
    with pytest.raises(NonFiniteError) as info:
        train_in_process(args, out)
    message = str(info.value)
    assert "\n" not in message
    stopped = re.search(r"the gradient of (\S+) became nan at frame (\d+)", message)
    assert stopped, message
    frame = int(stopped.group(2))
    assert set(seen) == {2.5}  # algo.max_grad_norm is what clips the gradients
    kept = load_checkpoint(out)
    assert f"the last good checkpoint (frame {kept['train']['frames']:,}) is kept" in message
    assert kept["train"]["frames"] == 1024 < frame  # never overwritten with the broken state
    assert all(bool(torch.isfinite(t).all()) for t in kept["agent"].values())
    assert not (out / "results.json").exists()


@pytest.mark.slow
def test_nan_from_the_command_line_is_one_line_and_recorded(tmp_path, monkeypatch, in_process_cli):
    nan_gradients_after(monkeypatch, calls=3)  # batches of 128 frames: at frame 384
    out = tmp_path / "run"
    code, _, err = in_process_cli(
        "train",
        [
            *NAN_PPO,
            f"hydra.run.dir={out}",
        ],
    )
    assert code == 1
    assert_one_line_error(err, "NonFiniteError: the gradient of", "at frame 384")
    assert "no checkpoint had been written yet" in err
    assert json.loads((out / "failed.json").read_text())["error_type"] == "NonFiniteError"
    assert not (out / "results.json").exists()


def test_a_nan_in_a_q_table_is_caught():
    from rl4eng.agents import make_agent
    from rl4eng.agents.qlearning import QLearningConfig
    from rl4eng.plants import make_env

    agent = make_agent("qlearning", make_env("gridworld", batch_size=2), QLearningConfig())
    _check_finite(agent, {"td_error": 0.5}, 64)
    agent.table.values[3, 1] = math.inf
    with pytest.raises(NonFiniteError, match=r"table\.values became non-finite .* at frame 64"):
        _check_finite(agent, {"td_error": 0.5}, 64)
    with pytest.raises(NonFiniteError, match="td_error became nan at frame 64"):
        _check_finite(agent, {"td_error": math.nan}, 64)


# --------------------------------------------------------------------------- 4. untrusted files
class _CreatesAFile:
    """Unpickling this would open (create) a file: what a malicious checkpoint could do."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def plant_pickle(folder: Path, target: Path) -> Path:
    folder.mkdir(parents=True)
    payload = {"agent": {}, "config": {"env": {"name": "gridworld"}}, "x": _CreatesAFile(target)}
    torch.save(payload, folder / CHECKPOINT_NAME)
    return folder / CHECKPOINT_NAME


@pytest.mark.slow
def test_a_crafted_pickle_is_refused_by_resume_and_never_runs(tmp_path):
    target = tmp_path / "created-by-the-pickle"
    plant_pickle(tmp_path / "evil", target)
    proc = run_cli(["-m", "rl4eng.train", f"resume={tmp_path / 'evil'}"], tmp_path)
    assert proc.returncode == 2
    assert_one_line_error(proc.stderr, "is refused: loading it would run code")
    assert not target.exists()


def test_a_crafted_pickle_is_refused_by_evaluate_and_never_runs(tmp_path, in_process_cli):
    target = tmp_path / "created-by-the-pickle"
    path = plant_pickle(tmp_path / "evil", target)
    code, _, err = in_process_cli(
        "evaluate", [f"checkpoint={path}", f"hydra.run.dir={tmp_path / 'out'}"]
    )
    assert code == 2
    assert_one_line_error(err, "is refused: loading it would run code")
    assert not target.exists()
    with pytest.raises(ConfigError):
        load_checkpoint(path)
    assert not target.exists()


def test_a_saved_config_is_data_never_evaluated(tmp_path, tiny_run):
    payload = torch.load(tiny_run / CHECKPOINT_NAME, weights_only=True)
    payload["config"]["tune_seed"] = "${oc.env:HOME}"
    save_checkpoint(tmp_path / CHECKPOINT_NAME, payload)
    with pytest.raises(ConfigError, match="interpolation"):
        load_checkpoint(tmp_path)


# ---------------------------------------------------------------------------------- 5. under load
@pytest.mark.slow
def test_parallel_sweep_of_20_runs_writes_20_separate_runs(tmp_path, capsys):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    sweep = tmp_path / "sweep"
    seeds = ",".join(str(s) for s in range(10))
    proc = run_cli(
        [
            "-m",
            "rl4eng.train",
            "-m",
            "hydra/launcher=joblib",
            "hydra.launcher.n_jobs=2",
            "env=gridworld",
            "env.max_steps=20",
            "algo=qlearning,dqn",
            f"seed={seeds}",
            "algo.total_frames=128",
            "algo.eval_interval=0",
            "eval.episodes=5",
            "periodic_eval_episodes=2",
            *QUIET,
            f"hydra.sweep.dir={sweep}",
        ],
        tmp_path,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    folders = sorted(p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(folders) == 20
    seen = set()
    for folder in folders:
        num, env, algo, seed = re.fullmatch(r"(\d+)_(\w+)_(\w+)_seed(\d+)", folder.name).groups()
        results = json.loads((folder / "results.json").read_text())
        assert (results["env"], results["algo"], results["seed"]) == (env, algo, int(seed))
        assert load_checkpoint(folder)["config"]["seed"] == int(seed)
        assert (folder / "config.yaml").is_file() and (folder / "logs").is_dir()
        assert not (folder / "failed.json").exists()
        seen.add((algo, int(seed)))
    assert len(seen) == 20  # every job its own folder, none written twice
    # Nothing outside the run folders but Hydra's record of the sweep.
    assert {p.name for p in sweep.iterdir() if p.is_file()} == {"multirun.yaml"}
    capsys.readouterr()
    assert rep.main([str(sweep), "--quiet", "--no-plots"]) == 0
    assert "\n20 runs in 1 env config(s), 0 skipped" in capsys.readouterr().out
