"""The chapter's battery trading on real hourly day-ahead prices, one week at a time.

The physics and the energy accounting are the chapter's battery's (:func:`battery_dynamics`, the
one copy): 10 kWh, 2 kWh per hour, efficiency 0.9, a base load of 1 kWh every hour; actions 0
charge, 1 hold, 2 discharge. What changes is the price: each hour's price (in $/kWh) comes from a
real market (:mod:`rl4eng.plants.battery_market.prices`), and an episode is ``24 * days`` hourly
steps (default 7 days: 168 steps) starting at local midnight of a random day of the chosen split
(a week with a daylight-saving change ends an hour early or late on the local clock), from a
uniform initial charge in ``[0.2, 0.8]`` of the capacity. The reward is
``-price * grid_energy - wear_cost * |charge change|`` ($, ``reward=cost``, the chapter's); the
end of the episode is terminal (the objective is the episode's cost, and energy left at the end
is worth nothing). Two rewards with the same optimal schedules, for learning: ``savings`` adds
the base load's cost, ``price * base_load``, which no action changes (so the return is the $
saved against ``hold``), and ``scaled`` divides the savings by one price level per episode
(:meth:`BatteryMarketEnv.episode_scale`), so that 2022's prices do not outweigh 2020's. The
plant judged counts dollars: :meth:`BatteryMarketPlant.eval_params` judges a ``scaled`` agent
on ``savings``.

Options, each keeping the optimum exact: ``export`` (a discharge beyond the base load sells the
surplus at the price) and ``wear_cost`` ($ per kWh moved in or out of the battery). Negative
prices are kept: charging then earns money (the chapter's accounting buys the full charge rate
even into a full battery, so at a negative price "charge" pays whatever the charge).

**Splits** are by local date (inclusive): ``train`` 2020-2022, ``validation`` 2023, ``test``
2024 by default (``train_dates``, ``validation_dates``, ``test_dates``). An episode's start day is
in the split and every price the plant shows in it, up to 24 hours after its last step, lies in
the split too; the ``price_history`` hours before its start may come from earlier data (they
are the past, known at the start).

**What the policy sees** (``price_info``):

* ``past``: the price now, the last ``price_history`` hours of prices, the calendar (local hour,
  weekday, month), the state of charge, and the hours left in the episode;
* ``day_ahead``: in addition the next 24 hours of prices, as a day-ahead market publishes them.

``observation`` (float32), in this order, with ``m`` and ``s`` the mean and standard deviation
(at least 0.001 $/kWh) of the last ``price_history`` prices up to now:

====================================  ==================================================
``(price_now - m) / s``               1
``(price[t-k] - m) / s``              ``price_history`` (k = 1, 2, ...: most recent first)
``(price[t+k] - m) / s``              24, ``day_ahead`` only (k = 1 .. 24)
``m / 0.1``, ``s / 0.1``              2 (the price level, in units of 0.1 $/kWh = 100 $/MWh)
calendar                              6: sin, cos of the hour, weekday and month angles
                                      (``calendar=onehot``: 24 + 7 + 12 indicators)
``charge / capacity``                 1
``hours left / episode hours``        1
====================================  ==================================================

Optional features follow, in this order (both off by default):

====================================  ==================================================
``forecast_features`` (``past``)      23: the ridge forecast of hours t+1 .. t+23 relative
                                      to ``m``, ``s`` (``mpc_forecast``'s forecaster,
                                      fitted on the train split from the price and
                                      calendar part above: :mod:`.forecast`)
``window_features``                   4 per window: the share of the window's other hours
                                      cheaper than now, then its min, max and mean minus
                                      the relative price now; windows: now and the last
                                      23 hours, then now and the next 24 (``day_ahead``)
                                      or the 23 forecast hours (``forecast_features``)
====================================  ==================================================

The relative prices are clipped to ``[-10, 10]``. Prices relative to the recent level make the
features comparable between 2020 (30 $/MWh) and 2022 (250 $/MWh); without wear cost the optimal
schedule does not change when every price is scaled by the same factor.

``state`` (for tabular agents): ``((last_day * 24 + local hour) * n_price_bins + price_bin) *
n_charge_bins + charge_bin``, where ``last_day`` is 1 in the episode's last 24 hours, the charge
bin is the chapter's ``int(charge / capacity * (n_charge_bins - 1))``, and the price bin is the
rank of the price now among 24 prices, in ``n_price_bins`` equal parts: the last 24 hours (now
included) in ``past`` mode, the next 24 (now included) in ``day_ahead`` mode. So the table can
learn "charge in the cheapest quarter of the day, discharge in the dearest" per hour and charge.

Physical keys: ``charge`` (kWh), ``price`` ($/kWh now), ``price_history`` ($/kWh, most recent
first), ``price_ahead`` ($/kWh, ``day_ahead`` only), ``hour_of_day`` (local), ``step_count``,
``episode_start`` (the index of the episode's first hour in the split's price series: what the
perfect-foresight optimum and the figures read, never an agent).
"""

