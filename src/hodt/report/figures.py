"""Figures written next to the numbers they show."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=150, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)


def delay_distribution(
    delays_ms: dict[str, np.ndarray], path: Path, *, complementary: bool, title: str
) -> None:
    """CCDF (log-log, the tail) or CDF (linear) of per-packet delays, one curve per method."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, values in delays_ms.items():
        values = np.sort(np.asarray(values, dtype=float))
        if values.size == 0:
            continue
        rank = np.arange(1, values.size + 1) / values.size
        if complementary:
            ax.step(values, 1.0 - rank + 1.0 / values.size, where="post", label=name)
        else:
            ax.step(values, rank, where="post", label=name)
    ax.set_xlabel("packet delay (ms)")
    if complementary:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylabel("P(delay > x)")
    else:
        ax.set_ylabel("P(delay <= x)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)
