"""Beamforming baselines: coordinate descent, the exhaustive optimum, max-gain, and the CLI."""

from __future__ import annotations

import itertools
import json
import math

import pytest
import torch

from hodt.baselines.beam import (
    BEAM_INFORMATION,
    BEAM_METHODS,
    MaxGain,
    coordinate_descent,
    exhaustive_optimum,
    make_beam_policy,
    max_gain_actions,
    queue_weights,
    weighted_sum_rate,
)
from hodt.baselines.policy import GlobalPolicy, LocalPolicy, act
from hodt.cli import main
from hodt.config import load
from hodt.envs.beam import BeamEnv, BeamState
from reference_beam import close, gain


def beam(**overrides):
    values = {"beam.traffic.slots": 30}
    values.update(overrides)
    return load(overrides=values)


def objective(state: BeamState, actions: torch.Tensor) -> torch.Tensor:
    """Queue-weighted sum-rate (E,) of joint actions (E, K)."""
    return weighted_sum_rate(state, actions[:, None, :], queue_weights(state))[:, 0]


def python_objective(received, backlog, noise, actions) -> float:
    """sum_k (q_k / max q) log2(1 + S_k / (I_k + sigma^2)) in plain Python for one episode.

    received[j][a][k]; actions[k]; an AP with an empty queue is silent whatever ``actions`` says.
    """
    K = len(backlog)
    top = max(max(backlog), 1.0)
    effective = [a if backlog[k] > 0 else 0 for k, a in enumerate(actions)]
    total = 0.0
    for k in range(K):
        signal = received[k][effective[k]][k]
        interference = sum(received[j][effective[j]][k] for j in range(K) if j != k)
        total += backlog[k] / top * math.log2(1.0 + signal / (interference + noise))
    return total


def random_state(E: int, K: int, A: int, seed: int, idle: float = 0.3) -> BeamState:
    """Random received powers (log-uniform over 60 dB, silent = 0) and backlogs with some idle APs."""
    g = torch.Generator().manual_seed(seed)
    received = 10 ** (-6 * torch.rand(E, K, A, K, generator=g, dtype=torch.float64))
    received[:, :, 0, :] = 0.0
    backlog = 1e6 * torch.rand(E, K, generator=g, dtype=torch.float64)
    backlog[torch.rand(E, K, generator=g) < idle] = 0.0
    return BeamState(received, backlog, 1e-4)


def env_states(config, slots: int, episodes=(0, 1), seed=0, actions_seed=0):
    """Global states along a random-action rollout."""
    env = BeamEnv(config.beam, "dataset", seed, list(episodes))
    env.reset()
    g = torch.Generator().manual_seed(actions_seed)
    states = []
    for _ in range(slots):
        s = env.global_state()
        states.append(BeamState(s.received.clone(), s.backlog.clone(), s.noise_w))
        step = env.step(torch.randint(env.num_actions, (len(episodes), env.num_agents), generator=g))
        if step.done:
            break
    return states


# --- coordinate descent -------------------------------------------------------------------------------


def test_coordinate_descent_never_lowers_the_objective_and_stops():
    config = beam(**{"beam.traffic.arrival_rate_pps": 60.0})
    max_sweeps = config.baselines.descent_max_sweeps
    states = env_states(config, 20) + [random_state(8, 6, 9, seed=s) for s in range(5)]
    g = torch.Generator().manual_seed(1)
    for state in states:
        E, K, A, _ = state.received.shape
        starts = [None, torch.randint(A, (E, K), generator=g)]
        for start in starts:
            actions, trace = coordinate_descent(state, max_sweeps, start=start, return_trace=True)
            assert trace.shape[1] == E
            # the objective after each agent update never decreases
            assert bool((trace.diff(dim=0) >= -1e-12 * trace[1:].abs()).all())
            # it stops before the sweep limit, and the trace covers whole sweeps
            assert (trace.shape[0] - 1) % K == 0
            sweeps = (trace.shape[0] - 1) // K
            assert 1 <= sweeps < max_sweeps
            # the trace starts at the start point and ends at the returned actions
            active = state.backlog > 0
            first = max_gain_actions(state) if start is None else start * active
            close(trace[0], objective(state, first), rtol=1e-12, atol=0)
            close(trace[-1], objective(state, actions), rtol=1e-12, atol=0)
            # idle APs stay silent
            assert bool((actions[~active] == 0).all())
            # a coordinate-wise optimum: no single busy AP can improve the objective alone
            value = objective(state, actions)
            trials = actions[:, None, None, :].repeat(1, K, A, 1)  # (E, K, A, K): AP k deviates to a
            for k in range(K):
                trials[:, k, :, k] = torch.where(active[:, k, None], torch.arange(A), 0)
            deviations = weighted_sum_rate(state, trials.reshape(E, K * A, K), queue_weights(state))
            assert bool((deviations <= value[:, None] * (1 + 1e-9) + 1e-300).all())


