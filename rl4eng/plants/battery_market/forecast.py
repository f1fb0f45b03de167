"""The ridge forecast of the next 23 hours, fitted on the train split (``mpc_forecast``'s).

A leaf of the plant: the env (its optional ``forecast_features``), the ``mpc_forecast`` baseline
and the tuning all use this one model. The penalty is chosen on the last third of the train
split's hours (in time order), then the model is refitted on all of them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["ALPHAS", "FORECAST_HOURS", "MIN_SPREAD", "RidgeForecaster", "fit_ridge"]

#: hours of forecast a policy writes as ``price_forecast`` (hours t+1 .. t+23).
FORECAST_HOURS = 23
#: the smallest price spread the relative prices are divided by ($/kWh).
MIN_SPREAD = 1e-3
#: ridge penalties tried (on standardised features).
ALPHAS = (0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)


def _known_past(tensordict: TensorDictBase) -> torch.Tensor:
    """The prices of hours ``t - H .. t`` ($/kWh), oldest first."""
    history = tensordict.get("price_history")  # most recent first
    return torch.cat([history.flip(-1), tensordict.get("price")], dim=-1)


def _repeat_daily(series: torch.Tensor, horizon: int) -> torch.Tensor:
    """Hours ``t .. t + horizon - 1`` from hours ``t .. t + 23``, the last day repeated."""
    known = series.shape[-1] - 1
    offsets = []
    for k in range(horizon):
        j = k
        while j > known:
            j -= 24
        offsets.append(j)
    return series.index_select(-1, torch.tensor(offsets, device=series.device))


class RidgeForecaster:
    """A linear forecast of the next 23 hours from the agent's observation (fitted by ridge).

    The targets are the next hours' prices relative to the recent level, ``(price[t+k] - m) /
    s`` (``m``, ``s`` the mean and spread of the last ``price_history`` hours, as in the
    observation), so that one model serves cheap and dear years alike; the forecast is ``m + s
    * (features @ weights + bias)``.

    Args:
        weights: ``(features, 23)`` on standardised features.
        bias: ``(23,)``.
        mean: the features' means in the standardisation, ``(features,)``.
        scale: the features' scales in the standardisation, ``(features,)``.
        price_history: the env's ``price_history``.
        alpha: the ridge penalty chosen.
        holdout_mae: its mean absolute error on the held-out end of the train split ($/MWh).
    """

    def __init__(
        self,
        weights: torch.Tensor,
        bias: torch.Tensor,
        mean: torch.Tensor,
        scale: torch.Tensor,
        *,
        price_history: int,
        alpha: float,
        holdout_mae: float,
    ) -> None:
        self.weights, self.bias, self.mean, self.scale = weights, bias, mean, scale
        self.price_history = int(price_history)
        self.alpha = float(alpha)
        self.holdout_mae = float(holdout_mae)

    @property
    def n_features(self) -> int:
        """Features the forecast reads: the observation's price and calendar part."""
        return int(self.weights.shape[0])

    def relative(self, features: torch.Tensor) -> torch.Tensor:
        """The forecast relative to the recent level, ``(price[t+k] - m) / s``: ``(N, 23)``."""
        z = (features.to(torch.float64) - self.mean) / self.scale
        return z @ self.weights + self.bias

    def predict(self, features: torch.Tensor, recent: torch.Tensor) -> torch.Tensor:
        """Forecast ($/kWh, ``(N, 23)``) from the observation's price and calendar part.

        Args:
            features: ``(N, F)`` the observation's price and calendar part (its first ``F``
                entries: all but the charge, the hours left and any optional features).
            recent: ``(N, price_history)`` the prices ($/kWh) of the last hours, now included.
        """
        level = recent.mean(-1, keepdim=True).to(torch.float64)
        spread = recent.std(-1, keepdim=True).to(torch.float64).clamp(min=MIN_SPREAD)
        return level + spread * self.relative(features)

    def __call__(self, tensordict: TensorDictBase, horizon: int) -> torch.Tensor:
        """The price now, the ridge forecast of the next 23 hours, then that day repeated."""
        observation = tensordict.get("observation")
        batch = observation.shape[:-1]
        # the price and calendar part comes first in every observation layout
        features = observation.reshape(-1, observation.shape[-1])[:, : self.n_features]
        known = _known_past(tensordict)
        known = known.reshape(-1, known.shape[-1]).to(torch.float64)
        recent = known[:, -self.price_history :]
        predicted = self.predict(features, recent)
        series = torch.cat([known[:, -1:], predicted], dim=-1)  # hours t .. t + 23
        return _repeat_daily(series, horizon).reshape(*batch, horizon)


def _ridge(z: torch.Tensor, y: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    y_mean = y.mean(0)
    gram = z.T @ z + alpha * torch.eye(z.shape[1], dtype=z.dtype, device=z.device)
    weights = torch.linalg.solve(gram, z.T @ (y - y_mean))
    return weights, y_mean


def fit_ridge(train) -> RidgeForecaster:
    """The ridge forecast of the next 23 hours, fitted on every hour of ``train``'s train split.

    The features are what the agent observes at that hour (the observation's price and calendar
    part), so the forecaster sees exactly what the agent sees.

    Args:
        train: a :class:`~rl4eng.plants.battery_market.env.BatteryMarketEnv` (any split: only
            the hours of its train dates are read).
    """
    if train.day_ahead:
        raise ValueError("the ridge forecaster is for price_info=past (day_ahead knows 24 h)")
    first, last = train.split_window("train")
    index = torch.arange(
        max(first, train.price_history), last - FORECAST_HOURS + 1, device=train.device
    )
    window = train.price_window(index)
    features = train.features(index, window).to(torch.float64)
    recent = window[:, : train.price_history].to(torch.float64)
    level = recent.mean(-1, keepdim=True)
    spread = recent.std(-1, keepdim=True).clamp(min=MIN_SPREAD)
    ahead = train.series_prices64[index.unsqueeze(-1) + torch.arange(1, FORECAST_HOURS + 1)]
    target = (ahead - level) / spread
    mean, scale = features.mean(0), features.std(0).clamp(min=1e-6)
    z = (features - mean) / scale

    # The penalty: fitted on the first two thirds of the hours, judged on the last third.
    cut = (2 * index.numel()) // 3
    errors = []
    for alpha in ALPHAS:
        weights, bias = _ridge(z[:cut], target[:cut], alpha)
        predicted = level[cut:] + spread[cut:] * (z[cut:] @ weights + bias)
        errors.append(float((predicted - ahead[cut:]).abs().mean()) * 1000.0)
    best = min(range(len(ALPHAS)), key=errors.__getitem__)
    weights, bias = _ridge(z, target, ALPHAS[best])
    return RidgeForecaster(
        weights,
        bias,
        mean,
        scale,
        price_history=train.price_history,
        alpha=ALPHAS[best],
        holdout_mae=errors[best],
    )
