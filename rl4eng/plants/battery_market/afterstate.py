"""A Q-network that knows the battery's physics: the hour's reward plus a learnt afterstate value.

The charge moves deterministically (:func:`battery_dynamics`) and the prices do not depend on the
actions, so the value of an action is ``Q(s, a) = r(s, a) + W(s after a)``: the reward of the
hour, which the observation fixes (the price now and the charge), plus the value of the
*afterstate*, the observation with the charge after the action (the post-decision state of
approximate dynamic programming for storage). :class:`AfterstateQNet` computes ``r`` exactly and
learns only ``W``, one MLP applied to the three afterstates, whose two outputs are scaled by the
recent price level and spread (``W = m * A + s * B``: prices twice as high, values twice as
high); the network then has to learn how much a kWh left in the battery is worth given the
prices it sees, in units of the prices, not the price term itself.
DQN uses it with ``algo.afterstate=true`` (the plant builds it:
``BatteryMarketEnv.afterstate_q_network``); everything else is TorchRL's DQN.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MLP

from rl4eng.plants.battery.env import battery_dynamics

__all__ = ["AfterstateQNet"]


class AfterstateQNet(nn.Module):
    """``Q(observation, a) = r(a) + W(observation with the charge after a)`` for a = 0, 1, 2.

    Args:
        n_observations: length of the observation.
        hidden: hidden layer sizes of ``W``.
        price_index: where the relative price now sits, ``(price - m) / s``.
        level_index: where ``m / price_scale`` sits (``s / price_scale`` follows it).
        charge_index: where ``charge / capacity`` sits.
        price_scale: the unit of the level features ($/kWh).
        capacity, charge_rate, efficiency, base_load, export: the battery (kWh, kWh per hour).
        wear_cost: $ per kWh of throughput.
        segments: 0: ``W`` is the MLP on the afterstate. ``K > 0``: ``W`` is piecewise linear
            in the charge after the action, over ``K`` equal segments of the capacity: the MLP,
            on the observation without the charge, gives a constant and the value of a full
            segment for each (in units of ``m`` and ``s``: a marginal value of stored energy
            per segment), so one forward pass serves the three actions.
        device: where the network lives.
    """

    def __init__(
        self,
        n_observations: int,
        hidden: list[int],
        *,
        price_index: int,
        level_index: int,
        charge_index: int,
        price_scale: float,
        capacity: float,
        charge_rate: float,
        efficiency: float,
        base_load: float,
        export: bool,
        wear_cost: float,
        segments: int = 0,
        device=None,
    ) -> None:
        super().__init__()
        self.price_index, self.level_index = int(price_index), int(level_index)
        self.charge_index = int(charge_index)
        self.price_scale = float(price_scale)
        self.physics = {
            "capacity": float(capacity),
            "charge_rate": float(charge_rate),
            "efficiency": float(efficiency),
            "base_load": float(base_load),
            "export": bool(export),
        }
        self.wear_cost = float(wear_cost)
        if int(segments) != segments or segments < 0:
            raise ValueError(f"segments={segments!r} is invalid: give an integer >= 0")
        self.segments = int(segments)
        self.value = MLP(
            in_features=n_observations,
            out_features=2 * (self.segments + 1) if self.segments else 2,
            num_cells=list(hidden),
            activation_class=nn.ReLU,
            device=device,
        )

    def price(self, observation: torch.Tensor) -> torch.Tensor:
        """The price now ($/kWh) from the observation: ``m + s * relative``."""
        level = observation[..., self.level_index] * self.price_scale
        spread = observation[..., self.level_index + 1] * self.price_scale
        return level + spread * observation[..., self.price_index]

    def rewards(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The hour's savings against holding ($) and the charge after, per action: ``(..., 3)``."""
        capacity = self.physics["capacity"]
        charge = (observation[..., self.charge_index] * capacity).unsqueeze(-1)
        actions = torch.arange(3, device=observation.device)
        charge = charge.expand(*charge.shape[:-1], 3)
        after, grid = battery_dynamics(charge, actions.expand_as(charge), **self.physics)
        reward = -self.price(observation).unsqueeze(-1) * (grid - self.physics["base_load"])
        if self.wear_cost:
            reward = reward - self.wear_cost * (after - charge).abs()
        return reward, after / capacity

    def afterstate_value(self, observation: torch.Tensor, soc_after: torch.Tensor) -> torch.Tensor:
        """``W`` ($) of the three afterstates: ``m * A + s * B``, ``(..., 3)``.

        ``A`` and ``B`` are the MLP's two outputs on the observation with the charge after the
        action; the price level ``m`` and spread ``s`` ($/kWh) scale them, so a week of prices
        twice as high is worth twice as much without the network learning the product.
        """
        level = observation[..., self.level_index : self.level_index + 2] * self.price_scale
        if self.segments:
            rest = observation.clone()
            rest[..., self.charge_index] = 0.0
            out = self.value(rest).unflatten(-1, (2, self.segments + 1))
            weights = (out * level.unsqueeze(-1)).sum(-2)  # (..., K + 1) $: constant, segments
            # how much of each segment the charge after each action fills, in [0, 1]
            edges = torch.arange(self.segments, device=observation.device)
            filled = (soc_after.unsqueeze(-1) * self.segments - edges).clamp(0.0, 1.0)
            return weights[..., :1] + (filled * weights[..., None, 1:]).sum(-1)
        afterstates = observation.unsqueeze(-2).expand(*observation.shape[:-1], 3, -1).clone()
        afterstates[..., self.charge_index] = soc_after
        return (self.value(afterstates) * level.unsqueeze(-2)).sum(-1)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        reward, soc_after = self.rewards(observation)
        return reward + self.afterstate_value(observation, soc_after)
