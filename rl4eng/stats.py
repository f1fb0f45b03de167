"""Statistics of paired comparisons: bootstrap confidence intervals and win probabilities.

Every interval here is a percentile bootstrap with a fixed generator, so the same data always give
the same interval. Paired quantities (a score, a difference between two policies) resample the
*episodes* jointly, keeping the pairing of the shared evaluation starts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

__all__ = [
    "bootstrap_ci",
    "interquartile_mean",
    "paired_win_probability",
    "score",
    "win_outcomes",
]


def score(value, reference, optimum):
    """The score ``(value - reference) / (optimum - reference)``: 0 = reference, 1 = optimum.

    The one copy of the formula. Elementwise on arrays (a bootstrap passes one mean per
    resample); for plain numbers ``None`` when the optimum does no better than the reference.
    """
    gap = optimum - reference
    if np.ndim(gap) == 0:
        if not abs(float(gap)) > 1e-12:
            return None
        return (float(value) - float(reference)) / float(gap)
    return (value - reference) / gap


def _mean(x: np.ndarray) -> np.ndarray:
    return x.mean(axis=-1)


def bootstrap_ci(
    samples: Sequence[float] | np.ndarray | tuple[np.ndarray, ...],
    statistic: Callable[..., np.ndarray] = _mean,
    *,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic``.

    Args:
        samples: one array of observations, or a tuple of equally long arrays resampled jointly
            (paired data); ``statistic`` then receives one resampled array per input.
        statistic: *vectorised* function of the resampled arrays, each of shape
            ``(resamples, n)``, returning one value per resample (default: the mean).
        confidence: coverage of the interval.
        resamples: bootstrap resamples.
        seed: seed of the resampling generator.

    Returns:
        ``(low, high)``; ``(value, value)`` when there is a single observation.
    """
    paired = isinstance(samples, tuple)
    arrays = [np.asarray(s, dtype=np.float64) for s in (samples if paired else (samples,))]
    n = len(arrays[0])
    if n == 0:
        raise ValueError("bootstrap_ci needs at least one observation")
    if n == 1:
        value = float(np.asarray(statistic(*(a[None, :] for a in arrays))).reshape(-1)[0])
        return value, value
    rng = np.random.default_rng(seed)
    index = rng.integers(0, n, size=(resamples, n))
    values = np.asarray(statistic(*(a[index] for a in arrays)))
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(values, [alpha, 1.0 - alpha])
    return float(low), float(high)


def interquartile_mean(values: Sequence[float] | np.ndarray) -> float:
    """Mean of the middle 50% of ``values`` (the IQM of Agarwal et al., 2021)."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    n = len(x)
    if n == 0:
        raise ValueError("interquartile_mean needs at least one value")
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(x[lo:hi].mean()) if hi > lo else float(x.mean())


def win_outcomes(a: Sequence[float], b: Sequence[float], *, tol: float = 1e-9) -> np.ndarray:
    """Per pair, 1 where ``a`` beats ``b``, 0.5 for a tie (within ``tol``), 0 where it loses."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired samples need equal shapes, got {a.shape} and {b.shape}")
    diff = a - b
    return (diff > tol) + 0.5 * (np.abs(diff) <= tol)


def paired_win_probability(a: Sequence[float], b: Sequence[float], *, tol: float = 1e-9) -> float:
    """P(a > b) on paired samples, ties counting one half."""
    return float(np.mean(win_outcomes(a, b, tol=tol)))
