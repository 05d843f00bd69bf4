"""How right is the fine-tuning critic? Its action ranking against counterfactual rollouts.

Every realization of a hodt simulator (layout, fading, arrivals) is drawn independently of the
actions, so E copies of one episode can be run side by side in one batch with different actions.
Copy 0 follows the policy; in copy 1 + 7 i + a, agent i plays action a at slot t0 and the policy
afterwards. Agent i's discounted return from t0 over ``--horizon`` slots in each copy is then the
exact (on-policy) Q^pi(s_t0, a) of its own reward r_i = -sum_{D(i)} q, neighbors' reactions
included. The critic's Q_phi1(X_i, a; neighbors' actions) is compared with it: does it pick the
same best action, and how do the two rank the actions (Spearman)? Agents with an empty queue at
t0 are skipped (they transmit nothing whatever they choose).

The same copies also give each deviation's effect on two joint objectives: the team return
sum_m r_m (what the gradient of a policy shared by all agents ascends), the part of it within
i's neighborhood (sum over m in D(i) of r_m: queues up to two hops away) and the network return
-sum_i q_i (every queue once; mean delay follows it by Little's law). Where an action is a best
response for r_i but not for these, the agent's own reward misses harm it does beyond D(i).

Run:  uv run python research/critic_counterfactual.py --finetune-run RUN [--slots 150,400,650]
The critic comes from RUN/checkpoint.pt, the policy from the pretrained run RUN was started from.
The last line printed is one JSON object with the counts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from hodt import checkpoint
from hodt import config as configuration
from hodt.errors import run_script
from hodt.models.critic import TwinCritics
from hodt.models.dt_policy import DecisionTransformerPolicy, rollout_threads
from hodt.models.io import load_policy
from hodt.scenarios import SCENARIOS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--finetune-run", type=Path, required=True)
    parser.add_argument("--slots", default="150,400,650", help="decision slots t0, comma-separated")
    parser.add_argument("--horizon", type=int, default=30, help="slots of return after t0")
    parser.add_argument("--episode", type=int, default=7, help="exploration-seed episode index to replay")
    args = parser.parse_args()

    saved = json.loads((args.finetune_run / "config.json").read_text())
    config = configuration.from_dict(configuration.Config, saved["config"])
    model, state = load_policy(Path(saved["source"]["pretrained"]) / "model.pt")
    scenario = SCENARIOS[state["scenario"]]
    c = model.config
    A = c.num_actions
    f = config.finetune
    critics = TwinCritics(c.x_dim, c.max_neighbors, A, f.critic_hidden, f.neighbor_actions, f.twin_critics)
    critics.load_state_dict(checkpoint.load(args.finetune_run / "checkpoint.pt")["tuner"]["critics"])
    gamma = f.critic_gamma
    counts = {"agent_slots": 0, "critic_best_is_a_true_best": 0, "policy_action_is_a_true_best": 0,
              "max_power_is_a_true_best": 0, "critic_best_is_max_power": 0}
    for objective in ("two_hop", "team", "network"):
        counts |= {f"{objective}_{name}": 0 for name in ("critic_best_is_best", "policy_action_is_best",
                                                          "max_power_is_best", "own_best_is_best")}
    spearman = []
    for t0 in (int(s) for s in args.slots.split(",")):
        key = ("exploration", f.seed, args.episode)
        with rollout_threads("cpu"):
            K = scenario.make_env(config, "exploration", f.seed, [key], "cpu").num_agents
            E = 1 + K * A
            env = scenario.make_env(config, "exploration", f.seed, [key] * E, "cpu")
            policy = DecisionTransformerPolicy(model, state["target_return"])
            observation = env.reset()
            returns = torch.zeros(E, K, dtype=torch.float64)
            team = torch.zeros(E, dtype=torch.float64)
            network = torch.zeros(E, dtype=torch.float64)
            for t in range(t0 + args.horizon):
                action = policy.act(observation)
                if t == t0:
                    x = model.scaler(observation.own, observation.neighbors, observation.neighbor_mask)
                    probe = (x[0], action[0].clone(), observation.own[0, :, 2].clone())
                    for i in range(K):
                        action[1 + i * A : 1 + (i + 1) * A, i] = torch.arange(A)
                    policy.played(action)
                step = env.step(action)
                policy.record(step.reward)
                if t >= t0:
                    returns += gamma ** (t - t0) * step.reward.double()
                    team += gamma ** (t - t0) * step.reward.double().sum(dim=1)
                    network -= gamma ** (t - t0) * env.backlog.double().sum(dim=1)
                observation = step.observation
        x, played, backlog = probe
        index, mask = env.neighbor_index[0], env.neighbor_mask[0]
        with torch.no_grad():
            q = critics.values(x, played[index.clamp(min=0)] * mask, mask)[0]  # (K, A)
        for i in range(K):
            if backlog[i] <= 0:
                continue
            true = returns[1 + i * A : 1 + (i + 1) * A, i]
            best = true.max()
            ties = true >= best - 1e-9 * best.abs()  # small queues: several powers serve them alike
            members = torch.cat([torch.tensor([i]), index[i][mask[i]]])
            two_hop = returns[:, members].sum(dim=1)  # sum_{m in D(i)} of r_m's return
            for objective, values in (("two_hop", two_hop), ("team", team), ("network", network)):
                joint = values[1 + i * A : 1 + (i + 1) * A]
                joint_ties = joint >= joint.max() - 1e-9 * joint.max().abs()
                counts[f"{objective}_critic_best_is_best"] += int(joint_ties[q[i].argmax()])
                counts[f"{objective}_policy_action_is_best"] += int(joint_ties[played[i]])
                counts[f"{objective}_max_power_is_best"] += int(joint_ties[A - 1])
                counts[f"{objective}_own_best_is_best"] += int(joint_ties[true.argmax()])
            counts["agent_slots"] += 1
            counts["critic_best_is_a_true_best"] += int(ties[q[i].argmax()])
            counts["policy_action_is_a_true_best"] += int(ties[played[i]])
            counts["max_power_is_a_true_best"] += int(ties[A - 1])
            counts["critic_best_is_max_power"] += int(q[i].argmax() == A - 1)
            ranks = torch.stack([true.argsort().argsort(), q[i].argsort().argsort()]).double()
            if not ties.all():
                spearman.append(float(torch.corrcoef(ranks)[0, 1]))
            gain = float((best - true[played[i]]) / true[played[i]].abs().clamp(min=1.0))
            print(f"t0 {t0} agent {i:2d}: plays {int(played[i])}, best {ties.nonzero().flatten().tolist()} "
                  f"(+{100 * gain:.1f}% return), critic's best {int(q[i].argmax())}", flush=True)
    counts["mean_spearman"] = sum(spearman) / max(1, len(spearman))  # over agent-slots without a full tie
    print(json.dumps(counts))


if __name__ == "__main__":
    sys.exit(run_script(main))