from __future__ import annotations

import datetime as dt
import functools
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from rl4eng.errors import ConfigError
from rl4eng.plants.battery.env import CHARGE, DISCHARGE, HOLD, BatteryPhysics
from rl4eng.plants.battery_market.forecast import (
    FORECAST_HOURS,
    MIN_SPREAD,
    RidgeForecaster,
    fit_ridge,
)
from rl4eng.plants.battery_market.prices import (
    REGIONS,
    PriceSeries,
    load_prices_csv,
    load_region,
)
from rl4eng.plants.env import EngineeringEnv, check_range
from rl4eng.plants.params import Param

__all__ = [
    "CHARGE",
    "DAY_AHEAD_HOURS",
    "DISCHARGE",
    "HOLD",
    "MIN_SPREAD",
    "PRICE_SCALE",
    "SPLITS",
    "WINDOW_STATS",
    "BatteryMarketEnv",
]

#: the market trained on unless ``region`` or ``prices_csv`` names another.
DEFAULT_REGION = "DE-LU"
#: hours of prices a day-ahead market publishes ahead (and that every episode keeps in its split).
DAY_AHEAD_HOURS = 24
#: the price unit of the level features ($/kWh): 0.1 $/kWh = 100 $/MWh.
PRICE_SCALE = 0.1
#: the smallest price level ``reward=scaled`` divides by ($/kWh).
MIN_LEVEL = 0.01
#: relative prices are clipped to this magnitude.
RELATIVE_CLIP = 10.0
SPLITS = ("train", "validation", "test")
_CALENDAR_WIDTH = {"sincos": 6, "onehot": 24 + 7 + 12}
#: the fitted forecasters, per market and observation layout (BatteryMarketEnv.train_forecaster).
_FORECASTERS: dict[tuple, RidgeForecaster] = {}
#: features of one price window in ``window_features``: rank of now, min, max, mean.
WINDOW_STATS = 4


def _dates(name: str, value: Sequence[str]) -> tuple[np.datetime64, np.datetime64]:
    if isinstance(value, str) or len(value) != 2:
        raise ValueError(
            f"{name}={value!r} is invalid: give [first, last] local dates, e.g. ['2024-01-01', '2024-12-31']"
        )
    try:
        first, last = (np.datetime64(dt.date.fromisoformat(str(v)), "D") for v in value)
    except ValueError:
        raise ValueError(
            f"{name}={list(value)!r} is invalid: write the dates as YYYY-MM-DD"
        ) from None
    if first > last:
        raise ValueError(f"{name}={list(value)!r} is invalid: the first date is after the last")
    return first, last


@functools.lru_cache(maxsize=32)
def _market_tables(series: PriceSeries, device: str) -> dict[str, torch.Tensor]:
    """The series as tensors on ``device``, shared by every env of the same data (read-only)."""
    hour, weekday, month = series.local_hour, series.weekday, series.month
    angles = [2 * np.pi * hour / 24, 2 * np.pi * weekday / 7, 2 * np.pi * (month - 1) / 12]
    sincos = np.stack([f(a) for a in angles for f in (np.sin, np.cos)], axis=-1)
    onehot = np.concatenate([np.eye(24)[hour], np.eye(7)[weekday], np.eye(12)[month - 1]], axis=-1)
    return {
        "prices": torch.tensor(series.prices, dtype=torch.float32, device=device),
        "prices64": torch.tensor(series.prices, dtype=torch.float64, device=device),
        "hour": torch.tensor(hour, dtype=torch.int64, device=device),
        "sincos": torch.tensor(sincos, dtype=torch.float32, device=device),
        "onehot": torch.tensor(onehot, dtype=torch.float32, device=device),
    }


