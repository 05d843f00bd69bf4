"""Classical baselines. ``wmmse`` is the public batched solver."""

from hodt.baselines.policy import GlobalPolicy, LocalPolicy, act
from hodt.baselines.wmmse import quantize_power, weighted_sum_rate, wmmse

__all__ = ["GlobalPolicy", "LocalPolicy", "act", "quantize_power", "weighted_sum_rate", "wmmse"]
