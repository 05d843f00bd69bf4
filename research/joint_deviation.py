"""Is more power a better response for one agent alone, and a worse one for its neighborhood together?

Fine-tuning a shared power-allocation policy moves every agent toward full power at once, and the
joint result is worse (docs/finetuning.md). This measures that directly, without any
critic. A realization does not depend on the actions, so copies of one episode run side by side:

  copy 0        every agent follows the policy
  copy 1 + i    agent i plays full power for ``--horizon`` slots from t0, the others the policy
  copy 1 + K + i  agent i and every neighbor j in D(i) play full power over the same slots

For each agent with packets queued at t0 whose policy action was not already full power, it
compares agent i's return r_i = -sum_{D(i)} q over the horizon (the reward the critic learns)
and the network return -sum_i q in the three copies. "Alone better, together worse" counts the
agents for which the unilateral move raises r_i's return and the joint move lowers it.

Run:  uv run python research/joint_deviation.py --run PRETRAINED_RUN [--slots 150,400,650]
The last line printed is one JSON object with the counts and, per probed agent, the returns of
the three copies (own: r_i's, network: -sum_i q).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from hodt import config as configuration
from hodt.errors import run_script
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.models.io import load_policy
from hodt.scenarios import SCENARIOS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a pretraining run folder (model.pt)")
    parser.add_argument("--slots", default="150,400,650", help="deviation starts t0, comma-separated")
    parser.add_argument("--horizon", type=int, default=30, help="slots the deviation lasts and is scored")
    parser.add_argument("--purpose", default="exploration", choices=["exploration", "evaluation"],
                        help="whose episode to replay (evaluation --seed 4 --episode 0: the common one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episode", type=int, default=7, help="episode index to replay")
    args = parser.parse_args()

    saved = json.loads((args.run / "config.json").read_text())
    config = configuration.from_dict(configuration.Config, saved["config"])
    model, state = load_policy(args.run / "model.pt")
    scenario = SCENARIOS[state["scenario"]]
    full = model.config.num_actions - 1
    key = (args.purpose, args.seed, args.episode)
    counts = {"agents": 0, "alone_better": 0, "together_worse": 0, "alone_better_together_worse": 0,
              "network_alone_better": 0, "network_together_worse": 0}
    changes = {"alone": [], "together": [], "network_alone": [], "network_together": []}
    probes = []
    for t0 in (int(s) for s in args.slots.split(",")):
        with rollout_threads("cpu"):
            K = scenario.make_env(config, args.purpose, args.seed, [key], "cpu").num_agents
            env = scenario.make_env(config, args.purpose, args.seed, [key] * (1 + 2 * K), "cpu")
            policy = DecisionTransformerPolicy(model, state["target_return"])
            observation = env.reset()
            index, mask = env.neighbor_index[0], env.neighbor_mask[0]
            forced = torch.zeros(1 + 2 * K, K, dtype=torch.bool)
            for i in range(K):
                forced[1 + i, i] = True
                forced[1 + K + i, i] = True
                forced[1 + K + i, index[i][mask[i]]] = True
            own = torch.zeros(1 + 2 * K, K, dtype=torch.float64)
            network = torch.zeros(1 + 2 * K, dtype=torch.float64)
            for t in range(t0 + args.horizon):
                action = policy.act(observation)
                if t == t0:
                    played, backlog = action[0].clone(), observation.own[0, :, 2].clone()
                if t >= t0:
                    action = torch.where(forced, full, action)
                    policy.played(action)
                step = env.step(action)
                policy.record(step.reward)
                if t >= t0:
                    own += step.reward.double()
                    network -= env.backlog.double().sum(dim=1)
                observation = step.observation
        for i in range(K):
            if backlog[i] <= 0 or played[i] == full:
                continue
            base, alone, together = own[0, i], own[1 + i, i], own[1 + K + i, i]
            scale = base.abs().clamp(min=1.0)
            counts["agents"] += 1
            counts["alone_better"] += int(alone > base)
            counts["together_worse"] += int(together < base)
            counts["alone_better_together_worse"] += int(alone > base and together < base)
            counts["network_alone_better"] += int(network[1 + i] > network[0])
            counts["network_together_worse"] += int(network[1 + K + i] < network[0])
            probes.append({"t0": t0, "agent": i, "own": [float(base), float(alone), float(together)],
                           "network": [float(network[0]), float(network[1 + i]), float(network[1 + K + i])]})
            changes["alone"].append(float((alone - base) / scale))
            changes["together"].append(float((together - base) / scale))
            changes["network_alone"].append(float((network[1 + i] - network[0]) / network[0].abs()))
            changes["network_together"].append(float((network[1 + K + i] - network[0]) / network[0].abs()))
            print(f"t0 {t0} agent {i:2d} (plays {int(played[i])}): r_i return alone "
                  f"{100 * changes['alone'][-1]:+.1f}%, with D(i) {100 * changes['together'][-1]:+.1f}%; "
                  f"network alone {100 * changes['network_alone'][-1]:+.2f}%, "
                  f"with D(i) {100 * changes['network_together'][-1]:+.2f}%", flush=True)
    counts |= {f"median_change_{name}": float(torch.tensor(values).median()) if values else None
               for name, values in changes.items()}
    print(json.dumps(counts | {"probes": probes}))


if __name__ == "__main__":
    sys.exit(run_script(main))
