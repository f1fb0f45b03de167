"""Rule-based battery baselines: never use the battery, or a price-threshold rule.

From the chapter (section "Example 3: Battery Energy Management"):

* **hold** ("naive strategy"): always action 1 (HOLD); the daily cost is the sum of the prices
  times the base load, $1.99 with the chapter's profile. It is the battery's reference policy.
* **rule** ("simple rule strategy"): charge when the price now is below $0.06/kWh, discharge
  when it is above $0.10/kWh, hold otherwise.

The tuned rule (same form, thresholds found by :func:`rl4eng.plants.battery.tuning.tune_rule`) is
built by :func:`rl4eng.plants.battery.tuning.tuned_rule`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rl4eng.plants.battery.env import CHARGE, DISCHARGE, HOLD
from rl4eng.policy import FixedPolicy

__all__ = ["CHAPTER_THRESHOLDS", "HoldPolicy", "RulePolicy", "rule_action"]

#: the chapter's thresholds ``(low, high)`` in $/kWh.
CHAPTER_THRESHOLDS = (0.06, 0.10)

Threshold = float | torch.Tensor


def rule_action(price: torch.Tensor, low: Threshold, high: Threshold) -> torch.Tensor:
    """The threshold rule: charge if ``price < low``, else discharge if ``price > high``, else hold.

    The only copy of the rule: :class:`RulePolicy` and the batched threshold search call it. As in
    the chapter, the charge test comes first, so it wins when ``low > high``.

    Args:
        price: price now in $/kWh, any shape.
        low: charge threshold ($/kWh), a float or a tensor broadcastable to ``price``.
        high: discharge threshold ($/kWh), likewise.

    Returns:
        int64 actions (0 charge, 1 hold, 2 discharge), the broadcast shape.
    """
    charge = torch.full_like(price, CHARGE, dtype=torch.int64)
    discharge = torch.full_like(charge, DISCHARGE)
    hold = torch.full_like(charge, HOLD)
    return torch.where(price < low, charge, torch.where(price > high, discharge, hold))


class HoldPolicy(FixedPolicy):
    """Never use the battery: action 1 (HOLD) for every plant, int64 ``(*batch,)``."""

    def __init__(self) -> None:
        super().__init__(["price"])

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """HOLD for every plant of ``tensordict``."""
        return torch.full(tensordict.batch_size, HOLD, dtype=torch.int64, device=tensordict.device)


class RulePolicy(FixedPolicy):
    """The price-threshold rule on the ``"price"`` key (price now, $/kWh).

    Args:
        low: charge below this price ($/kWh); a float, or a tensor of the batch shape for one
            threshold per plant.
        high: discharge above this price ($/kWh); float or per-plant tensor.

    Attributes:
        low, high: the thresholds as given.
    """

    def __init__(
        self, low: Threshold = CHAPTER_THRESHOLDS[0], high: Threshold = CHAPTER_THRESHOLDS[1]
    ) -> None:
        super().__init__(["price"])
        self.low, self.high = low, high

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The rule's action for every plant, int64 ``(*batch,)``."""
        return rule_action(tensordict.get("price")[..., 0], self.low, self.high)

    def extra_repr(self) -> str:
        def show(t: Threshold) -> str:
            return f"{t:.4g}" if isinstance(t, float) else f"tensor{tuple(t.shape)}"

        return f"low={show(self.low)}, high={show(self.high)}"
