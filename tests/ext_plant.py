"""A plant defined outside the package, as a user would write one: a carriage on a rail.

A motor moves a carriage along ``n_slots`` positions; the job is to bring it to ``target`` and keep
it there. Actions: 0 back one slot, 1 stay, 2 forward one slot. Reward per step:
``-|x' - target| - move_cost * [moved]``. The optimum is exact backward induction over
(steps left, slot). ``tests/test_extending.py`` registers it with one call and runs every command
on it (importing this module registers it); ``RL4ENG_PLUGINS=ext_plant`` makes every command of a
new process import it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from torchrl.data import Categorical, Composite, Unbounded

from rl4eng.plants import EngineeringEnv, Metric, Plant, register_plant
from rl4eng.plants.env import check_positive
from rl4eng.plots import policy_style, save_figure, state_series, steps_alive
from rl4eng.policy import FixedPolicy
from rl4eng.random_policy import RandomPolicy

MOVES = (-1, 0, 1)


class CarriageEnv(EngineeringEnv):
    """A carriage on ``n_slots`` slots, driven to ``target`` (batched, seeded)."""

    name = "carriage"
    plant_state_keys = ("slot",)

    def __init__(
        self,
        *,
        n_slots: int = 11,
        target: int = 7,
        move_cost: float = 0.1,
        max_steps: int = 20,
        **kwargs,
    ) -> None:
        check_positive("n_slots", n_slots)
        check_positive("max_steps", max_steps)
        check_positive("move_cost", move_cost, allow_zero=True)
        if not 0 <= target < n_slots:
            raise ValueError(
                f"target={target!r} is out of range: it must lie in [0, {n_slots - 1}]"
            )
        self.n_slots, self.target, self.move_cost = int(n_slots), int(target), float(move_cost)
        self.max_steps = int(max_steps)
        params = {"n_slots": n_slots, "target": target, "move_cost": move_cost}
        super().__init__(params={**params, "max_steps": max_steps}, **kwargs)
        self.slot = torch.zeros(self.batch_size, dtype=torch.int64, device=self.device)

    def _make_specs(self) -> None:
        b = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*b, 2), device=self.device),
            state=Categorical(self.n_slots, shape=b, device=self.device),
            slot=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        self.action_spec = Categorical(len(MOVES), shape=b, device=self.device)
        self.reward_spec = Unbounded((*b, 1), device=self.device)

    def _init_state(self, mask):
        fresh = torch.randint(
            0, self.n_slots, self.batch_size, generator=self.rng, device=self.device
        )
        self.slot = fresh if mask is None else torch.where(mask, fresh, self.slot)

    def _advance(self, action):
        index = self._check_discrete_action(action.reshape(self.batch_size), len(MOVES))
        new = (self.slot + index - 1).clamp(0, self.n_slots - 1)
        moved = (new != self.slot).float()
        self.slot = new
        reward = -(new - self.target).abs().float() - self.move_cost * moved
        return reward, torch.zeros_like(reward, dtype=torch.bool)

    def _observe(self):
        x = self.slot.float()
        scale = float(self.n_slots - 1)
        return {
            "observation": torch.stack([x / scale, (x - self.target) / scale], dim=-1),
            "state": self.slot.clone(),
            "slot": self.slot.unsqueeze(-1).clone(),
            "step_count": self.step_count.unsqueeze(-1).clone(),
        }

    def episode_metrics(self, trajectory, alive):
        final = trajectory["next", "slot"][..., -1, 0]
        return {"final_error": (final - self.target).abs().double()}


class HoldStill(FixedPolicy):
    """Never move (the reference: score 0)."""

    def __init__(self) -> None:
        super().__init__(["step_count"])

    def act(self, tensordict):
        return torch.ones(tensordict.batch_size, dtype=torch.int64, device=tensordict.device)


class CarriageOptimal(FixedPolicy):
    """Backward induction over (steps left, slot): exact."""

    def __init__(self, env: CarriageEnv) -> None:
        super().__init__(["slot", "step_count"])
        slots = torch.arange(env.n_slots)
        nxt = (slots[:, None] + torch.tensor([-1, 0, 1])[None, :]).clamp(0, env.n_slots - 1)
        reward = -(nxt - env.target).abs().double() - env.move_cost * (nxt != slots[:, None])
        value = torch.zeros(env.max_steps + 1, env.n_slots, dtype=torch.float64)
        best = torch.zeros(env.max_steps + 1, env.n_slots, dtype=torch.int64)
        for left in range(1, env.max_steps + 1):
            q = reward + value[left - 1][nxt]
            value[left], best[left] = q.max(-1)
        self.value, self.best, self.max_steps = value, best, env.max_steps

    def act(self, tensordict):
        left = (self.max_steps - tensordict["step_count"][..., 0]).clamp(0, self.max_steps)
        return self.best[left.cpu(), tensordict["slot"][..., 0].cpu()].to(tensordict.device)

    def optimal_return(self, tensordict):
        left = (self.max_steps - tensordict["step_count"][..., 0]).clamp(0, self.max_steps)
        return self.value[left.cpu(), tensordict["slot"][..., 0].cpu()]


def plot_carriage(env, trajectories, alive, path: Path) -> Path:
    """The slot of every policy over one episode from the same start."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, traj in trajectories.items():
        n = steps_alive(alive, name, 0, traj.batch_size[1])
        slots = state_series(traj[0, :n], "slot")
        ax.step(np.arange(len(slots)), slots, where="post", label=name, **policy_style(name))
    ax.axhline(env.target, color="grey", linestyle=":", label="target")
    ax.set_xlabel("step")
    ax.set_ylabel("slot")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


@register_plant  # the one call that makes the carriage known to every command
class CarriagePlant(Plant):
    """The declaration: what the generic code needs to train on, judge and show the carriage."""

    name = "carriage"
    env_cls = CarriageEnv
    title = "carriage"
    reference = "hold_still"
    metrics = (Metric("final_error", "final error (slots)", "{:.2f}", report=True),)
    gym_id = "ext/Carriage-v0"

    def baselines(self, env, *, tune_seed, tuned_on=None):
        return {"hold_still": HoldStill(), "random": RandomPolicy(env, seed=0)}

    def optimum(self, env):
        return CarriageOptimal(env)

    def plot_trajectories(self, env, trajectories, alive, out_dir, *, policies):
        return [plot_carriage(env, trajectories, alive, out_dir / "trajectories.png")]

    def observation_bounds(self, env):
        return np.array([0.0, -1.0], np.float32), np.array([1.0, 1.0], np.float32)
