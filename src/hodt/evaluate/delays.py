"""Packet-delay statistics, and the per-packet delays saved beside a report."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hodt.envs.traffic import PacketDelays
from hodt.files import atomic_path


def delay_stats(delays: PacketDelays) -> dict:
    """Mean, 90th and 99th percentile delay (ms) over every packet, pooled: an undelivered packet
    counts at its age when the episode ends, a lower bound on its delay (docs/model.md). The
    paper's statistic, the mean over delivered packets only, is ``delivered_mean_ms``."""
    every = delays.all_s()[0].double() * 1e3
    delivered = delays.delay_s.double() * 1e3
    counts = {"delivered": int(delivered.numel()), "undelivered": int(delays.undelivered.sum())}
    if every.numel() == 0:  # no packet arrived: no delay to report (null in JSON, never NaN)
        return {"mean_ms": None, "p90_ms": None, "p99_ms": None, "delivered_mean_ms": None, **counts}
    quantiles = torch.quantile(every.cpu(), torch.tensor([0.9, 0.99], dtype=torch.float64))
    return {
        "mean_ms": float(every.mean()),
        "p90_ms": float(quantiles[0]),
        "p99_ms": float(quantiles[1]),
        "delivered_mean_ms": float(delivered.mean()) if delivered.numel() else None,
        **counts,
    }


def per_episode_ms(delays: PacketDelays, episodes: int) -> list[float | None]:
    """Each episode's mean delay (ms) over every packet (undelivered ones at their age at the end);
    None only for an episode where no packet arrived."""
    seconds, episode = delays.all_s()
    totals = torch.zeros(episodes, dtype=torch.float64).index_add_(0, episode.cpu(), seconds.double().cpu())
    counts = torch.bincount(episode.cpu(), minlength=episodes)
    pairs = zip(totals.tolist(), counts.tolist(), strict=True)
    return [float(1e3 * total / count) if count else None for total, count in pairs]


def packet_ms(delays: PacketDelays):
    """Every packet's delay (ms) as a NumPy array, undelivered ones at their age at the end."""
    return (delays.all_s()[0].double() * 1e3).cpu().numpy()


def save_delays(delays_ms: dict[str, np.ndarray], path: Path) -> None:
    """Per-packet delays (ms) of several methods in one .npz (plain arrays, no pickle)."""
    with atomic_path(Path(path)) as tmp:
        np.savez_compressed(
            tmp, **{name: np.asarray(values, dtype=np.float64) for name, values in delays_ms.items()}
        )


def load_delays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}
