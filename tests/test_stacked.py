"""Seeds trained together: stacked parameters (rl4eng.agents.stack) and the stacked loop."""

from __future__ import annotations

import copy
import json

import pytest
import torch
from helpers import run_results
from torch import nn

from rl4eng.agents.stack import (
    Stacked,
    clip_grad_norm_per_copy,
    split_optimizer_state,
    stack_optimizer_states,
)
from rl4eng.run import shared

pytestmark = pytest.mark.usefixtures("one_thread")


def copies(n: int = 3) -> list[nn.Module]:
    torch.manual_seed(0)
    return [nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2)) for _ in range(n)]


def test_a_stack_computes_each_copy_on_its_own_slice_with_its_own_gradient():
    nets = copies()
    stack = Stacked(nets)
    x = torch.randn(3, 5, 3)
    out = stack(x)
    torch.testing.assert_close(out, torch.stack([net(x[i]) for i, net in enumerate(nets)]))
    # copy i's loss term reaches copy i's slice only, as its gradient alone
    (out[1].square().sum()).backward()
    alone = copy.deepcopy(nets[1])
    alone(x[1]).square().sum().backward()
    grad = stack.stacked("0.weight").grad
    torch.testing.assert_close(grad[1], alone[0].weight.grad)
    assert grad[0].abs().max() == 0 and grad[2].abs().max() == 0


def test_copy_into_writes_each_copys_values_back():
    nets = copies()
    stack = Stacked(nets)
    with torch.no_grad():
        stack.stacked("2.bias").add_(torch.arange(3.0)[:, None])
    before = nets[2][2].bias.clone()
    stack.copy_into(nets)
    torch.testing.assert_close(nets[2][2].bias, before + 2.0)
    assert nets[0][0].weight.data_ptr() != stack.stacked("0.weight").data_ptr()


def test_gradient_clipping_is_per_copy():
    nets = copies()
    stack = Stacked(nets)
    x = torch.randn(3, 5, 3) * torch.tensor([1.0, 100.0, 0.01])[:, None, None]
    stack(x).square().sum().backward()
    singles = copy.deepcopy(nets)
    for i, net in enumerate(singles):
        net(x[i]).square().sum().backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 0.5)
    clip_grad_norm_per_copy([stack], 0.5)
    for i, net in enumerate(singles):
        for name, p in net.named_parameters():
            torch.testing.assert_close(stack.stacked(name).grad[i], p.grad)


def test_a_stacked_adam_step_is_each_copys_step_and_its_state_splits_and_stacks():
    nets = copies(2)
    stack = Stacked(nets)
    names = [n for n, _ in nets[0].named_parameters()]
    opt = torch.optim.Adam([stack.stacked(n) for n in names], lr=0.1)
    singles = copy.deepcopy(nets)
    opts = [torch.optim.Adam(net.parameters(), lr=0.1) for net in singles]
    x = torch.randn(2, 4, 3)
    for _ in range(3):
        opt.zero_grad()
        stack(x).sum().backward()
        opt.step()
        for i, (net, o) in enumerate(zip(singles, opts, strict=True)):
            o.zero_grad()
            net(x[i]).sum().backward()
            o.step()
    for i, net in enumerate(singles):
        for name, p in net.named_parameters():
            torch.testing.assert_close(stack.stacked(name)[i], p, rtol=1e-5, atol=1e-6)
    parts = [split_optimizer_state(opt.state_dict(), i) for i in range(2)]
    for part, o in zip(parts, opts, strict=True):
        for slot, entry in o.state_dict()["state"].items():
            torch.testing.assert_close(part["state"][slot]["exp_avg"], entry["exp_avg"])
    again = stack_optimizer_states(parts)
    for slot, entry in opt.state_dict()["state"].items():
        assert torch.equal(again["state"][slot]["exp_avg_sq"], entry["exp_avg_sq"])
    parts[1]["state"][0]["step"] = parts[1]["state"][0]["step"] + 1
    with pytest.raises(ValueError, match="differ"):
        stack_optimizer_states(parts)


