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
DQN uses it with ``algo.model=afterstate`` (:mod:`rl4eng.plants.battery_market.models` builds
it); everything else is TorchRL's DQN.

:class:`PlanAfterstateQNet` (``algo.model=afterstate_plan``) is **DQN learning the terminal value
of a 24 h plan**: an MPC with a learnt terminal value, trained by TD. ``W`` is the exact DP value
(:func:`~rl4eng.plants.battery_market.optimal.backward_induction`, batched over the samples, on
the plant's charge lattice) over the prices the observation holds for the hours after this one
(``day_ahead``: the published next 24 h; ``past``: the ridge forecast of the next 23 h that
``mpc_forecast`` plans on, ``env.forecast_features=true``), cut at the episode's end, plus a
learnt value of the charge left at the end of that horizon (piecewise linear in the charge, from
an MLP of the observation, in units of the recent price level and spread). The DP and the MPC
are the same; what RL adds is the worth of the energy left when the horizon ends, which the MPC
counts as nothing. DQN's loss reaches that value only at the charges the plan's optimal paths
end at (for the untrained plan: an empty battery); :meth:`PlanAfterstateQNet.terminal_td_loss`
(``algo.model_kwargs.terminal_td=true``) trains it at every charge, against
:meth:`PlanAfterstateQNet.state_values` of the observation where the horizon ends.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MLP

from rl4eng.plants.battery.env import battery_dynamics
from rl4eng.plants.battery_market.optimal import ChargeLattice, backward_induction

__all__ = ["AfterstateQNet", "PlanAfterstateQNet"]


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

    def level_and_spread(self, observation: torch.Tensor) -> torch.Tensor:
        """The recent price level ``m`` and spread ``s`` ($/kWh) the observation holds, ``(..., 2)``."""
        return observation[..., self.level_index : self.level_index + 2] * self.price_scale

    def price(self, observation: torch.Tensor) -> torch.Tensor:
        """The price now ($/kWh) from the observation: ``m + s * relative``."""
        level, spread = self.level_and_spread(observation).unbind(-1)
        return level + spread * observation[..., self.price_index]

    def segment_weights(self, observation: torch.Tensor) -> torch.Tensor:
        """The piecewise-linear value's constant and per-segment values ($), ``(..., K + 1)``.

        The MLP's outputs on the observation without the charge, scaled by ``m`` and ``s``.
        """
        rest = observation.clone()
        rest[..., self.charge_index] = 0.0
        out = self.value(rest).unflatten(-1, (2, self.segments + 1))
        return (out * self.level_and_spread(observation).unsqueeze(-1)).sum(-2)

    def segments_filled(self, soc: torch.Tensor) -> torch.Tensor:
        """How much of each of the ``K`` segments a charge (share of capacity) fills, in [0, 1]:
        ``(*soc.shape, K)``."""
        edges = torch.arange(self.segments, device=soc.device)
        return (soc.unsqueeze(-1) * self.segments - edges).clamp(0.0, 1.0)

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
        if self.segments:
            weights = self.segment_weights(observation)
            filled = self.segments_filled(soc_after)  # (..., 3, K)
            return weights[..., :1] + (filled * weights[..., None, 1:]).sum(-1)
        afterstates = observation.unsqueeze(-2).expand(*observation.shape[:-1], 3, -1).clone()
        afterstates[..., self.charge_index] = soc_after
        level = self.level_and_spread(observation)
        return (self.value(afterstates) * level.unsqueeze(-2)).sum(-1)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        reward, soc_after = self.rewards(observation)
        return reward + self.afterstate_value(observation, soc_after)


class _Rows:
    """One lattice shared by ``n`` rows, in :func:`backward_induction`'s layout (views)."""

    def __init__(self, lattice: PlanAfterstateQNet, n: int) -> None:
        width = lattice.lattice_charges.numel()
        self.charges = lattice.lattice_charges.expand(n, width)
        self.successor = lattice.lattice_successor.expand(n, width, 3)
        self.grid = lattice.lattice_grid.expand(n, width, 3)
        self.moved = lattice.lattice_moved.expand(n, width, 3)


class PlanAfterstateQNet(AfterstateQNet):
    """DQN learning the terminal value of a 24 h plan: ``Q = r(a) + DP(prices ahead, W_end)``.

    ``W`` of the afterstate is the exact DP value (:func:`backward_induction`, discounted by
    ``discount`` per hour like DQN's targets) over the next ``ahead_hours`` hours of prices the
    observation holds (``m + s * relative``), or fewer where the episode ends first (then the
    energy left is worth nothing); where the episode goes on past the horizon, the DP's terminal
    value is learnt: piecewise linear in the charge over ``segments`` equal parts of the capacity,
    the MLP (on the observation without the charge) giving a constant and each segment's value
    in units of the recent price level ``m`` and spread ``s``. Its gradient is autograd's through
    the DP's max, taken directly: the terminal value at the end of each optimal path (the DP itself
    runs without a graph). The DP runs on the charge lattice reachable from an empty battery
    (:class:`ChargeLattice`; 0.2 kWh apart with the chapter's numbers), where it is exact; an
    afterstate between two lattice charges gets the linear interpolation of their values.

    Args:
        n_observations, hidden, price_index, level_index, charge_index, price_scale, capacity,
            charge_rate, efficiency, base_load, export, wear_cost, device: as
            :class:`AfterstateQNet`.
        ahead_index: where the relative prices of hours ``t + 1 ..`` sit in the observation.
        ahead_hours: how many of them to plan over (at most the 24 published, or 23 forecast).
        forecaster: instead of reading them, forecast them from the observation's first
            ``forecaster.n_features`` entries with this ridge forecast
            (:class:`~rl4eng.plants.battery_market.forecast.RidgeForecaster`, what
            ``mpc_forecast`` plans on and ``forecast_features`` shows), clipped like the
            observation's relative prices.
        left_index: where ``hours left / episode_hours`` sits.
        episode_hours: hours per episode.
        segments: segments of the learnt terminal value (> 0).
        discount: DQN's gamma.
    """

    def __init__(
        self,
        n_observations: int,
        hidden: list[int],
        *,
        ahead_index: int,
        ahead_hours: int,
        left_index: int,
        episode_hours: int,
        segments: int = 10,
        discount: float = 1.0,
        forecaster=None,
        device=None,
        **kwargs,
    ) -> None:
        if int(segments) != segments or segments < 1:
            raise ValueError(
                f"segments={segments!r} is invalid for the planning network: give an integer >= 1"
            )
        super().__init__(n_observations, hidden, segments=segments, device=device, **kwargs)
        self.ahead_index, self.ahead_hours = int(ahead_index), int(ahead_hours)
        self.left_index, self.episode_hours = int(left_index), int(episode_hours)
        self.discount = float(discount)
        self.forecasts = forecaster is not None
        if self.forecasts:
            for name in ("weights", "bias", "mean", "scale"):
                tensor = torch.as_tensor(getattr(forecaster, name), dtype=torch.float64)
                # not saved: the plant judged supplies them, as it does the observation's
                self.register_buffer(f"forecast_{name}", tensor.to(device), persistent=False)
        physics = self.physics

        def dynamics(charge, action):
            return battery_dynamics(charge, action, **physics)

        lattice = ChargeLattice(
            torch.zeros(1, dtype=torch.float64),
            dynamics,
            capacity=physics["capacity"],
            charge_rate=physics["charge_rate"],
        )
        for name in ("charges", "successor", "grid", "moved"):
            tensor = getattr(lattice, name)[0].to(device)
            self.register_buffer(f"lattice_{name}", tensor, persistent=False)  # from the physics
        # The untrained network is the MPC over the horizon (energy left at its end worth 0).
        nn.init.zeros_(self.value[-1].weight)
        nn.init.zeros_(self.value[-1].bias)

    def terminal_value(self, observation: torch.Tensor) -> torch.Tensor:
        """The learnt value ($) of each lattice charge at the horizon's end, ``(..., S)``."""
        weights = self.segment_weights(observation)
        soc = (self.lattice_charges / self.physics["capacity"]).to(observation.dtype)
        filled = self.segments_filled(soc)  # (S, K)
        return weights[..., :1] + weights[..., 1:] @ filled.T

    def plan_value(self, observation: torch.Tensor) -> torch.Tensor:
        """The DP value ($, float64) of each lattice charge after this hour, ``(..., S)``."""
        batch = observation.shape[:-1]
        flat = observation.reshape(-1, observation.shape[-1])
        n = flat.shape[0]
        level = flat[:, self.level_index] * self.price_scale
        spread = flat[:, self.level_index + 1] * self.price_scale
        if self.forecasts:  # the ridge forecast of the next hours (RidgeForecaster.relative)
            features = flat[:, : self.forecast_weights.shape[0]].to(torch.float64)
            z = (features - self.forecast_mean) / self.forecast_scale
            ahead = (z @ self.forecast_weights + self.forecast_bias).clamp(-10.0, 10.0)
            ahead = ahead[:, : self.ahead_hours].to(flat.dtype)
        else:
            ahead = flat[:, self.ahead_index : self.ahead_index + self.ahead_hours]
        prices = level.unsqueeze(-1) + spread.unsqueeze(-1) * ahead
        # hours after this one left in the episode (the observation counts this one)
        after = torch.round(flat[:, self.left_index] * self.episode_hours).long() - 1
        live = after.clamp(min=0, max=self.ahead_hours)
        terminal = self.terminal_value(flat)
        terminal = terminal * (after > self.ahead_hours).unsqueeze(-1).to(terminal.dtype)
        grad = torch.is_grad_enabled() and terminal.requires_grad
        with torch.no_grad():
            value, actions = backward_induction(
                _Rows(self, n),
                prices,
                wear_cost=self.wear_cost,
                grid_offset=self.physics["base_load"],
                live=live,
                terminal=terminal,
                discount=self.discount,
                keep_actions=grad,
            )
        if grad:
            # The DP's value is the rewards along the optimal path plus the discounted terminal
            # value where the path ends: its gradient in the terminal values is that one entry
            # (what autograd through the max gives, without keeping the DP's graph).
            end = torch.arange(value.shape[-1], device=value.device).expand(n, -1)
            for k in range(self.ahead_hours):
                action = actions[k].long().gather(1, end)
                end = self.lattice_successor[end, action]
            picked = terminal.gather(1, end)
            value = value + self.discount**self.ahead_hours * (picked - picked.detach())
        return value.reshape(*batch, -1)

    @property
    def horizon_gap(self) -> int:
        """Hours from an observation to the end of its plan's horizon (where ``W_end`` applies)."""
        return self.ahead_hours + 1

    def state_values(self, observation: torch.Tensor) -> torch.Tensor:
        """The network's value ($, float64) of each lattice charge at the start of this hour,
        ``(..., S)``: the best action's reward plus the plan's value after it.

        What the energy stored at that hour is worth to this network, for every charge at once
        (the prices do not depend on the charge): the target of the terminal value learnt for the
        observation :attr:`horizon_gap` hours earlier (:meth:`terminal_td_loss`).
        """
        after = self.plan_value(observation)  # (..., S) after this hour
        flat = after.reshape(-1, after.shape[-1])
        # one more hour of the same DP: this hour's price, the plan's values as the terminal
        value, _ = backward_induction(
            _Rows(self, flat.shape[0]),
            self.price(observation).reshape(-1, 1),
            wear_cost=self.wear_cost,
            grid_offset=self.physics["base_load"],
            terminal=flat,
            discount=self.discount,
        )
        return value.reshape(after.shape)

    def terminal_td_loss(self, observation: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean squared error ($^2) of the learnt terminal value of each lattice charge.

        ``target`` is :meth:`state_values` (of the target network) of the observation
        :attr:`horizon_gap` hours after ``observation`` in the same episode: the TD target of
        the value of the energy left where this observation's plan ends, for every charge, not
        only those the plan's paths end at (the DQN loss's gradient reaches only those).
        """
        error = self.terminal_value(observation) - target.to(observation.dtype)
        return error.pow(2).mean()

    def afterstate_value(self, observation: torch.Tensor, soc_after: torch.Tensor) -> torch.Tensor:
        """``W`` ($) of the three afterstates: the plan's value, interpolated on the lattice."""
        value = self.plan_value(observation).to(observation.dtype)
        charges = self.lattice_charges.to(observation.dtype)
        after = (soc_after * self.physics["capacity"]).contiguous()
        width = charges.numel()
        right = torch.searchsorted(charges, after.clamp(charges[0], charges[-1])).clamp(
            1, width - 1
        )
        left = right - 1
        c0, c1 = charges[left], charges[right]
        share = ((after - c0) / (c1 - c0)).clamp(0.0, 1.0)
        v0, v1 = value.gather(-1, left), value.gather(-1, right)
        return self.discount * torch.lerp(v0, v1, share)