def test_coordinate_descent_beats_max_gain_on_contested_states():
    config = beam(**{"beam.traffic.arrival_rate_pps": 200.0})
    states = env_states(config, 10)
    gains = []
    for state in states:
        descent = objective(state, coordinate_descent(state, 50))
        greedy = objective(state, max_gain_actions(state))
        assert bool((descent >= greedy * (1 - 1e-12)).all())
        gains.append(float((descent / greedy.clamp(min=1e-12)).mean()))
    assert max(gains) > 1.05  # in the cell-edge band, coordination matters


# --- the exhaustive optimum ---------------------------------------------------------------------------


def test_exhaustive_is_at_least_coordinate_descent_on_every_slot():
    # the paper's deployment, heavy traffic so that most slots have 5-6 busy APs
    config = beam(**{"beam.traffic.arrival_rate_pps": 60.0, "beam.traffic.slots": 6})
    env = BeamEnv(config.beam, "evaluation", 0, [0])
    policy = make_beam_policy("exhaustive", env, config.baselines)
    observation = env.reset()
    tables: dict = {}
    busy_counts, strict = [], 0
    done = False
    while not done:
        state = env.global_state()
        actions, optimum = exhaustive_optimum(state, tables)
        descent = coordinate_descent(state, config.baselines.descent_max_sweeps)
        value = objective(state, descent)
        assert bool((optimum >= value - 1e-12 * value.abs()).all())
        close(objective(state, actions), optimum, rtol=1e-12, atol=1e-15)
        assert bool((actions[state.backlog <= 0] == 0).all())
        strict += int((optimum > value * (1 + 1e-9)).sum())
        busy_counts.append(int((state.backlog > 0).sum()))
        step = env.step(act(policy, env, observation))
        observation, done = step.observation, step.done
    assert max(busy_counts) == config.beam.aps
    assert policy.slots == 6 and 0 <= policy.optimal_slots <= 6
    assert policy.optimal_slots == 6 - strict


def test_exhaustive_on_a_smaller_ring_over_a_longer_rollout():
    config = beam(**{"beam.aps": 4, "beam.beams": 4, "beam.beam_width_deg": 30.0,
                     "beam.traffic.arrival_rate_pps": 40.0})
    for state in env_states(config, 30, episodes=(0, 1, 2)):
        _, optimum = exhaustive_optimum(state)
        value = objective(state, coordinate_descent(state, 50))
        assert bool((optimum >= value - 1e-12 * value.abs()).all())


def brute_force(state: BeamState):
    """Best value and argmax set over itertools.product of every AP's actions (idle ones included)."""
    E, K, A, _ = state.received.shape
    out = []
    for e in range(E):
        received = state.received[e].tolist()
        backlog = state.backlog[e].tolist()
        values = {joint: python_objective(received, backlog, state.noise_w, joint)
                  for joint in itertools.product(range(A), repeat=K)}
        best = max(values.values())
        out.append((best, values))
    return out


@pytest.mark.parametrize("source", ["env", "random"])
def test_exhaustive_equals_brute_force_enumeration(source):
    config = beam(**{"beam.aps": 3, "beam.beams": 2, "beam.beam_width_deg": 60.0,
                     "beam.traffic.arrival_rate_pps": 30.0, "beam.users": "cell"})
    if source == "env":
        states = env_states(config, 15, episodes=(0, 1, 2))
    else:
        states = [random_state(6, 3, 3, seed=s) for s in range(4)]
        states.append(random_state(3, 3, 3, seed=9, idle=1.0))  # every queue empty
    for state in states:
        actions, optimum = exhaustive_optimum(state)
        for e, (best, values) in enumerate(brute_force(state)):
            assert float(optimum[e]) == pytest.approx(best, rel=1e-12, abs=1e-15)
            chosen = tuple(actions[e].tolist())
            assert values[chosen] == pytest.approx(best, rel=1e-12, abs=1e-15)
            # idle APs are silent in the optimum (transmitting could only add interference)
            for k in range(3):
                if state.backlog[e, k] <= 0:
                    assert chosen[k] == 0
            # and the optimum restricted to idle-silent joint actions is the same value
            silent = [v for joint, v in values.items()
                      if all(joint[k] == 0 or state.backlog[e, k] > 0 for k in range(3))]
            assert max(silent) == pytest.approx(best, rel=1e-12, abs=1e-15)


# --- the local baselines and silence ------------------------------------------------------------------