def _tank_agents(seeds, args=None):
    from hydra import compose, initialize_config_dir

    from rl4eng.agents import build_agent
    from rl4eng.config import conf_dir, register_configs
    from rl4eng.run import checked_env_config
    from rl4eng.seeding import seed_everything

    register_configs()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "config",
            # the entropy of a Gaussian is analytic (a squashed one's is sampled)
            overrides=args
            or [
                *TANK,
                "algo.max_grad_norm=0.5",
                "algo.entropy_coeff=0.01",
                "algo.action_distribution=normal",
            ],
        )
    env_cfg = checked_env_config(cfg)
    agents, envs = [], []
    for seed in seeds:
        one = cfg.copy()
        one.seed = seed
        seed_everything(seed)
        agent, env = build_agent(one, env_cfg)
        agents.append(agent)
        envs.append(env)
    return agents, envs


def test_a_ppo_stack_update_is_each_seeds_own_update():
    """Given each seed's batch, one stacked update moves each seed's networks (weights, Adam
    moments, clipped gradients, advantages normalised per seed) as its own update does."""
    from rl4eng.agents.ppo import PPOAgent

    agents, envs = _tank_agents([0, 1])
    batches = _batches(agents, envs)
    stack = PPOAgent.stack(agents, envs[0])
    metrics = stack.update(torch.stack(batches).clone(), 1024)
    for agent, batch in zip(agents, batches, strict=True):
        alone = agent.update(batch.clone(), 1024)
        assert alone["loss_critic"] == pytest.approx(
            metrics["loss_critic"][agents.index(agent)], rel=1e-4
        )
    singles = [copy.deepcopy(a) for a in agents]
    stack.unstack(agents)  # the stack's values into the agents
    for updated, alone in zip(agents, singles, strict=True):
        for (name, p), (_, q) in zip(
            updated.actor_net.named_parameters(), alone.actor_net.named_parameters(), strict=True
        ):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=name)


def _batches(agents, envs):
    from torchrl.collectors import Collector

    batches = []
    for agent, env in zip(agents, envs, strict=True):
        collector = Collector(
            env,
            agent.collection_policy,
            frames_per_batch=agent.cfg.frames_per_batch,
            total_frames=-1,
            auto_register_policy_transforms=False,
        )
        batches.append(next(iter(collector)))
        collector.shutdown()
    return batches


def test_a_dqn_stack_update_is_each_seeds_own_update_and_its_buffers_split():
    """Drawing the same positions, one stacked DQN update moves each seed's online and target
    networks as its own update does; each seed's replay buffer splits out of the stack."""
    from rl4eng.agents.dqn import DQNAgent

    agents, envs = _tank_agents([0, 1], [*DQN, "algo.max_grad_norm=1.0"])
    batches = _batches(agents, envs)
    for agent, batch in zip(agents, batches, strict=True):
        agent.remember(batch)
    stack = DQNAgent.stack(agents, envs[0])
    for i, agent in enumerate(agents):
        own, split = agent.replay_buffer.state_dict(), stack.buffer_state(i)
        written = own["_storage"]["_len"]  # the rows past it are the storage's unset memory
        assert written > 0 and split["_storage"]["_len"] == written
        assert torch.equal(
            own["_storage"]["_storage"]["observation"][:written],
            split["_storage"]["_storage"]["observation"][:written],
        )
    torch.manual_seed(7)
    metrics = stack.update(torch.stack(batches).clone(), 2048)
    alone = []
    for agent, batch in zip(agents, batches, strict=True):
        torch.manual_seed(7)
        alone.append(agent.update(batch.clone(), 2048))
        alone[-1]["target"] = [
            t.clone() for t in agent.loss.target_value_network_params.values(True, True)
        ]
    singles = [copy.deepcopy(a.network) for a in agents]
    stack.unstack(agents)
    for i, (agent, single) in enumerate(zip(agents, singles, strict=True)):
        assert alone[i]["loss_td"] == pytest.approx(metrics["loss_td"][i], rel=1e-4)
        for (name, p), (_, q) in zip(
            agent.network.named_parameters(), single.named_parameters(), strict=True
        ):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5, msg=name)
        targets = list(agent.loss.target_value_network_params.values(True, True))
        for t, u in zip(targets, alone[i]["target"], strict=True):
            torch.testing.assert_close(t, u, rtol=1e-4, atol=1e-5)


def test_a_qlearning_stack_update_is_each_seeds_own_update_exactly():
    from rl4eng.agents.qlearning import QLearningAgent

    args = [*(a for a in TANK if a != "algo=ppo"), "algo=qlearning", "env.action_mode=discrete"]
    agents, envs = _tank_agents([0, 1], args)
    batches = _batches(agents, envs)
    stack = QLearningAgent.stack(agents, envs[0])
    metrics = stack.update(torch.stack(batches).clone(), 1024)
    for i, (agent, batch) in enumerate(zip(agents, batches, strict=True)):
        alone = agent.update(batch.clone(), 1024)
        assert torch.equal(stack.table.values[i], agent.table.values)
        assert alone["td_error"] == pytest.approx(metrics["td_error"][i], rel=1e-6)
    assert not torch.equal(agents[0].table.values, agents[1].table.values)