class BatteryMarketEnv(BatteryPhysics, EngineeringEnv):
    """Batched battery arbitrage on real day-ahead prices (see the module docstring).

    The keyword arguments, with their units and allowed ranges, are :attr:`parameters` (the
    ``Args:`` below is made from it); the defaults are the signature's.
    """

    name = "battery_market"
    plant_state_keys = ("charge", "start")
    parameters = {
        "region": Param(
            doc="a shipped market: ``DE-LU`` (Germany-Luxembourg), ``ES`` (Spain), "
            "``US-CAL-CISO`` (California)",
        ),
        "prices_csv": Param(
            doc="a CSV file of your own hourly prices instead (see "
            ":mod:`~rl4eng.plants.battery_market.prices` for the formats and rules); with a "
            "``region`` other than the default ``DE-LU`` it is an error (which one is meant "
            "cannot be known)",
        ),
        "price_outliers": Param(
            doc="what is done with an outlier of ``prices_csv``, a price further than 1000 median"
            " absolute deviations (MAD, at least 0.01 $/kWh) from the file's median: "
            "``error`` (one line naming the row and the value), ``clip`` (to the median +- "
            "1000 MAD) or ``keep``. Real spikes and negative prices pass: the shipped "
            "markets' largest deviation is 72 MAD; a cell of 1e9 $/MWh is caught",
        ),
        "prices_sha256": Param(
            doc="the SHA-256 of ``prices_csv``'s bytes, which a training run records here "
            "(results.json ``env_params``, its config and checkpoint); when set, a file with "
            "other content is refused, so ``resume=`` never continues on edited prices "
            "(``evaluate checkpoint=`` judges the file as it is and names the change in "
            "``env_changed``). ``None``: not checked. The shipped markets are pinned by the "
            "rl4eng version",
        ),
        "split": Param(doc="which dates the episodes start in"),
        "days": Param(
            doc="days per episode (24 hourly steps each, from local midnight)",
            low=1,
            high=366,
        ),
        "price_info": Param(
            doc="``past`` (what a real-time operator knows) or ``day_ahead`` (also the next 24 "
            "hours of prices)",
        ),
        "price_history": Param(doc="hours of past prices observed", low=24, high=24 * 14),
        "calendar": Param(doc="calendar features as ``sincos`` angles or ``onehot`` indicators"),
        "capacity": Param(doc="battery capacity (kWh)", gt=0.0),
        "charge_rate": Param(doc="energy moved per hour (kWh)", gt=0.0),
        "efficiency": Param(doc="charge and discharge efficiency", gt=0.0, high=1.0),
        "base_load": Param(doc="house demand per hour (kWh)", low=0.0),
        "export": Param(doc="sell a discharge's surplus beyond the base load at the price"),
        "wear_cost": Param(
            doc="battery wear, $ per kWh of throughput (charge moved in or out)",
            low=0.0,
        ),
        "reward": Param(
            doc="``cost`` (minus the cost, the chapter's), ``savings`` (the $ saved against "
            "``hold``) or ``scaled`` (the savings over the episode's price level)",
        ),
        "init_soc_low": Param(
            doc="lower end of the uniform initial state of charge (fraction of capacity)",
            low=0.0,
            high=1.0,
        ),
        "init_soc_high": Param(doc="upper end of it, at least ``init_soc_low``", low=0.0, high=1.0),
        "n_charge_bins": Param(doc="charge bins of the tabular ``state``", low=2, high=1001),
        "n_price_bins": Param(doc="price-rank bins of the tabular ``state``", low=1, high=24),
        "mpc_horizon": Param(
            doc="hours the ``mpc`` baselines plan over at every step",
            low=1,
            high=24 * 14,
        ),
        "forecast_features": Param(
            doc="``past`` only: also observe the ridge forecast of the next 23 hours "
            "(``mpc_forecast``'s forecaster, fitted on the train split from the observation)",
        ),
        "window_features": Param(
            doc="also observe, for the last 24 hours and for the next ones (published in "
            "``day_ahead``, forecast with ``forecast_features``), the rank of the price now "
            "and the window's min, max and mean relative to it",
        ),
        "train_dates": Param(doc="``[first, last]`` local dates of the training split"),
        "validation_dates": Param(doc="those of the validation split (where settings are chosen)"),
        "test_dates": Param(
            doc="those of the test split (the final tables; never used to choose anything)",
        ),
    }

    def __init__(
        self,
        *,
        region: str = DEFAULT_REGION,
        prices_csv: str | None = None,
        price_outliers: Literal["error", "clip", "keep"] = "error",
        prices_sha256: str | None = None,
        split: Literal["train", "validation", "test"] = "train",
        days: int = 7,
        price_info: Literal["past", "day_ahead"] = "past",
        price_history: int = 48,
        calendar: Literal["sincos", "onehot"] = "sincos",
        capacity: float = 10.0,
        charge_rate: float = 2.0,
        efficiency: float = 0.9,
        base_load: float = 1.0,
        export: bool = False,
        wear_cost: float = 0.0,
        reward: Literal["cost", "savings", "scaled"] = "cost",
        init_soc_low: float = 0.2,
        init_soc_high: float = 0.8,
        n_charge_bins: int = 11,
        n_price_bins: int = 4,
        mpc_horizon: int = 24,
        forecast_features: bool = False,
        window_features: bool = False,
        train_dates: Sequence[str] = ("2020-01-01", "2022-12-31"),
        validation_dates: Sequence[str] = ("2023-01-01", "2023-12-31"),
        test_dates: Sequence[str] = ("2024-01-01", "2024-12-31"),
        **kwargs,
    ) -> None:
        params = {k: v for k, v in locals().items() if k not in ("self", "kwargs", "__class__")}
        params["train_dates"] = list(train_dates)
        params["validation_dates"] = list(validation_dates)
        params["test_dates"] = list(test_dates)
        self.check_parameters(params)
        # Rules between parameters (each one alone is checked by the table).
        check_range("init_soc_high", init_soc_high, init_soc_low, 1.0)
        windows = _split_windows(train_dates, validation_dates, test_dates)
        self.region = region
        self.prices_csv = prices_csv
        self.split = split
        self.days = int(days)
        self.hours = 24 * self.days
        self.max_steps = self.hours
        self.price_info = price_info
        self.price_history = int(price_history)
        self.calendar = calendar
        self.capacity = float(capacity)
        self.charge_rate = float(charge_rate)
        self.efficiency = float(efficiency)
        self.base_load = float(base_load)
        self.export = bool(export)
        self.wear_cost = float(wear_cost)
        self.reward = reward
        self.init_soc_low = float(init_soc_low)
        self.init_soc_high = float(init_soc_high)
        self.n_charge_bins = int(n_charge_bins)
        self.n_price_bins = int(n_price_bins)
        self.mpc_horizon = int(mpc_horizon)
        self.forecast_features = bool(forecast_features)
        self.window_features = bool(window_features)
        if self.forecast_features and price_info != "past":
            raise ValueError(
                "forecast_features=true is for price_info=past: with day_ahead the next 24 hours "
                "are known; drop forecast_features"
            )
        self.split_dates = windows
        self.price_outliers = price_outliers
        self.series = _load_series(region, prices_csv, price_outliers, prices_sha256, params)
        #: the SHA-256 of prices_csv's bytes (None: a shipped market).
        self.prices_sha256 = params["prices_sha256"]
        #: where the prices come from, for tables and figures.
        self.market = self.prices_csv or self.region
        super().__init__(params=params, **kwargs)
        self._allocate()

    def _allocate(self) -> None:
        """The env's tensors: the market's tables, the split's starts and the plant state."""
        tables = _market_tables(self.series, str(self.device))
        self.series_prices = tables["prices"]
        self.series_prices64 = tables["prices64"]
        self.series_hour = tables["hour"]
        self.series_calendar = tables[self.calendar]
        #: indices into the series of every hour an episode of the split may start at.
        self.starts = torch.as_tensor(self._valid_starts(self.split), device=self.device)
        past_mean = torch.nn.functional.avg_pool1d(
            self.series_prices.abs().view(1, 1, -1), self.price_history, stride=1
        ).view(-1)
        #: per series hour: the mean |price| of the price_history hours before it (see
        #: episode_scale); 1 where there is no such history (no episode starts there).
        self._episode_scales = torch.ones_like(self.series_prices)
        self._episode_scales[self.price_history :] = past_mean[:-1].clamp(min=MIN_LEVEL)
        self.charge = torch.zeros(self.batch_size, device=self.device)
        self.start = torch.zeros(self.batch_size, dtype=torch.int64, device=self.device)
        past = torch.arange(0, -self.price_history - 1, -1, device=self.device)
        ahead = torch.arange(1, DAY_AHEAD_HOURS + 1, device=self.device)
        #: offsets from the current hour of the prices the observation reads: now, then the
        #: history (most recent first), then (day_ahead) the next 24 hours.
        self._offsets = torch.cat([past, ahead]) if self.day_ahead else past
        #: the ridge forecast the observation shows (forecast_features), fitted on train.
        self.forecaster = self.train_forecaster() if self.forecast_features else None

    # ------------------------------------------------------------------ data and splits
    @property
    def day_ahead(self) -> bool:
        """True when the policy sees the next 24 hours of prices."""
        return self.price_info == "day_ahead"

    def split_window(self, split: str) -> tuple[int, int]:
        """The first and last series index of ``split``'s dates (``(0, -1)``: none)."""
        first, last = self.split_dates[split]
        dates = self.series.local_dates
        inside = np.flatnonzero((dates >= first) & (dates <= last))
        if inside.size == 0:
            return (0, -1)
        return int(inside[0]), int(inside[-1])

    def _valid_starts(self, split: str) -> np.ndarray:
        """Series indices of the local midnights an episode of ``split`` may start at."""
        dates = self.series.local_dates
        n = len(dates)
        first, last = self.split_dates[split]
        new_day = np.ones(n, dtype=bool)
        new_day[1:] = dates[1:] != dates[:-1]
        index = np.arange(n)
        end = index + self.hours + DAY_AHEAD_HOURS  # the last hour the episode shows
        ok = new_day & (index >= self.price_history) & (end < n)
        ok &= (dates >= first) & (dates <= last)
        ok[ok] &= dates[end[ok]] <= last
        starts = np.flatnonzero(ok)
        if starts.size == 0:
            covered = f"{dates[0]}..{dates[-1]}" if n else "no dates"
            raise ValueError(
                f"split={split!r} has no {self.days}-day episode in {self.series.source}: its "
                f"dates {first}..{last} need {self.days} days plus 1 day of prices after them and "
                f"{self.price_history} h before (the data covers {covered}): give {split}_dates "
                "inside the data, fewer days, or a longer file"
            )
        return starts

    def split_copy(
        self, split: str, *, batch_size: int = 1, seed: int = 0, **changes
    ) -> BatteryMarketEnv:
        """The same plant on another split (the tuned baselines tune on ``train``).

        ``changes``: other parameters to change (e.g. ``forecast_features=False``).
        """
        return type(self)(
            **{**self.params, "split": split, **changes},
            batch_size=batch_size,
            device=self.device,
            seed=seed,
            check_actions=self.check_actions,
        )

    def train_forecaster(self) -> RidgeForecaster:
        """The ridge forecast of the next 23 hours fitted on this market's train split.

        What ``mpc_forecast`` plans on and ``forecast_features`` shows: fitted once per market,
        price history, calendar and train dates, on the ``past`` observation's price and
        calendar part.
        """
        key = (
            self.series,
            self.price_history,
            self.calendar,
            tuple(self.params["train_dates"]),
            str(self.device),
        )
        if key not in _FORECASTERS:
            train = self.split_copy(
                "train", price_info="past", forecast_features=False, window_features=False
            )
            if len(_FORECASTERS) >= 16:
                _FORECASTERS.pop(next(iter(_FORECASTERS)))
            _FORECASTERS[key] = fit_ridge(train)
        return _FORECASTERS[key]

    # ------------------------------------------------------------------ specs
    @property
    def n_base_features(self) -> int:
        """Length of the observation's price and calendar part (what the forecaster reads)."""
        prices = 1 + self.price_history + (DAY_AHEAD_HOURS if self.day_ahead else 0)
        return prices + 2 + _CALENDAR_WIDTH[self.calendar]

    @property
    def n_extra_features(self) -> int:
        """Length of the optional features after the charge and the hours left."""
        n = FORECAST_HOURS if self.forecast_features else 0
        if self.window_features:
            n += WINDOW_STATS * (2 if self.day_ahead or self.forecast_features else 1)
        return n

    @property
    def n_observations(self) -> int:
        """Length of the ``observation`` vector."""
        return self.n_base_features + 2 + self.n_extra_features

    def _make_specs(self) -> None:
        b = self.batch_size
        n_states = 2 * 24 * self.n_price_bins * self.n_charge_bins
        spec = {
            "observation": Unbounded((*b, self.n_observations), device=self.device),
            "state": Categorical(n_states, shape=b, device=self.device),
            "charge": Bounded(0.0, self.capacity, (*b, 1), device=self.device),
            "price": Unbounded((*b, 1), device=self.device),
            "price_history": Unbounded((*b, self.price_history), device=self.device),
            "hour_of_day": Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            "step_count": Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            "episode_start": Unbounded((*b, 1), dtype=torch.int64, device=self.device),
        }
        if self.day_ahead:
            spec["price_ahead"] = Unbounded((*b, DAY_AHEAD_HOURS), device=self.device)
        self.observation_spec = Composite(**spec, shape=b, device=self.device)
        self.action_spec = Categorical(3, shape=b, device=self.device)
        self.reward_spec = Unbounded((*b, 1), device=self.device)

    # ------------------------------------------------------------------ physics
    def _init_state(self, mask: torch.Tensor | None) -> None:
        charge = self._uniform(self.init_soc_low, self.init_soc_high) * self.capacity
        pick = torch.randint(
            self.starts.numel(), self.batch_size, generator=self.rng, device=self.device
        )
        start = self.starts[pick]
        if mask is None:
            self.charge, self.start = charge, start
        else:
            self.charge = torch.where(mask, charge, self.charge)
            self.start = torch.where(mask, start, self.start)

    def _advance(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = self._check_discrete_action(action.reshape(self.batch_size), 3)
        price = self.series_prices[self.start + self.step_count]
        charge, grid = self.dynamics(self.charge, action)
        # savings and scaled: minus the base load's cost too, which no action changes
        bought = grid if self.reward == "cost" else grid - self.base_load
        reward = -price * bought
        if self.wear_cost:
            reward = reward - self.wear_cost * (charge - self.charge).abs()
        if self.reward == "scaled":  # one factor per episode: its optimal schedule is unchanged
            reward = reward / self.episode_scale()
        self.charge = charge
        # The episode is the whole problem (its cost), so its end is terminal.
        return reward, self.step_count >= self.hours - 1

    def episode_scale(self, start: torch.Tensor | None = None) -> torch.Tensor:
        """The price level ($/kWh) ``reward=scaled`` divides each episode's rewards by.

        The mean absolute price of the ``price_history`` hours before the episode's start (known
        when it starts), at least ``MIN_LEVEL``; one factor per episode, so the episode's optimal
        schedule does not change, while cheap and dear years weigh alike in training.
        """
        start = self.start if start is None else start
        return self._episode_scales[start]

    # ------------------------------------------------------------------ what the policy sees
    def price_window(self, index: torch.Tensor) -> torch.Tensor:
        """Prices ($/kWh) at ``index + offsets``: now, the history, then (day_ahead) the next 24 h."""
        return self.series_prices[index.unsqueeze(-1) + self._offsets]

    def features(self, index: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
        """The price and calendar part of the observation for series hours ``index``.

        Args:
            index: series indices of the current hours, any shape.
            window: :meth:`price_window` of them.

        Returns:
            ``(*index.shape, n_observations - 2)``: all but the charge and the hours left.
        """
        recent = window[..., : self.price_history]  # now and the history up to price_history
        level = recent.mean(-1, keepdim=True)
        spread = recent.std(-1, keepdim=True).clamp(min=MIN_SPREAD)
        relative = ((window - level) / spread).clamp(-RELATIVE_CLIP, RELATIVE_CLIP)
        return torch.cat(
            [
                relative,
                level / PRICE_SCALE,
                spread / PRICE_SCALE,
                self.series_calendar[index],
            ],
            dim=-1,
        )

    def extra_features(
        self, index: torch.Tensor, window: torch.Tensor, base: torch.Tensor
    ) -> torch.Tensor:
        """The optional features (``forecast_features``, ``window_features``), ``(..., n)``.

        Args:
            index: series indices of the current hours.
            window: :meth:`price_window` of them.
            base: :meth:`features` of them.
        """
        del index  # everything here is a function of what the observation already shows
        parts = []
        relative = base[..., : window.shape[-1]]
        now = relative[..., :1]
        windows = [relative[..., :DAY_AHEAD_HOURS]]  # now and the last 23 hours
        if self.day_ahead:
            windows.append(torch.cat([now, relative[..., self.price_history + 1 :]], dim=-1))
        if self.forecast_features:
            flat = base.reshape(-1, base.shape[-1])
            forecast = self.forecaster.relative(flat).to(base.dtype)
            forecast = forecast.reshape(*base.shape[:-1], FORECAST_HOURS)
            forecast = forecast.clamp(-RELATIVE_CLIP, RELATIVE_CLIP)
            parts.append(forecast)
            windows.append(torch.cat([now, forecast], dim=-1))
        if self.window_features:
            for prices in windows:
                rank = (prices[..., 1:] < now).to(base.dtype).mean(-1, keepdim=True)
                parts += [
                    rank,
                    prices.min(-1, keepdim=True).values - now,
                    prices.max(-1, keepdim=True).values - now,
                    prices.mean(-1, keepdim=True) - now,
                ]
        return torch.cat(parts, dim=-1)

    def price_bin(self, window: torch.Tensor) -> torch.Tensor:
        """Rank of the price now among 24 prices (past 24 h or next 24 h), in ``n_price_bins``."""
        now = window[..., :1]
        if self.day_ahead:
            others = window[..., self.price_history + 1 : self.price_history + DAY_AHEAD_HOURS]
        else:
            others = window[..., 1:DAY_AHEAD_HOURS]
        rank = (others < now).sum(-1)  # 0..23 of the 24 prices (now included)
        return rank * self.n_price_bins // DAY_AHEAD_HOURS

    def _observe(self) -> dict[str, torch.Tensor]:
        step = self.step_count
        index = self.start + step
        window = self.price_window(index)
        soc = (self.charge / self.capacity).unsqueeze(-1)
        left = ((self.hours - step).to(soc.dtype) / self.hours).unsqueeze(-1)
        base = self.features(index, window)
        parts = [base, soc, left]
        if self.n_extra_features:
            parts.append(self.extra_features(index, window, base))
        observation = torch.cat(parts, dim=-1)
        hour = self.series_hour[index]
        last_day = (step >= self.hours - 24).long()
        state = ((last_day * 24 + hour) * self.n_price_bins + self.price_bin(window)) * (
            self.n_charge_bins
        ) + self.charge_bin(self.charge)
        out = {
            "observation": observation,
            "state": state,
            "charge": self.charge.unsqueeze(-1).clone(),
            "price": window[..., :1].clone(),
            "price_history": window[..., 1 : self.price_history + 1].clone(),
            "hour_of_day": hour.unsqueeze(-1),
            "step_count": step.unsqueeze(-1).clone(),
            "episode_start": self.start.unsqueeze(-1).clone(),
        }
        if self.day_ahead:
            out["price_ahead"] = window[..., self.price_history + 1 :].clone()
        return out

    # ------------------------------------------------------------------ metrics
    def episode_metrics(self, trajectory, alive):
        """Per episode, per week: cost ($), throughput (kWh), full cycles; and the final charge.

        Weekly figures scale the episode's by ``7 / days``. A policy that writes its price
        forecast (``price_forecast``: the next hours, $/kWh) also gets ``forecast_mae``, its mean
        absolute error in $/MWh over the episode's hours.
        """
        per_week = 7.0 / self.days
        before, after = trajectory["charge"][..., 0], trajectory["next", "charge"][..., 0]
        # The cost from the physics, whatever the reward counts: grid energy at the price.
        _, grid = self.dynamics(before, trajectory["action"].reshape(before.shape))
        hourly = trajectory["price"][..., 0] * grid + self.wear_cost * (after - before).abs()
        cost = (hourly * alive).sum(-1)
        charge = torch.cat([before[..., :1], after], dim=-1)
        moved = (charge[..., 1:] - charge[..., :-1]).abs() * alive
        throughput = moved.sum(-1)
        metrics = {
            "weekly_cost": cost * per_week,
            "energy_throughput": throughput * per_week,
            "full_cycles": throughput * per_week / (2 * self.capacity),
            "final_charge": charge[..., -1],
        }
        if "price_forecast" in trajectory:
            forecast = trajectory["price_forecast"].to(torch.float64)
            horizon = forecast.shape[-1]
            index = trajectory["episode_start"] + trajectory["step_count"]  # (..., T, 1)
            ahead = index + torch.arange(1, horizon + 1, device=index.device)
            actual = self.series_prices64[ahead.clamp(max=self.series_prices64.numel() - 1)]
            error = (forecast - actual).abs().mean(-1) * 1000.0  # $/MWh
            metrics["forecast_mae"] = (error * alive).sum(-1) / alive.sum(-1).clamp(min=1)
        return metrics

    def describe_split(self) -> str:
        """The split as a phrase: ``test split (2024-01-01..2024-12-31) of DE-LU``."""
        first, last = self.split_dates[self.split]
        return f"{self.split} split ({first}..{last}) of {self.market}"


def _split_windows(
    train_dates: Sequence[str], validation_dates: Sequence[str], test_dates: Sequence[str]
) -> dict[str, tuple]:
    """The first and last day of each split, checked to be disjoint."""
    windows = {
        "train": _dates("train_dates", train_dates),
        "validation": _dates("validation_dates", validation_dates),
        "test": _dates("test_dates", test_dates),
    }
    names = list(windows)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            (a0, a1), (b0, b1) = windows[a], windows[b]
            if a0 <= b1 and b0 <= a1:
                raise ValueError(
                    f"{a}_dates and {b}_dates overlap ({a0}..{a1}, {b0}..{b1}): held-out "
                    "splits must not share days; give disjoint date ranges"
                )
    return windows


def _load_series(
    region: str,
    prices_csv: str | None,
    price_outliers: str,
    prices_sha256: str | None,
    params: dict,
) -> PriceSeries:
    """The prices of ``prices_csv`` (its content hash checked against ``prices_sha256`` and put
    into ``params``) or of the shipped ``region``."""
    if prices_csv and region != DEFAULT_REGION:
        raise ConfigError(
            f"prices_csv={prices_csv} and region={region} name two sources of prices: give "
            f"one (env.prices_csv=null to use the shipped {region}, or drop env.region to "
            "use the file)"
        )
    if prices_csv:
        try:
            series = load_prices_csv(prices_csv, price_outliers=price_outliers)
        except ConfigError as exc:
            raise ConfigError(f"prices_csv: {exc}") from None
        if prices_sha256 is not None and prices_sha256 != series.sha256:
            raise ConfigError(
                f"prices_csv: {series.source} has changed: its sha256 is now "
                f"{series.sha256}, but prices_sha256={prices_sha256} was recorded (by "
                "the run that trained on it): put the recorded file back, or train afresh "
                "on this one"
            )
        # Recorded with the env's parameters: a copy of this env (and a run's record of it)
        # reads the same bytes or fails.
        params["prices_sha256"] = series.sha256
        return series
    elif prices_sha256 is not None:
        raise ConfigError(
            f"prices_sha256={prices_sha256} pins the content of prices_csv, but no "
            "prices_csv is given: give the file, or drop prices_sha256"
        )
    else:
        if region not in REGIONS:
            raise ValueError(
                f"region={region!r} is not shipped: choose one of {', '.join(REGIONS)}, or "
                "give your own file with prices_csv=PATH"
            )
        return load_region(region)
