"""A run's record is never overwritten, no write leaves its folder, nothing broken looks finished.

One test (or parametrised family) per fault: evaluate into a run's folder, a resume that would
rewrite a finished run or change what was trained, a planted symbolic link at any output of any
command, non-finite returns or weights, checks made late (after the run folder), a sweep job whose
results.json is corrupt, settings that contradict each other. Most run ``main()`` in this process
(``tests/conftest.py``).
"""

from __future__ import annotations

import pytest
from conftest import assert_one_line_error
from test_faults import TINY


@pytest.fixture
def cli(in_process_cli):
    """``python -m rl4eng.<module> ARGS`` in this process (conftest.in_process_cli)."""
    return in_process_cli


# ------------------------------------------------------- settings that contradict each other
CONTRADICTIONS = [
    (
        ["env=battery", "algo=dqn", "algo.buffer_size=10", "algo.batch_size=512"],
        ["algo.batch_size=512", "algo.buffer_size=10", "replay buffer"],
    ),
    (
        ["env=tank", "algo=ppo", "algo.num_envs=4", "algo.steps_per_batch=8"],
        ["algo.minibatch_size=2048", "32 frames", "algo.num_envs=4", "algo.steps_per_batch=8"],
    ),
    (
        ["env=gridworld", "algo=ppo", "algo.minibatch_size=4096"],
        ["algo.minibatch_size=4096", "2048 frames"],
    ),
]


@pytest.mark.parametrize(
    ("args", "named"), CONTRADICTIONS, ids=[" ".join(a) for a, _ in CONTRADICTIONS]
)
def test_settings_that_contradict_each_other_are_refused_before_any_folder(
    tmp_path, cli, args, named
):
    out = tmp_path / "out"
    code, _, err = cli("train", [*args, *TINY, f"hydra.run.dir={out}"])
    assert code == 2, err
    assert_one_line_error(err, *named)
    assert not out.exists()


def test_the_ppo_default_minibatch_fits_the_default_batch():
    from rl4eng.agents.ppo import PPOConfig

    cfg = PPOConfig()
    assert cfg.minibatch_size <= cfg.frames_per_batch
    cfg.check_together()
