"""The market battery's own Q-networks for DQN: ``algo.model=afterstate`` and ``afterstate_plan``.

Both know the battery's physics (:mod:`rl4eng.plants.battery_market.afterstate`): the hour's
savings follow from the observation, and only the value of the state after the action is learnt.
``afterstate`` learns it with an MLP (:class:`~.afterstate.AfterstateQNet`); ``afterstate_plan``
plans it exactly over the prices the observation holds for the next hours and learns only the
terminal value at the plan's horizon (:class:`~.afterstate.PlanAfterstateQNet`), optionally by a
TD target of its own besides DQN's (:class:`TerminalValueTD`). The per-plant configs choose them:
``conf/env_algo/battery_market_dqn.yaml`` and ``battery_market_dqn_plan.yaml``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from rl4eng.errors import ConfigError
from rl4eng.models import AuxiliaryLoss, QNetworkModel, register_model
from rl4eng.plants.battery_market.afterstate import AfterstateQNet, PlanAfterstateQNet
from rl4eng.plants.battery_market.env import DAY_AHEAD_HOURS, PRICE_SCALE, BatteryMarketEnv
from rl4eng.plants.battery_market.forecast import FORECAST_HOURS

__all__ = ["AfterstateModel", "AfterstatePlanModel", "TerminalValueTD", "afterstate_q_network"]


def afterstate_q_network(
    env: BatteryMarketEnv,
    hidden: list[int],
    *,
    segments: int = 0,
    plan: bool = False,
    discount: float = 1.0,
    hours: int = 0,
    device=None,
) -> AfterstateQNet:
    """The afterstate network on ``env``'s observation (``reward=savings`` only: the hour's
    reward must follow from what the observation shows).

    ``plan``: :class:`PlanAfterstateQNet`, the exact DP over the prices the observation holds for
    the next hours (``day_ahead``: the published 24 h; ``past``: the ridge forecast of 23 h that
    ``mpc_forecast`` plans on, read from the observation with ``forecast_features=true``, else
    computed from it) plus a learnt terminal value over ``segments`` (0: 10) parts of the
    capacity, discounted by ``discount`` (DQN's gamma) per hour; ``hours``: plan over only the
    first ``hours`` of them (0: all).
    """
    if env.reward != "savings":
        raise ValueError(
            f"algo.model={'afterstate_plan' if plan else 'afterstate'} computes the hour's "
            f"savings from the observation, but env.reward={env.reward}: use env.reward=savings"
        )
    level = 1 + env.price_history + (DAY_AHEAD_HOURS if env.day_ahead else 0)
    physics = {
        "price_index": 0,
        "level_index": level,
        "charge_index": env.n_base_features,
        "price_scale": PRICE_SCALE,
        "capacity": env.capacity,
        "charge_rate": env.charge_rate,
        "efficiency": env.efficiency,
        "base_load": env.base_load,
        "export": env.export,
        "wear_cost": env.wear_cost,
        "device": device,
    }
    if not plan:
        return AfterstateQNet(env.n_observations, hidden, segments=segments, **physics)
    forecaster = None
    if env.day_ahead:
        ahead_index, ahead_hours = 1 + env.price_history, DAY_AHEAD_HOURS
    elif env.forecast_features:
        ahead_index, ahead_hours = env.n_base_features + 2, FORECAST_HOURS
    else:  # the same forecast, computed from the observation by the network
        ahead_index, ahead_hours, forecaster = 0, FORECAST_HOURS, env.train_forecaster()
    if hours > ahead_hours:
        raise ConfigError(
            f"algo.model_kwargs.hours={hours} is more than the {ahead_hours} hours ahead "
            f"the observation holds (env.price_info={env.price_info}): give at most "
            f"{ahead_hours}, or 0 for all"
        )
    return PlanAfterstateQNet(
        env.n_observations,
        hidden,
        ahead_index=ahead_index,
        ahead_hours=hours or ahead_hours,
        left_index=env.n_base_features + 1,
        episode_hours=env.hours,
        segments=segments or 10,
        discount=discount,
        forecaster=forecaster,
        **physics,
    )


def _check_env(model: QNetworkModel, env, algo: Any) -> None:
    from rl4eng.agents.base import IncompatibleEnv  # the agents import the plants

    if not isinstance(env, BatteryMarketEnv):
        raise IncompatibleEnv(
            f"algo.model={model.name} needs a plant with that network (battery_market has it); "
            f"env {env.name!r} does not: use algo.model=mlp"
        )
    if algo.obs_scale:
        raise IncompatibleEnv(
            f"algo.obs_scale and algo.model={model.name} cannot be combined: the afterstate "
            "network reads the observation in its physical units; drop algo.obs_scale"
        )


def _check_segments(segments: int) -> None:
    if segments < 0:
        raise ConfigError(
            f"algo.model_kwargs.segments={segments} is invalid: give 0 or a number of segments"
        )


@register_model
@dataclasses.dataclass
class AfterstateModel(QNetworkModel):
    """The hour's savings plus a learnt value of the afterstate (:class:`AfterstateQNet`)."""

    name: ClassVar[str] = "afterstate"
    scaled_observation: ClassVar[bool] = False  # reads the observation in its units
    #: 0: the value of the state after the action is an MLP of it; K > 0: it is piecewise linear
    #: in the charge over K segments (the MLP, on the observation without the charge, gives the
    #: constant and each segment's value).
    segments: int = 0

    def __post_init__(self) -> None:
        _check_segments(self.segments)

    def build(self, env, algo: Any, *, device) -> AfterstateQNet:
        _check_env(self, env, algo)
        return afterstate_q_network(env, list(algo.hidden), segments=self.segments, device=device)


@register_model
@dataclasses.dataclass
class AfterstatePlanModel(QNetworkModel):
    """An MPC whose terminal value DQN learns (:class:`PlanAfterstateQNet`).

    ``Q = the hour's savings + the exact DP over the prices ahead + a learnt terminal value``,
    discounted by ``algo.gamma`` per hour.
    """

    name: ClassVar[str] = "afterstate_plan"
    scaled_observation: ClassVar[bool] = False  # reads the observation in its units
    #: segments of the piecewise-linear terminal value over the capacity (0: 10).
    segments: int = 0
    #: plan over this many of the hours after this one (0: all the observation holds; 23 in
    #: ``day_ahead`` mode plans the same 24 h as the 24 h ``mpc``).
    hours: int = 0
    #: also learn the terminal value by its own TD target (:class:`TerminalValueTD`): for every
    #: charge, the network's value of the state where the plan's horizon ends.
    terminal_td: bool = False

    def __post_init__(self) -> None:
        _check_segments(self.segments)
        if self.hours < 0:
            raise ConfigError(
                f"algo.model_kwargs.hours={self.hours} is invalid: give 0 (all the hours the "
                "observation holds) or a positive number of hours"
            )

    def build(self, env, algo: Any, *, device) -> PlanAfterstateQNet:
        _check_env(self, env, algo)
        return afterstate_q_network(
            env,
            list(algo.hidden),
            segments=self.segments,
            plan=True,
            discount=algo.gamma,
            hours=self.hours,
            device=device,
        )

    def auxiliary_loss(self, network, algo: Any, *, device) -> TerminalValueTD | None:
        if not self.terminal_td:
            return None
        return TerminalValueTD(
            network,
            samples=algo.updates_per_batch * algo.batch_size,
            capacity=algo.buffer_size,
            device=device,
        )


class TerminalValueTD(AuxiliaryLoss):
    """The plan's terminal value learnt by its own TD target, at every charge.

    Pairs of an observation and the one where its plan's horizon ends (``horizon_gap`` steps
    later in the same episode) are kept from the collected batches in a replay buffer of their
    own; the loss is :meth:`PlanAfterstateQNet.terminal_td_loss` of the observation against the
    target network's :meth:`~PlanAfterstateQNet.state_values` of the later one.

    Args:
        network: the online plan network.
        samples: pairs drawn per update (DQN's ``updates_per_batch * batch_size``).
        capacity: pairs kept (DQN's ``buffer_size``).
        device: where the pairs live.
    """

    metric = "loss_terminal_td"

    def __init__(self, network: PlanAfterstateQNet, *, samples: int, capacity: int, device) -> None:
        self.network = network
        self.device = device
        #: the pairs (``observation``, ``later``).
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device), batch_size=samples
        )
        #: each env's last ``horizon_gap`` steps, waiting for the next batch's to pair with.
        self.recent: TensorDictBase | None = None

    def remember(self, batch: TensorDictBase) -> None:
        """Keep (observation, the one ``horizon_gap`` steps later in the same episode) pairs.

        ``batch`` is ``(envs, steps)``; the last ``horizon_gap`` steps of each env wait for the
        next batch, so pairs across batches are kept too.
        """
        gap = self.network.horizon_gap
        recent = batch.select("observation", ("collector", "traj_ids"))
        if self.recent is not None:
            recent = torch.cat([self.recent, recent], dim=-1)
        if recent.shape[-1] > gap:
            early, late = recent[..., :-gap], recent[..., gap:]
            same = early["collector", "traj_ids"] == late["collector", "traj_ids"]
            pairs = TensorDict(
                {"observation": early["observation"][same], "later": late["observation"][same]},
                batch_size=[int(same.sum())],
                device=self.device,
            )
            if pairs.numel():
                self.buffer.extend(pairs)
        self.recent = recent[..., -gap:].clone()

    def sample(self) -> TensorDictBase | None:
        return self.buffer.sample() if len(self.buffer) else None

    def loss(self, samples: TensorDictBase, value_loss: Any) -> torch.Tensor:
        """The terminal value's TD loss on ``samples``; the target from the target network."""
        with (
            torch.no_grad(),
            value_loss.target_value_network_params.to_module(
                value_loss.value_network, preserve_module_state=False
            ),
        ):
            target = self.network.state_values(samples["later"])
        return self.network.terminal_td_loss(samples["observation"], target)

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"pair_buffer": self.buffer.state_dict()}
        if self.recent is not None:
            state["recent"] = {"shape": list(self.recent.shape), **self.recent.to_dict()}
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if "pair_buffer" not in state:
            return
        self.buffer.load_state_dict(state["pair_buffer"])
        recent = state.get("recent")
        if recent is not None:
            recent = dict(recent)
            shape = recent.pop("shape")
            self.recent = TensorDict(recent, batch_size=shape, device=self.device)