def test_max_gain_picks_the_argmax_beam():
    config = beam(**{"beam.traffic.arrival_rate_pps": 20.0, "beam.users": "cell"})
    env = BeamEnv(config.beam, "dataset", 3, [0, 1])
    policy = MaxGain(env)
    observation = env.reset()
    K, B = config.beam.aps, config.beam.beams
    done = False
    while not done:
        actions = policy.act(observation)
        backlog = env.backlog
        for e in range(2):
            for k in range(K):
                theta = float(env.theta_deg[e, k, k])
                gains = [gain(config.beam, b, theta) for b in range(1, B + 1)]
                best = max(range(B), key=lambda i: gains[i]) + 1
                assert int(actions[e, k]) == (best if backlog[e, k] > 0 else 0)
        assert torch.equal(actions, max_gain_actions(env.global_state()))
        step = env.step(actions)
        observation, done = step.observation, step.done


@pytest.mark.parametrize("method", BEAM_METHODS)
def test_empty_queue_aps_are_silent_under_every_method(method):
    config = beam(**{"beam.traffic.arrival_rate_pps": 8.0, "beam.traffic.slots": 15})
    env = BeamEnv(config.beam, "evaluation", 1, [0, 1])
    policy = make_beam_policy(method, env, config.baselines, seed=1)
    observation = env.reset()
    idle_seen = busy_seen = 0
    done = False
    while not done:
        backlog = env.backlog.clone()
        actions = act(policy, env, observation)
        if method != "random":  # the policy itself chooses silence
            assert bool((actions[backlog <= 0] == 0).all())
        step = env.step(actions)
        idle = backlog <= 0
        assert bool((env.previous_action[idle] == 0).all())  # the env enforces it for every method
        assert bool((step.spectral_efficiency[idle] == 0).all())
        if method == "max_gain":
            assert bool((env.previous_action[~idle] > 0).all())  # and busy APs transmit
        idle_seen += int(idle.sum())
        busy_seen += int((~idle).sum())
        observation, done = step.observation, step.done
    assert idle_seen > 0 and busy_seen > 0


def test_beam_information_labels_every_method_truthfully():
    from hodt.scenarios import DT_INFORMATION, SCENARIOS

    assert BEAM_INFORMATION == {"random": "local", "max_gain": "local", "coordinate_descent": "genie",
                                "exhaustive": "genie"}
    scenario = SCENARIOS["beam"]
    assert tuple(scenario.information) == scenario.methods == BEAM_METHODS
    assert scenario.information == BEAM_INFORMATION and DT_INFORMATION == "local"
    config = beam()
    env = BeamEnv(config.beam, "evaluation", 0, [0])
    for name in BEAM_METHODS:
        policy = make_beam_policy(name, env, config.baselines)
        label = BEAM_INFORMATION[name]
        assert type(policy).information == label, name
        # a local policy is handed X_k only; a genie the current global state
        assert isinstance(policy, LocalPolicy) == (label == "local"), name
        assert isinstance(policy, GlobalPolicy) == (label == "genie"), name  # no beam method is delayed


def test_random_beam_covers_every_action():
    config = beam(**{"beam.traffic.slots": 30})
    env = BeamEnv(config.beam, "evaluation", 0, [0, 1])
    policy = make_beam_policy("random", env, config.baselines, seed=0)
    observation = env.reset()
    seen = torch.cat([act(policy, env, observation).flatten() for _ in range(30)])
    assert set(seen.tolist()) == set(range(config.beam.beams + 1))


# --- the command line ---------------------------------------------------------------------------------


def test_cli_baselines_beam_writes_summary_and_figures(tmp_path, capsys):
    out = tmp_path / "bf"
    assert main(["baselines", "beam", "--slots", "20", "--out", str(out)]) == 0
    capsys.readouterr()
    summary = json.loads((out / "baselines.json").read_text())
    assert summary["scenario"] == "beam" and summary["slots"] == 20
    assert list(summary["methods"]) == ["random", "max_gain", "coordinate_descent", "exhaustive"]
    for row in summary["methods"].values():
        assert {"mean_ms", "p90_ms", "p99_ms", "delivered", "undelivered"} <= set(row)
    optimality = summary["coordinate_descent_optimality"]
    assert optimality["slots"] == 20
    assert 0 <= optimality["optimal_slots"] <= 20
    assert 0.0 <= optimality["share"] <= 1.0 and 0.0 <= optimality["contested_share"] <= 1.0
    for name in ("delay_cdf.png", "deployment.png"):
        assert (out / name).stat().st_size > 1000
    assert not (out / "delay_ccdf.png").exists()


def test_cli_rejects_unknown_beam_method(tmp_path, capsys):
    code = main(["baselines", "beam", "--slots", "2", "--out", str(tmp_path), "--method", "wmmse"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "wmmse" in err[0]