#: a tank PPO run of seconds (4 batches of 1024 frames).
TANK = [
    "env=tank",
    "algo=ppo",
    "algo.total_frames=4096",
    "algo.num_envs=8",
    "algo.steps_per_batch=128",
    "algo.eval_interval=1024",
    "eval.episodes=20",
    "periodic_eval_episodes=5",
    "eval.plots=false",
    "progress=false",
]


#: the same with DQN (learning from the second batch on).
DQN = [
    *(a for a in TANK if a != "algo=ppo"),
    "algo=dqn",
    "algo.learning_starts=1024",
    "algo.buffer_size=4096",
    "algo.batch_size=64",
    "algo.updates_per_batch=2",
]


@pytest.mark.slow
def test_a_stacked_seeds_run_is_the_same_twice_and_each_seed_is_a_run(
    tmp_path, in_process_cli, fresh_cache
):
    runs = []
    for name in ("a", "b"):
        code, out, err = in_process_cli(
            "train", [*TANK, "seeds=[3,4]", f"hydra.run.dir={tmp_path / name}"]
        )
        assert code == 0, err
        assert "trained together" in out
        runs.append(tmp_path / name)
    for seed in (3, 4):
        assert run_results(runs[0] / f"seed{seed}") == run_results(runs[1] / f"seed{seed}")
        data = run_results(runs[0] / f"seed{seed}")
        assert data["seed"] == seed and data["history"][-1]["frames"] == 4096
        train = json.loads((runs[0] / f"seed{seed}" / "results.json").read_text())["train"]
        assert train["trained_with"] == [3, 4]  # its wall time is the stack's
    # the two seeds learned apart (their own initialisation, plants, minibatches)
    assert run_results(runs[0] / "seed3")["policies"] != run_results(runs[0] / "seed4")["policies"]
    # each seed's checkpoint is a run's: evaluate reads it
    judged = tmp_path / "judged"
    args = [f"checkpoint={runs[0] / 'seed4'}", "eval.episodes=20", "eval.plots=false"]
    code, _, err = in_process_cli("evaluate", [*args, f"hydra.run.dir={judged}"])
    assert code == 0, err
    ours = json.loads((judged / "results.json").read_text())["policies"]["ppo"]["returns"]
    assert ours == run_results(runs[0] / "seed4")["policies"]["ppo"]["returns"]


class _StopAfter:
    """A stand-in for the signal handler: asks to stop at the end of the ``n``-th batch."""

    def __init__(self, n: int) -> None:
        self.reads, self.n, self.signal_name = 0, n, "SIGINT"

    def __call__(self, *args, **kwargs):
        return self

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @property
    def requested(self) -> bool:
        self.reads += 1
        return self.reads >= self.n


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "dqn", "dqn_keep_best"])
def test_an_interrupted_stack_resumes_to_the_uninterrupted_results(
    tmp_path, in_process_cli, fresh_cache, monkeypatch, algo
):
    import rl4eng.run.stacked as stacked

    args = {"ppo": TANK, "dqn": DQN, "dqn_keep_best": [*DQN, "algo.keep_best=true"]}[algo]
    whole = tmp_path / "whole"
    code, _, err = in_process_cli("train", [*args, "seeds=[0,1]", f"hydra.run.dir={whole}"])
    assert code == 0, err
    shared.clear()
    run = tmp_path / "run"
    with monkeypatch.context() as patch:
        patch.setattr(stacked, "StopOnSignal", lambda on_request: _StopAfter(2))
        code, _, err = in_process_cli("train", [*args, "seeds=[0,1]", f"hydra.run.dir={run}"])
    assert code == 130, err
    assert f"resume={run}" in err
    assert not list(run.glob("seed*/results.json"))
    shared.clear()
    code, out, err = in_process_cli("train", [f"resume={run}"])
    assert code == 0, err
    assert "trained together" in out
    for seed in (0, 1):
        resumed = run_results(run / f"seed{seed}")
        assert resumed.pop("resumed_from_frame") == 2048
        assert resumed == run_results(whole / f"seed{seed}")


