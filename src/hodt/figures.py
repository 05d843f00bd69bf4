"""Figures written next to the numbers they show."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hodt.files import atomic_path  # noqa: E402


def save_figure(fig, path: Path) -> None:
    """Write atomically (a reader never sees a half-written figure) and close the figure."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=150, bbox_inches="tight")
    finally:
        plt.close(fig)


def delay_distribution(
    delays_ms: dict[str, np.ndarray], path: Path, *, complementary: bool, title: str
) -> None:
    """CCDF (log-log, the tail) or CDF (linear) of per-packet delays, one curve per method."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    styles = ("-", "--", "-.", ":")  # curves that coincide (e.g. ITLinQ and full power) stay visible
    for index, (name, values) in enumerate(delays_ms.items()):
        values = np.sort(np.asarray(values, dtype=float))
        if values.size == 0:
            continue
        rank = np.arange(1, values.size + 1) / values.size
        if complementary:
            y = 1.0 - rank + 1.0 / values.size
        else:
            y = rank
        ax.step(values, y, where="post", label=name, linestyle=styles[index % len(styles)],
                linewidth=1.6 if index < len(styles) else 1.0)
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
    save_figure(fig, path)


def beam_deployment(config, seed: int, path: Path) -> None:
    """The ring: APs, sectors, the beam codebook of one AP, the user region and a sample drop."""
    import math

    from hodt.envs.beam import BeamEnv, beam_centers_deg, placement_bounds

    env = BeamEnv(config, "evaluation", seed, [0])
    env.reset()
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    (angle_low, angle_high), (dist_low, dist_high) = placement_bounds(config)
    half = config.sector_width_deg / 2
    for k in range(config.aps):
        x, y = env.ap_xy[k].tolist()
        boresight = math.degrees(float(env.boresight[k]))
        sector = np.radians(np.linspace(boresight - half, boresight + half, 60))
        r = config.cell_radius_m
        ax.fill(np.r_[x, x + r * np.cos(sector), x], np.r_[y, y + r * np.sin(sector), y],
                alpha=0.08, color=f"C{k}")
        band = np.radians(np.linspace(boresight + angle_low, boresight + angle_high, 20))
        ax.fill(np.r_[x + dist_low * np.cos(band), x + dist_high * np.cos(band[::-1])],
                np.r_[y + dist_low * np.sin(band), y + dist_high * np.sin(band[::-1])],
                color=f"C{k}", alpha=0.5)
        ax.plot(x, y, "^", color=f"C{k}", markersize=10)
        ax.annotate(f"AP {k}", (x, y), textcoords="offset points", xytext=(6, 6), fontsize=8)
        ux, uy = env.user_xy[0, k].tolist()
        ax.plot(ux, uy, "o", color=f"C{k}", markersize=4)
    x, y = env.ap_xy[0].tolist()
    boresight = math.degrees(float(env.boresight[0]))
    for center in beam_centers_deg(config).tolist():  # AP 0's codebook, 3 dB edges
        for edge in (center - config.beam_width_deg / 2, center + config.beam_width_deg / 2):
            a = math.radians(boresight + edge)
            ax.plot([x, x + config.cell_radius_m * math.cos(a)], [y, y + config.cell_radius_m * math.sin(a)],
                    color="0.4", lw=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"beam ring: {config.aps} APs, {config.sector_width_deg:.0f} deg sectors, "
                 f"{config.beams} beams (AP 0 shown), users: {config.users}")
    ax.grid(True, alpha=0.3)
    save_figure(fig, path)


def learning_curve(metrics: list[dict], dataset_return: float | None, path: Path, *, title: str,
                   x_label: str, exploratory_key: str | None = None, selected: float | None = None) -> None:
    """Return on the left axis, mean delay on an inverted right axis; dataset average dashed;
    ``selected`` marks the x of the policy kept by validation."""
    x = [m[x_label] if x_label in m else m.get("epoch") for m in metrics]
    fig, left = plt.subplots(figsize=(6.4, 4.0))
    if exploratory_key:
        left.plot(x, [m[exploratory_key] for m in metrics], lw=0.8, color="C0", alpha=0.6,
                  label="exploratory return")
    left.plot(x, [m["eval_return"] for m in metrics], lw=2.2, color="C0", marker="o", ms=3,
              label="evaluation return")
    if dataset_return is not None and np.isfinite(dataset_return):  # none when trained from scratch
        left.axhline(dataset_return, color="k", ls="--", lw=1.2, label="dataset average return")
    if selected is not None:
        left.axvline(selected, color="C2", ls="-.", lw=1.2, label="kept (best validation score)")
    left.set_xlabel(x_label)
    left.set_ylabel("average episode return (per agent)")
    right = left.twinx()
    delays = [m["eval_mean_delay_ms"] if m["eval_mean_delay_ms"] is not None else np.nan for m in metrics]
    right.plot(x, delays, lw=1.0, color="C3", ls=":", marker="s", ms=2, label="evaluation mean delay")
    right.set_ylabel("mean packet delay (ms, inverted)")
    right.invert_yaxis()
    lines = left.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    left.legend(lines[0] + more[0], lines[1] + more[1], fontsize=8, loc="lower right")
    left.set_title(title)
    left.grid(True, alpha=0.3)
    save_figure(fig, path)


def condition_curves(x: list[float], series: dict[str, list[float | None]], path: Path, *, x_label: str,
                     log_x: bool, trained: float, title: str) -> None:
    """Mean delay of each method (one line each) against a condition; the trained one marked.
    Named conditions (channels) are categories: markers only, no line between them."""
    categorical = any(isinstance(v, str) for v in x)
    fig, ax = plt.subplots(figsize=(8.4 if categorical else 6.4, 4.4))
    for index, (name, values) in enumerate(series.items()):
        y = [np.nan if v is None else v for v in values]
        dashed = name.startswith("DT")
        ax.plot(x, y, marker="o" if dashed else "s", ms=6 if categorical else 4,
                ls="none" if categorical else "--" if dashed else "-", color=f"C{index}", label=name)
    ax.axvline(trained, color="0.5", lw=1.0, ls=":", label="trained here")
    if log_x:
        ax.set_xscale("log")
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.minorticks_off()
    ax.set_yscale("log")
    ax.set_xlabel(x_label)
    ax.set_ylabel("mean packet delay (ms)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    if categorical:  # beside the axes, where it hides no category's markers
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.tight_layout()
    else:
        ax.legend(fontsize=8)
    save_figure(fig, path)


def changes_over_seeds(rows: list[dict], path: Path, *, title: str) -> None:
    """One row per comparison (``rows``: label, per_seed [(change, [low, high])], over (change,
    [low, high]), bound or None): each seed's geometric-mean change with its 95% interval over
    episodes, small and offset; the change over every seed and episode with its two-stage interval,
    large; the claim's bound, a tick. On a log-ratio axis labelled in percent, so that -50% and +100%
    lie equally far from 0."""
    fig, ax = plt.subplots(figsize=(7.6, 0.55 * len(rows) + 1.4))
    for y, row in enumerate(rows):
        seeds = row["per_seed"]
        for index, (change, (low, high)) in enumerate(seeds):
            offset = 0.25 * (index + 1) / (len(seeds) + 1) - 0.125
            ax.errorbar(change, y + 0.2 + offset, xerr=[[change - low], [high - change]], fmt="o", ms=3,
                        color=f"C{index}", lw=0.8, label=f"seed {index}" if y == 0 else None)
        change, (low, high) = row["over"]
        ax.errorbar(change, y, xerr=[[change - low], [high - change]], fmt="D", ms=6, color="black", lw=2,
                    label="over seeds" if y == 0 else None)
        if row.get("bound") is not None:
            ax.plot([row["bound"]] * 2, [y - 0.35, y + 0.45], color="C3", lw=1.5,
                    label="claim's bound" if y == 0 else None)
    ax.axvline(0.0, color="0.5", lw=0.8)
    ax.set_xscale("function", functions=(lambda x: np.log1p(np.maximum(x, -0.999)), np.expm1))
    shown = np.log1p([0.0, *(v for row in rows for v in _row_values(row))])
    pad = 0.08 * (shown.max() - shown.min()) + 0.02
    low, high = np.expm1(shown.min() - pad), np.expm1(shown.max() + pad)
    ax.set_xlim(low, high)
    ticks = [t for t in (-0.9, -0.75, -0.5, -0.25, -0.1, 0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)
             if low <= t <= high]
    ax.set_xticks(ticks, [f"{100 * t:+.0f}%" if t else "0%" for t in ticks])
    ax.set_yticks(range(len(rows)), [row["label"] for row in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("geometric-mean change of the mean delay (test episodes)")
    ax.set_title(title)
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    save_figure(fig, path)


def _row_values(row: dict) -> list[float]:
    values = [v for _, interval in row["per_seed"] for v in interval] + list(row["over"][1])
    return values + ([row["bound"]] if row.get("bound") is not None else [])
