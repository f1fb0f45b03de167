"""The exact optimum of the battery day: finite-horizon dynamic programming on the reachable charges.

From a given start charge the chapter's battery reaches only finitely many charge levels: every
hour adds ``efficiency * charge_rate`` (1.8 kWh), removes ``min(charge, charge_rate)`` (2 kWh, or
all of it below 2 kWh) or keeps the charge, and clipping at 0 or at the capacity starts a new
lattice from 0 or from the capacity. So every reachable charge is ``start + 1.8 k - 2 j``, or
``1.8 k - 2 j``, or ``capacity + 1.8 k - 2 j``, inside ``[0, capacity]``: about 100 values per hour
and start with the chapter's numbers, since 1.8 and 2 are multiples of 0.2 kWh (at most 51 on the
start's own lattice plus the 51 multiples of 0.2 kWh that all starts share).

The dynamic programme is therefore exact, with no grid and no interpolation:

1. **Forward enumeration.** From seed states ``(hour, charge)``, apply every action with
   :meth:`BatteryEnv.dynamics` (the env's own physics) and keep the distinct charges of each
   hour. Charges are compared after rounding to ``1e-9 * capacity`` kWh, so that ``c + 1.8 - 2``
   and ``c - 2 + 1.8`` are one state despite float round-off.
2. **Backward induction**, with ``V_hours = 0`` (energy left in the battery at the end of the day
   is worth nothing to the env's return)::

       V_t(c) = max_a [ -price_t * grid(c, a) + V_{t+1}(c'(c, a)) ]          ($)

   where ``c'`` is looked up *exactly* in the sorted charges of hour ``t + 1``.

Everything runs in float64. The env simulates in float32, so its charges drift from the float64
lattice by float32 round-off (below ``1e-6`` kWh per hour); the policy matches a plant's charge to
the nearest table charge of its hour within a tolerance that bounds that drift and re-solves with
the plant's state as a new seed when there is none (see :class:`BatteryOptimal`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rl4eng.plants.battery.env import CHARGE, DISCHARGE, HOLD, BatteryEnv
from rl4eng.policy import FixedPolicy

__all__ = ["BatteryOptimal"]

#: actions whose Q-value lies within this ($) of the best count as tied (ties go to the lowest index).
TIE_TOLERANCE = 1e-12
#: charges closer than this fraction of the capacity are one DP state.
RELATIVE_QUANTUM = 1e-9
ACTIONS = (CHARGE, HOLD, DISCHARGE)


class BatteryOptimal(FixedPolicy):
    """Optimal battery schedule: an oracle on the true charge and hour, exact by construction.

    Reads ``charge`` (kWh) and ``hour``; writes the action (int64, shape ``batch``: 0 charge,
    1 hold, 2 discharge). It minimises the day's electricity cost for the env's own dynamics and
    prices.

    **Lazy solving.** The table covers the states reachable from its *seeds*. At construction the
    seeds are the env's current plant states. When :meth:`act` or :meth:`optimal_return` meets a
    ``(hour, charge)`` that is not in the table (a new day's start, say), those states become
    seeds at their hour and the table is re-solved (vectorised: about 0.3 s for 1000 starts on one
    CPU core). Seeds accumulate until there would be more than ``max_seeds``; then the table
    restarts from the states of the current query alone, which bounds memory (about 30 states per
    hour per seed on average, 25 bytes each).

    **Matching a plant to the table.** A plant's charge matches the nearest table charge of its
    hour when they differ by at most ``4 * quantum + 2 * eps * (capacity + charge_rate) *
    (hour + 1)`` kWh, with ``eps`` the machine epsilon of the plant's dtype: float32 round-off
    moves a charge by at most ``eps * (capacity + charge_rate)`` per hour. Two starts whose
    lattices lie closer than that may be confused; the loss is then below ``price * tolerance``
    ($1e-5 for float32), far below anything measurable.

    **Ties.** Among actions whose value lies within ``1e-12`` $ of the best, the lowest index wins
    (charge before hold before discharge): for example an empty battery holds rather than
    "discharges" nothing.

    Args:
        env: a :class:`~rl4eng.plants.battery.env.BatteryEnv` of any batch size.
        max_seeds: number of seed states kept before the table restarts from the current query.
        max_states_per_hour: a larger reachable set at any hour raises a ``ValueError`` (it means
            the charge lattice is not finite for these parameters, or too many distinct starts).

    Raises:
        ValueError: if ``env`` is not a battery, or the reachable set outgrows
            ``max_states_per_hour``.
    """

    def __init__(
        self,
        env: BatteryEnv,
        *,
        max_seeds: int = 4096,
        max_states_per_hour: int = 2_000_000,
    ) -> None:
        if getattr(env, "name", None) != "battery":
            raise ValueError(
                f"BatteryOptimal needs a battery env, got {getattr(env, 'name', env)!r}: "
                "use rl4eng.plants.plant_of(env).optimum(env) to pick the right optimum"
            )
        if getattr(env, "stochastic", False):
            raise ValueError(
                "BatteryOptimal solves the deterministic battery only, but env.stochastic is "
                "True: remove the plant's randomness for the optimum"
            )
        super().__init__(in_keys=["charge", "hour"])
        self.hours = int(env.hours)
        self.capacity = float(env.capacity)
        self.charge_rate = float(env.charge_rate)
        self.max_seeds = int(max_seeds)
        self.max_states_per_hour = int(max_states_per_hour)
        self.device = env.device
        #: DP states closer than this (kWh) are one state.
        self.quantum = RELATIVE_QUANTUM * self.capacity
        # Bound methods, not the env: an EnvBase is an nn.Module and must not become a submodule.
        self._dynamics = env.dynamics
        #: price of each hour in $/kWh (float64 copy of the env's prices, read by env.price_at).
        self.prices = env.price_at(torch.arange(self.hours, device=self.device)).to(torch.float64)
        self._seed_hours = torch.zeros(0, dtype=torch.int64, device=self.device)
        self._seed_charges = torch.zeros(0, dtype=torch.float64, device=self.device)
        #: per hour 0..hours: sorted charges (kWh), their optimal cost-to-go ($, as a return) and
        #: the optimal action.
        self.charges: list[torch.Tensor] = []
        self.values: list[torch.Tensor] = []
        self.actions: list[torch.Tensor] = []
        self._keys: list[torch.Tensor] = []
        self.n_solves = 0
        self._add_seeds(env.step_count.reshape(-1), env.charge.reshape(-1), restart=True)

    # ------------------------------------------------------------------ solving
    def _key(self, charge: torch.Tensor) -> torch.Tensor:
        return torch.round(charge / self.quantum).to(torch.int64)

    def _add_seeds(self, hours: torch.Tensor, charges: torch.Tensor, *, restart: bool = False):
        hours = hours.to(torch.int64).reshape(-1)
        charges = charges.to(torch.float64).reshape(-1)
        keep = hours < self.hours  # a terminal state needs no table (its value is 0)
        hours, charges = hours[keep], charges[keep]
        if restart:
            self._seed_hours, self._seed_charges = hours, charges
        else:
            self._seed_hours = torch.cat([self._seed_hours, hours])
            self._seed_charges = torch.cat([self._seed_charges, charges])
        self._solve()

    def _solve(self) -> None:
        """Forward-enumerate the reachable charges from the seeds, then backward induction."""
        actions = torch.tensor(ACTIONS, device=self.device)
        keys, charges = [], []
        previous = torch.zeros(0, dtype=torch.float64, device=self.device)
        for hour in range(self.hours + 1):
            candidates = [self._seed_charges[self._seed_hours == hour]]
            if hour > 0:
                after, _ = self._dynamics(
                    previous.unsqueeze(-1).expand(-1, len(ACTIONS)),
                    actions.expand(previous.numel(), -1),
                )
                candidates.append(after.reshape(-1))
            candidate = torch.cat(candidates)
            unique_keys, inverse = torch.unique(self._key(candidate), return_inverse=True)
            if unique_keys.numel() > self.max_states_per_hour:
                raise ValueError(
                    f"battery DP reaches {unique_keys.numel()} charge levels at hour {hour}, "
                    f"above max_states_per_hour={self.max_states_per_hour}: evaluate fewer distinct "
                    "starts at once or raise max_states_per_hour"
                )
            # One representative charge per state: the smallest of the round-off variants.
            representative = torch.full(
                (unique_keys.numel(),), float("inf"), dtype=torch.float64, device=self.device
            ).scatter_reduce_(0, inverse, candidate, reduce="amin")
            keys.append(unique_keys)
            charges.append(representative)
            previous = representative

        values = [torch.zeros(0)] * (self.hours + 1)
        best = [torch.zeros(0)] * (self.hours + 1)
        values[self.hours] = torch.zeros_like(charges[self.hours])
        best[self.hours] = torch.full_like(keys[self.hours], HOLD)
        for hour in range(self.hours - 1, -1, -1):
            n = charges[hour].numel()
            after, grid = self._dynamics(
                charges[hour].unsqueeze(-1).expand(n, len(ACTIONS)), actions.expand(n, -1)
            )
            index = self._exact_index(keys[hour + 1], self._key(after), hour + 1)
            q = -self.prices[hour] * grid + values[hour + 1][index]
            v = q.amax(dim=-1, keepdim=True)
            # argmax returns the first maximum: with the tolerance this is the lowest tied index.
            best[hour] = (q >= v - TIE_TOLERANCE).to(torch.int8).argmax(dim=-1)
            values[hour] = v.squeeze(-1)
        self._keys, self.charges, self.values, self.actions = keys, charges, values, best
        self.n_solves += 1

    @staticmethod
    def _exact_index(sorted_keys: torch.Tensor, keys: torch.Tensor, hour: int) -> torch.Tensor:
        # The forward pass put every successor in the next hour's set, so a miss is a bug.
        index = torch.searchsorted(sorted_keys, keys).clamp(max=max(sorted_keys.numel() - 1, 0))
        if keys.numel() and not bool((sorted_keys[index] == keys).all()):
            raise RuntimeError(
                f"battery DP: a successor charge is missing from hour {hour}'s states "
                "(internal error: the forward enumeration and the backward pass disagree)"
            )
        return index

    # ------------------------------------------------------------------ lookup
    def _match(self, hours: torch.Tensor, charges: torch.Tensor, tolerance: torch.Tensor):
        """Table index of each (hour, charge) at its hour, and whether it is within tolerance."""
        index = torch.zeros_like(hours)
        found = torch.zeros_like(hours, dtype=torch.bool)
        for hour in hours.unique().tolist():
            rows = hours == hour
            table = self.charges[hour]
            if table.numel() == 0:
                continue
            query = charges[rows]
            right = torch.searchsorted(table, query).clamp(max=table.numel() - 1)
            left = (right - 1).clamp(min=0)
            nearer_left = (query - table[left]).abs() < (table[right] - query).abs()
            nearest = torch.where(nearer_left, left, right)
            index[rows] = nearest
            found[rows] = (table[nearest] - query).abs() <= tolerance[rows]
        return index, found

    def _lookup(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Optimal action and value of every plant, re-solving once for states not in the table."""
        charge_in = tensordict.get("charge")
        eps = torch.finfo(charge_in.dtype).eps if charge_in.is_floating_point() else 0.0
        charges = charge_in.reshape(-1).to(torch.float64)
        hours = tensordict.get("hour").reshape(-1).to(torch.int64)
        live = (hours >= 0) & (hours < self.hours)
        tolerance = 4 * self.quantum + 2 * eps * (self.capacity + self.charge_rate) * (
            hours.clamp(min=0) + 1
        ).to(torch.float64)
        index, found = self._match(hours.where(live, 0), charges, tolerance)
        missing = live & ~found
        if bool(missing.any()):
            too_many = self._seed_hours.numel() + int(missing.sum()) > self.max_seeds
            if too_many:
                self._add_seeds(hours[live], charges[live], restart=True)
            else:
                self._add_seeds(hours[missing], charges[missing])
            index, found = self._match(hours.where(live, 0), charges, tolerance)
            if not bool(found[live].all()):
                raise RuntimeError(
                    "battery DP: a plant state is missing from the table after re-solving "
                    "with it as a seed (internal error)"
                )
        action = torch.full_like(hours, HOLD)
        value = torch.zeros_like(charges)
        for hour in hours[live].unique().tolist():
            rows = live & (hours == hour)
            action[rows] = self.actions[hour][index[rows]].to(torch.int64)
            value[rows] = self.values[hour][index[rows]]
        return action, value

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal action (int64, shape ``batch``) of every plant; HOLD at or past the last hour."""
        action, _ = self._lookup(tensordict)
        return action.reshape(tensordict.batch_size)

    def optimal_return(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Optimal return-to-go (float64, shape ``batch``), i.e. minus the least cost ($) to the day's end.

        States at or past the last hour have value 0.
        """
        _, value = self._lookup(tensordict)
        return value.reshape(tensordict.batch_size)
