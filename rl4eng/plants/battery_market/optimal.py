"""Exact dynamic programming for the market battery: the charge lattice, and perfect foresight.

**The lattice.** From a charge ``c`` the battery reaches only finitely many charges: an hour adds
``efficiency * charge_rate`` (1.8 kWh, clipped at the capacity), removes ``min(charge,
charge_rate)`` (2 kWh, or all of it) or keeps the charge. With the chapter's numbers every charge
reachable from ``c`` is ``c + 0.2 k`` or ``0.2 k`` kWh inside ``[0, 10]``: at most 102 values,
whatever the number of hours. :class:`ChargeLattice` finds, for every plant of a batch at once,
the set of charges reachable from its current charge in any number of hours (the closure under
the three actions, by breadth-first search with :func:`battery_dynamics`, the env's own physics)
and the successor of each charge under each action. The set is the same at every hour, so one
lattice serves a whole episode and every re-plan of the MPC.

Charges are compared after rounding to ``1e-9 * capacity`` kWh, so that ``c + 1.8 - 2`` and
``c - 2 + 1.8`` are one state despite float round-off; everything runs in float64. Parameters
whose steps have no common measure (say ``efficiency = 0.9137``) make the set grow without end:
more than ``max_states`` charges per plant is a ``ValueError`` that says so.

**Backward induction** (:func:`backward_induction`) over any horizon of known prices, for all
plants at once::

    V_h(c) = 0,    V_k(c) = max_a [ -price_k * grid(c, a) - wear * |c'(c, a) - c| + V_{k+1}(c') ]

with ``c'`` looked up exactly in the plant's lattice. It is exact: no grid, no interpolation. It is
checked against exhaustive search over every action sequence in ``tests/test_battery_market.py``.

:class:`MarketOptimal` is the perfect-foresight optimum: the DP over the whole episode with the
realised prices (an oracle reading ``episode_start``), the upper bound every score is relative
to. In ``price_info=past`` no policy can reach it, since it knows every future price.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rl4eng.plants.battery.env import CHARGE, DISCHARGE, HOLD
from rl4eng.policy import FixedPolicy

__all__ = ["ChargeLattice", "MarketOptimal", "backward_induction"]

ACTIONS = (CHARGE, HOLD, DISCHARGE)
#: charges closer than this fraction of the capacity are one DP state.
RELATIVE_QUANTUM = 1e-9
#: actions whose value lies within this ($) of the best are tied (the lowest index wins).
TIE_TOLERANCE = 1e-12
#: room for a charge's key below each plant's offset in the combined keys.
_SHIFT = 1 << 32


class ChargeLattice:
    """The closed sets of reachable charges of a batch of plants, padded to one tensor.

    Args:
        charges: the plants' current charges (kWh), shape ``(P,)``.
        dynamics: ``(charge, action) -> (charge after, grid kWh)``: the env's ``dynamics``.
        capacity: battery capacity (kWh).
        charge_rate: kWh moved per hour (for the float32 drift tolerance).
        max_states: the most charges one plant's set may have.

    Attributes:
        charges: ``(P, S)`` float64, each plant's charges ascending, ``+inf`` past its own count.
        valid: ``(P, S)`` bool, the real states.
        successor: ``(P, S, 3)`` int64, the index of the charge after each action.
        grid: ``(P, S, 3)`` float64, the grid energy (kWh) bought by each action.
        moved: ``(P, S, 3)`` float64, the charge moved in or out (kWh; for the wear cost).

    Raises:
        ValueError: a plant reaches more than ``max_states`` charges.
    """

    def __init__(
        self,
        charges: torch.Tensor,
        dynamics,
        *,
        capacity: float,
        charge_rate: float,
        max_states: int = 4096,
    ) -> None:
        device = charges.device
        self.capacity = float(capacity)
        self.charge_rate = float(charge_rate)
        self.quantum = RELATIVE_QUANTUM * self.capacity
        start = charges.reshape(-1).to(torch.float64)
        n = start.numel()
        actions = torch.tensor(ACTIONS, device=device)
        plant = torch.arange(n, device=device)

        def combined(owner: torch.Tensor, charge: torch.Tensor) -> torch.Tensor:
            return owner * _SHIFT + torch.round(charge / self.quantum).to(torch.int64)

        known_keys, order = torch.sort(combined(plant, start))
        known_values = start[order]
        frontier_keys, frontier_values = known_keys, known_values
        while frontier_keys.numel():
            owner = frontier_keys // _SHIFT
            after, _ = dynamics(
                frontier_values.unsqueeze(-1).expand(-1, len(ACTIONS)),
                actions.expand(frontier_values.numel(), -1),
            )
            keys = combined(owner.unsqueeze(-1).expand_as(after), after).reshape(-1)
            unique, inverse = torch.unique(keys, return_inverse=True)
            # One representative charge per state: the smallest of its round-off variants.
            values = torch.full(
                (unique.numel(),), float("inf"), dtype=torch.float64, device=device
            ).scatter_reduce_(0, inverse, after.reshape(-1), reduce="amin")
            position = torch.searchsorted(known_keys, unique).clamp(max=known_keys.numel() - 1)
            new = known_keys[position] != unique
            frontier_keys, frontier_values = unique[new], values[new]
            if frontier_keys.numel():
                known_keys, order = torch.sort(torch.cat([known_keys, frontier_keys]))
                known_values = torch.cat([known_values, frontier_values])[order]
                counts = torch.bincount(known_keys // _SHIFT, minlength=n)
                if int(counts.max()) > max_states:
                    raise ValueError(
                        f"the battery reaches more than {max_states} charge levels from "
                        f"{float(start[int(counts.argmax())]):.6g} kWh: the exact optimum needs "
                        "charge_rate * efficiency, charge_rate and capacity to be multiples of a "
                        "common step (e.g. 0.01 kWh); change them slightly"
                    )
        owner = known_keys // _SHIFT
        counts = torch.bincount(owner, minlength=n)
        first = torch.cumsum(counts, 0) - counts
        rank = torch.arange(known_keys.numel(), device=device) - first[owner]
        width = int(counts.max())
        self.charges = torch.full((n, width), float("inf"), dtype=torch.float64, device=device)
        self.charges[owner, rank] = known_values
        self.valid = torch.isfinite(self.charges)
        # Successors of every real state; padded states loop on themselves at no cost.
        after, grid = dynamics(
            known_values.unsqueeze(-1).expand(-1, len(ACTIONS)),
            actions.expand(known_values.numel(), -1),
        )
        keys = combined(owner.unsqueeze(-1).expand_as(after), after)
        where = torch.searchsorted(known_keys, keys.reshape(-1)).clamp(max=known_keys.numel() - 1)
        if not bool((known_keys[where] == keys.reshape(-1)).all()):
            raise RuntimeError(
                "battery lattice: a successor charge is missing (internal error: the closure is "
                "not closed)"
            )
        self.successor = (
            torch.arange(width, device=device).view(1, width, 1).expand(n, width, 3).clone()
        )
        self.successor[owner, rank] = rank[where].view(-1, 3)
        self.grid = torch.zeros((n, width, 3), dtype=torch.float64, device=device)
        self.grid[owner, rank] = grid.to(torch.float64)
        self.moved = torch.zeros_like(self.grid)
        self.moved[owner, rank] = (after - known_values.unsqueeze(-1)).abs()

    @property
    def n_plants(self) -> int:
        """Number of plants (rows)."""
        return self.charges.shape[0]

    def match(
        self, charges: torch.Tensor, steps: torch.Tensor | int = 0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Index of each plant's charge in its set, and whether it is there.

        A float32 plant drifts from the float64 lattice by round-off: a charge matches the
        nearest state of its row within ``4 * quantum + 2 * eps * (capacity + charge_rate) *
        (steps + 1)`` kWh, ``steps`` being the hours since the lattice was built.

        Args:
            charges: ``(P,)`` charges (kWh), one per row.
            steps: hours since the lattice was built (int or ``(P,)``).
        """
        eps = torch.finfo(charges.dtype).eps if charges.is_floating_point() else 0.0
        query = charges.reshape(-1, 1).to(torch.float64)
        right = torch.searchsorted(self.charges, query).clamp(max=self.charges.shape[1] - 1)
        left = (right - 1).clamp(min=0)
        d_left = (query - self.charges.gather(1, left)).abs()
        d_right = (self.charges.gather(1, right) - query).abs()
        index = torch.where(d_left < d_right, left, right).squeeze(-1)
        distance = torch.minimum(d_left, d_right).squeeze(-1)
        steps = torch.as_tensor(steps, device=query.device).reshape(-1).to(torch.float64)
        tolerance = 4 * self.quantum + 2 * eps * (self.capacity + self.charge_rate) * (steps + 1)
        return index, distance <= tolerance


