"""How far greedy max-gain is from the coordinate-descent expert, as the BF geometry changes.

Runs max-gain and the queue-weighted coordinate-descent expert on the same evaluation episodes
(batched) for a small one-factor-at-a-time grid around the default beamforming configuration:
edge-band half-width, side-lobe floor, what the 10 dB edge SNR refers to (omni antenna or beam
peak), and whole-cell user placement. Prints a markdown table of packet delays and the ratio of
mean delays max-gain / coordinate descent (docs/beam-sensitivity.md).

    uv run python research/beam_sensitivity.py --episodes 4
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from hodt.baselines.beam import make_beam_policy
from hodt.config import load
from hodt.envs.beam import BeamEnv
from hodt.errors import run_script
from hodt.evaluate.delays import delay_stats
from hodt.rollout import rollout

METHODS = ("max_gain", "coordinate_descent")

# (label, overrides): the default, then one factor at a time, then a few combinations.
SETTINGS: list[tuple[str, dict]] = [
    ("default (band ±3°, floor 30 dB, omni, edge band)", {}),
    ("band ±1°", {"beam.band_half_width_deg": 1.0}),
    ("band ±10°", {"beam.band_half_width_deg": 10.0}),
    ("band ±30°", {"beam.band_half_width_deg": 30.0}),
    ("floor 20 dB", {"beam.sidelobe_floor_db": 20.0}),
    ("floor 40 dB", {"beam.sidelobe_floor_db": 40.0}),
    ("SNR ref. beam peak", {"beam.snr_reference": "beam_peak"}),
    ("users = cell", {"beam.users": "cell"}),
]
COMBINATIONS: list[tuple[str, dict]] = [
    ("users = cell, beam peak", {"beam.users": "cell", "beam.snr_reference": "beam_peak"}),
    ("users = cell, floor 40 dB", {"beam.users": "cell", "beam.sidelobe_floor_db": 40.0}),
    ("users = cell, floor 40 dB, beam peak",
     {"beam.users": "cell", "beam.sidelobe_floor_db": 40.0, "beam.snr_reference": "beam_peak"}),
]


def run_setting(overrides: dict, seed: int, episodes: int, slots: int | None, device: torch.device) -> dict:
    values = dict(overrides)
    if slots is not None:
        values["beam.traffic.slots"] = slots
    config = load(overrides=values)
    out = {}
    for method in METHODS:
        env = BeamEnv(config.beam, "evaluation", seed, range(episodes), device)
        policy = make_beam_policy(method, env, config.baselines, seed)
        result = rollout(env, policy)
        stats = delay_stats(result.delays)
        # how many APs transmit per slot on average (busy and not yielding)
        stats["transmitting"] = float((result.actions > 0).double().sum(dim=-1).mean())
        ms = result.delays.delay_s * 1e3
        stats["episode_mean_ms"] = [float(ms[result.delays.episode == e].mean()) for e in range(episodes)]
        out[method] = stats
    out["ratio"] = out["max_gain"]["mean_ms"] / out["coordinate_descent"]["mean_ms"]
    out["episode_ratios"] = [a / b for a, b in zip(out["max_gain"]["episode_mean_ms"],
                                                   out["coordinate_descent"]["episode_mean_ms"], strict=True)]
    return out


def markdown(rows: list[tuple[str, dict]]) -> str:
    lines = [
        "| setting | max-gain mean (ms) | max-gain p90 | expert mean (ms) | expert p90 | ratio of means "
        "max-gain / expert | per-episode ratio (min-max) | APs on air per slot (mg / expert) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, r in rows:
        mg, cd = r["max_gain"], r["coordinate_descent"]
        lines.append(
            f"| {label} | {mg['mean_ms']:.1f} | {mg['p90_ms']:.1f} | {cd['mean_ms']:.1f} | "
            f"{cd['p90_ms']:.1f} | **{r['ratio']:.2f}** | {min(r['episode_ratios']):.2f}-"
            f"{max(r['episode_ratios']):.2f} | {mg['transmitting']:.2f} / {cd['transmitting']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="evaluation episodes, batched")
    parser.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the config's)")
    parser.add_argument("--slots", type=int, default=None, help="slots per episode (default: 1000)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-combinations", action="store_true", help="one factor at a time only")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    seed = load().evaluation.seed if args.seed is None else args.seed
    device = torch.device(args.device)
    settings = SETTINGS + ([] if args.no_combinations else COMBINATIONS)
    rows = []
    for label, overrides in settings:
        start = time.perf_counter()
        rows.append((label, run_setting(overrides, seed, args.episodes, args.slots, device)))
        print(f"{label}: ratio {rows[-1][1]['ratio']:.2f} ({time.perf_counter() - start:.1f} s)",
              file=sys.stderr, flush=True)
    slots = args.slots or load().beam.traffic.slots
    print(f"evaluation seed {seed}, {args.episodes} episode(s) x {slots} slots\n")
    print(markdown(rows))
    if args.json is not None:
        payload = {"seed": seed, "episodes": args.episodes, "slots": slots,
                   "settings": [{"label": label, "overrides": dict(o), **r}
                                for (label, o), (_, r) in zip(settings, rows, strict=True)]}
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(run_script(main))
