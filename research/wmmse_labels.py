"""How stable ideal WMMSE's labels are, and what a discrete polish changes, on the development episodes.

Ideal WMMSE (the config's stopping rule) plays the development episodes (the held-out seed). On
every slot, on the same global state, the labels of variants of the solver are computed beside the
ones it plays: 500 iterations without early stop, and a start at a quarter of full power, each
without and with ``--sweeps`` sweeps of discrete coordinate ascent over the levels
(``baselines.wmmse_polish_sweeps``). On the agent-slots with packets queued it reports how often
each variant's label differs from the played one (a polished variant: from the polished default
label; the polished default itself: from the played one), any change and transmit against silent.
Then ideal and delayed WMMSE with the polish are scored on the same episodes, beside the plain
ones: how the baselines move.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch

from hodt.baselines.policy import GlobalPolicy
from hodt.baselines.power import IdealWMMSE
from hodt.baselines.wmmse import polish_levels, quantize_power, wmmse
from hodt.errors import run_script
from hodt.evaluate.scoring import play_policy, score_baseline
from hodt.scenarios import SCENARIOS, load_config


class LabelProbe(GlobalPolicy):
    """Plays ideal WMMSE; on each state also labels it with the variants, counting disagreements."""

    def __init__(self, env, config, sweeps: int):
        self.played = IdealWMMSE(env, config.baselines)
        self.b, self.sweeps = config.baselines, sweeps
        self.counts: dict[str, dict[str, int]] = {}

    def _variants(self, state, weights):
        levels, p_max, noise = state.power_levels_w, state.power_levels_w[-1], state.noise_w
        quarter = torch.full_like(weights, float(p_max) / 4)
        solves = {
            "default": wmmse(state.gain, weights, p_max, noise, self.b.wmmse_max_iters, self.b.wmmse_tol),
            "500 iterations": wmmse(state.gain, weights, p_max, noise, 500, 0.0),
            "quarter-power start": wmmse(state.gain, weights, p_max, noise, self.b.wmmse_max_iters,
                                         self.b.wmmse_tol, start=quarter),
        }
        labels = {}
        for name, power in solves.items():
            index = quantize_power(power, levels)
            labels[name] = index
            labels[f"{name} + polish"] = polish_levels(state.gain, weights, levels, noise, index, self.sweeps)
        return labels

    def act(self, state):
        action = self.played.act(state)
        weights = state.backlog / state.backlog.amax(dim=1, keepdim=True).clamp(min=1.0)
        queued = state.backlog > 0
        labels = self._variants(state, weights)
        for name, index in labels.items():
            # a polished variant against the polished default; the rest (that one too) against the played
            polished = name.endswith("polish") and name != "default + polish"
            reference = labels["default + polish"] if polished else action
            row = self.counts.setdefault(name, {"queued": 0, "changed": 0, "transmit_silent": 0})
            row["queued"] += int(queued.sum())
            row["changed"] += int((queued & (index != reference)).sum())
            row["transmit_silent"] += int((queued & ((index == 0) != (reference == 0))).sum())
        return action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--sweeps", type=int, default=10, help="polish sweeps at most")
    parser.add_argument("--episodes", type=int, help="development episodes (default: the config's)")
    args = parser.parse_args()
    config = load_config(args.preset, {}, "power")
    scenario, r = SCENARIOS["power"], config.reproduce
    episodes = args.episodes or r.held_out_episodes
    started = time.perf_counter()
    env = scenario.make_env(config, "evaluation", r.held_out_seed, range(episodes), "cpu")
    probe = LabelProbe(env, config, args.sweeps)
    play_policy(env, probe, "cpu")
    stability = {name: {**row, "changed_share": row["changed"] / row["queued"],
                        "transmit_silent_share": row["transmit_silent"] / row["queued"]}
                 for name, row in probe.counts.items()}
    for name, row in stability.items():
        print(json.dumps({"labels": name, **row}), flush=True)
    polished = load_config(args.preset, {"baselines.wmmse_polish_sweeps": args.sweeps}, "power")
    scores = {}
    for label, cfg in (("plain", config), ("polished", polished)):
        for name in ("wmmse", "delayed_wmmse"):
            s = score_baseline(cfg, scenario, name, r.held_out_seed, episodes, "cpu")
            queued_transmit = s["transmit_fraction"]
            scores[f"{name} {label}"] = {"mean_ms": s["mean_ms"], "p90_ms": s["p90_ms"],
                                         "transmit_fraction": queued_transmit, "episodes": s["episodes"]}
            print(json.dumps({"method": f"{name} {label}", **scores[f"{name} {label}"]}), flush=True)
    print(json.dumps({"development": {"seed": r.held_out_seed, "episodes": episodes}, "sweeps": args.sweeps,
                      "stability": stability, "scores": scores, "seconds": time.perf_counter() - started}))


if __name__ == "__main__":
    sys.exit(run_script(main))