def backward_induction(
    lattice: ChargeLattice,
    prices: torch.Tensor,
    *,
    wear_cost: float = 0.0,
    grid_offset: float = 0.0,
    live: torch.Tensor | None = None,
    keep_actions: bool = False,
    terminal: torch.Tensor | None = None,
    discount: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Finite-horizon DP over known prices on each plant's lattice (see the module docstring).

    Args:
        lattice: the plants' charge sets.
        prices: ``(P, h)`` prices ($/kWh) of the next ``h`` hours, the first the current one.
        wear_cost: $ per kWh of charge moved.
        grid_offset: kWh subtracted from every grid energy (the base load, for rewards that
            count the savings against hold): the values shift, the actions do not change.
        live: ``(P,)`` hours each plant still plans (at most ``h``; its episode ends after them:
            later hours cost and earn nothing). ``None``: all ``h``.
        keep_actions: return the optimal action of every hour (``(h, P, S)``), not only of the
            first.
        terminal: ``(P, S)`` value ($) of each state after the ``h``-th hour (``None``: 0, the
            episode's end). Plants whose episode ends inside the horizon (``live < h``) ignore
            it. Gradients flow into it through the max (the DP is differentiable in it).
        discount: each hour's successor value is multiplied by it (1: undiscounted).

    Returns:
        ``(values, actions)``: the optimal value ($, a return: minus the cost) of each state at
        the first hour, ``(P, S)``, and the optimal actions, ``(P, S)`` for the first hour or
        ``(h, P, S)`` (int8; ties go to the lowest index: charge, hold, discharge).
    """
    n, width = lattice.charges.shape
    horizon = prices.shape[-1]
    prices = prices.to(torch.float64)
    successor = lattice.successor.reshape(n, width * 3)
    value = torch.zeros((n, width), dtype=torch.float64, device=prices.device)
    if terminal is not None:
        value = terminal.to(torch.float64).expand(n, width)
    grid = lattice.grid - grid_offset if grid_offset else lattice.grid
    wear = lattice.moved * wear_cost if wear_cost else None
    # Masking the hours after an episode's end only where some plant has fewer live hours.
    partial = live is not None and bool((live < horizon).any())
    kept = []
    best = None
    for k in range(horizon - 1, -1, -1):
        q = value.gather(1, successor).view(n, width, 3)
        if discount != 1.0:
            q = q * discount
        q = torch.addcmul(q, prices[:, k, None, None], grid, value=-1.0)
        if wear is not None:
            q = q - wear
        v = q.amax(dim=-1)
        if keep_actions or k == 0:
            # argmax returns the first maximum: with the tolerance, the lowest tied index.
            best = (q >= (v - TIE_TOLERANCE).unsqueeze(-1)).to(torch.int8).argmax(dim=-1)
        if partial:
            ended = (k >= live).unsqueeze(-1)
            v = v.masked_fill(ended, 0.0)
            if best is not None:
                best = best.masked_fill(ended, HOLD)
        value = v
        if keep_actions:
            kept.append(best.to(torch.int8))
    if keep_actions:
        return value, torch.stack(kept[::-1])
    return value, best.to(torch.int8)


class MarketOptimal(FixedPolicy):
    """Perfect foresight: the exact optimal schedule of each episode with its realised prices.

    Reads ``charge`` (kWh), ``step_count`` and ``episode_start``, and the env's price series;
    writes the action (int64, ``batch``). The DP is solved for all plants at once when it meets
    plants it has not solved (a new episode, another batch), from their current hour and charge
    to the episode's end.

    Args:
        env: a :class:`~rl4eng.plants.battery_market.env.BatteryMarketEnv`.
    """

    def __init__(self, env) -> None:
        super().__init__(in_keys=["charge", "step_count", "episode_start"])
        self.hours = int(env.hours)
        self.wear_cost = float(env.wear_cost)
        self.grid_offset = float(env.base_load) if env.reward != "cost" else 0.0
        self._scales = env._episode_scales if env.reward == "scaled" else None
        self.capacity, self.charge_rate = float(env.capacity), float(env.charge_rate)
        # Bound method and tensors, not the env (an nn.Module must not become a submodule).
        self._dynamics = env.dynamics
        self._prices = env.series_prices64
        self._solved: dict | None = None
        self.n_solves = 0

    def _solve(self, start: torch.Tensor, step: torch.Tensor, charge: torch.Tensor) -> None:
        lattice = ChargeLattice(
            charge, self._dynamics, capacity=self.capacity, charge_rate=self.charge_rate
        )
        hours = torch.arange(self.hours, device=start.device)
        prices = self._prices[(start.unsqueeze(-1) + hours).clamp(max=self._prices.numel() - 1)]
        values, actions = backward_induction(
            lattice,
            prices,
            wear_cost=self.wear_cost,
            grid_offset=self.grid_offset,
            keep_actions=True,
        )
        # values is at hour 0; the value at each hour comes from re-running the recursion.
        self._solved = {
            "start": start.clone(),
            "base": step.clone(),
            "charge": charge.clone(),
            "lattice": lattice,
            "actions": actions,
            "prices": prices,
        }
        self.n_solves += 1

    def _lookup(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        charge = tensordict.get("charge").reshape(-1)
        step = tensordict.get("step_count").reshape(-1)
        start = tensordict.get("episode_start").reshape(-1)
        solved = self._solved
        ok = solved is not None and solved["start"].shape == start.shape
        if ok:
            ok = bool((solved["start"] == start).all()) and bool((step >= solved["base"]).all())
        if ok and bool((step == 0).any()):
            # A plant at hour 0 starts an episode: solved again unless solved from these very
            # plants (a repeated day with another start charge is another episode).
            ok = torch.equal(step, solved["base"]) and torch.equal(charge, solved["charge"])
        if ok:
            index, found = solved["lattice"].match(charge, step - solved["base"])
            ok = bool(found.all())
        if not ok:
            self._solve(start, step, charge)
            index, found = self._solved["lattice"].match(charge, 0)
            if not bool(found.all()):
                raise RuntimeError(
                    "battery DP: a plant is missing from its own lattice (internal error)"
                )
        return step.clamp(max=self.hours), index, charge

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal action (int64, ``batch``) of every plant; HOLD at or past the episode's end."""
        step, index, _ = self._lookup(tensordict)
        actions = self._solved["actions"]
        rows = torch.arange(step.numel(), device=step.device)
        live = step < self.hours
        action = actions[step.clamp(max=self.hours - 1), rows, index].to(torch.int64)
        action = torch.where(live, action, torch.full_like(action, HOLD))
        return action.reshape(tensordict.batch_size)

    def optimal_return(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal return-to-go ($, minus the least cost to the episode's end), float64 ``batch``."""
        step, index, _ = self._lookup(tensordict)
        solved = self._solved
        lattice = solved["lattice"]
        # The value at each plant's own hour: the recursion from the end down to that hour.
        n = step.numel()
        prices = solved["prices"]
        offsets = torch.arange(self.hours, device=step.device)
        shifted_index = (step.unsqueeze(-1) + offsets).clamp(max=self.hours - 1)
        live = (self.hours - step).clamp(min=0)
        values, _ = backward_induction(
            lattice,
            prices.gather(1, shifted_index),
            wear_cost=self.wear_cost,
            grid_offset=self.grid_offset,
            live=live,
        )
        rows = torch.arange(n, device=step.device)
        value = values[rows, index]
        if self._scales is not None:  # reward=scaled: the env's rewards in its episode's units
            value = value / self._scales[solved["start"]].to(value.dtype)
        return value.reshape(tensordict.batch_size)
