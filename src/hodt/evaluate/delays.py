"""Packet-delay statistics, and the per-packet delays saved beside a report."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hodt.envs.traffic import PacketDelays
from hodt.files import atomic_path


def delay_stats(delays: PacketDelays) -> dict:
    """Mean, 90th and 99th percentile delay (ms) over all delivered packets, pooled."""
    ms = delays.delay_s.double() * 1e3
    if ms.numel() == 0:  # nothing delivered: no delay to report (null in JSON, never NaN)
        return {
            "mean_ms": None,
            "p90_ms": None,
            "p99_ms": None,
            "delivered": 0,
            "undelivered": int(delays.undelivered.sum()),
        }
    quantiles = torch.quantile(ms.cpu(), torch.tensor([0.9, 0.99], dtype=torch.float64))
    return {
        "mean_ms": float(ms.mean()),
        "p90_ms": float(quantiles[0]),
        "p99_ms": float(quantiles[1]),
        "delivered": int(ms.numel()),
        "undelivered": int(delays.undelivered.sum()),
    }


def save_delays(delays_ms: dict[str, np.ndarray], path: Path) -> None:
    """Per-packet delays (ms) of several methods in one .npz (plain arrays, no pickle)."""
    with atomic_path(Path(path)) as tmp:
        np.savez_compressed(
            tmp, **{name: np.asarray(values, dtype=np.float64) for name, values in delays_ms.items()}
        )


def load_delays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}