def test_only_models_that_batch_under_vmap_train_their_seeds_together():
    import rl4eng.plants  # noqa: F401  (the plants register their own models)
    from rl4eng.agents.dqn import DQNAgent, DQNConfig
    from rl4eng.agents.ppo import PPOAgent, PPOConfig
    from rl4eng.agents.qlearning import QLearningAgent, QLearningConfig

    assert DQNAgent.stacks(DQNConfig()) and DQNAgent.stacks(DQNConfig(model="dueling"))
    assert PPOAgent.stacks(PPOConfig()) and QLearningAgent.stacks(QLearningConfig())
    # a plant's own networks as measured: the varying tank's feedforward actor stacks (plain
    # tensor operations), the market's afterstate networks do not (8x slower stacked)
    assert PPOAgent.stacks(PPOConfig(model="feedforward"))
    assert not DQNAgent.stacks(DQNConfig(model="afterstate"))
    assert not DQNAgent.stacks(DQNConfig(model="afterstate_plan"))


# --------------------------------------------------------------------- the best policy kept
def test_keep_best_keeps_the_weights_of_the_best_validation_point_and_loads_them_at_the_end():
    from types import SimpleNamespace

    from rl4eng.run.loop import KeepBest, TrainState

    agent = nn.Linear(2, 1)
    loop = SimpleNamespace(agent=agent, state=TrainState())
    hook, weights = KeepBest(), {}
    for frames, ret in [(0, -5.0), (100, -1.0), (200, -3.0), (300, -1.0), (400, -2.0)]:
        with torch.no_grad():
            agent.weight.fill_(float(frames))
        loop.state.frames = frames
        loop.state.history.append({"frames": frames, "eval_return": ret})
        weights[frames] = agent.weight.clone()
        hook.after_batch(loop, {})
        if frames == 200:  # a checkpoint's copy of the hook's state, restored into a new one
            saved = copy.deepcopy(hook.state_dict())
    hook.end(loop)
    # the later of two equal returns, its weights back in the agent, its point marked
    assert torch.equal(agent.weight, weights[300])
    assert [h["frames"] for h in loop.state.history if h.get("kept")] == [300]
    # what the results, the log line and a sweep's objective read as the policy judged
    from rl4eng.run.run import _kept_point

    assert _kept_point(loop.state.history)["frames"] == 300
    assert _kept_point([{"frames": 0}, {"frames": 8}]) is None
    again = KeepBest()
    again.load_state_dict(saved)
    assert again.best["frames"] == 100 and again.seen == 3
    assert torch.equal(again.best["agent"]["weight"], weights[100])


@pytest.mark.slow
def test_a_run_keeping_its_best_policy_is_judged_on_it_and_its_checkpoint_holds_it(
    tmp_path, in_process_cli, fresh_cache
):
    """``algo.keep_best=true``: the final evaluation is of the policy of the best periodic
    evaluation (on the validation starts), the results say which, and ``evaluate checkpoint=``
    judges the same policy; seeds trained together keep each its own."""
    run = tmp_path / "run"
    args = [*DQN, "algo.total_frames=8192", "algo.keep_best=true"]
    code, out, err = in_process_cli("train", [*args, "seeds=[0,1]", f"hydra.run.dir={run}"])
    assert code == 0, err
    for seed in (0, 1):
        results = json.loads((run / f"seed{seed}" / "results.json").read_text())
        history = results["history"]
        best = max(h["eval_return"] for h in history)
        kept = [h for h in history if h.get("kept")]
        assert len(kept) == 1 and kept[0]["eval_return"] == best
        assert results["train"]["policy_from_frame"] == kept[0]["frames"]
        judged = tmp_path / f"judged{seed}"
        code, _, err = in_process_cli(
            "evaluate",
            [
                f"checkpoint={run / f'seed{seed}'}",
                "eval.episodes=20",
                "eval.plots=false",
                f"hydra.run.dir={judged}",
            ],
        )
        assert code == 0, err
        again = json.loads((judged / "results.json").read_text())["policies"]["dqn"]["returns"]
        assert again == results["policies"]["dqn"]["returns"]
    # the same seed trained alone keeps the same point of its own curve
    alone = tmp_path / "alone"
    code, _, err = in_process_cli(
        "train", [*args, "seed=0", "stack_seeds=false", f"hydra.run.dir={alone}"]
    )
    assert code == 0, err
    assert "kept" in json.dumps(run_results(alone)["history"])
