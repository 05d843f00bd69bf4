"""Baselines of the beamforming scenario (paper Sec. IV-B) and an exhaustive upper bound."""

from __future__ import annotations

import torch

from hodt.baselines.policy import GlobalPolicy, LocalPolicy, UniformRandom
from hodt.config import BaselineConfig
from hodt.envs.beam import BeamEnv, BeamState, spectral_efficiency


def weighted_sum_rate(state: BeamState, actions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_k w_k C_k of joint actions (E, N, K) -> (E, N)."""
    se, _ = spectral_efficiency(state.received, actions, state.noise_w)
    return (weights[:, None, :] * se).sum(dim=-1)


def queue_weights(state: BeamState) -> torch.Tensor:
    """Backlogs scaled to at most 1 per episode (the objective's argmax is scale-free)."""
    return state.backlog / state.backlog.amax(dim=1, keepdim=True).clamp(min=1.0)


class MaxGain(LocalPolicy):
    """The beam of largest gain toward one's own user; silent with an empty queue. Local: it reads
    only its own beam gains and backlog."""

    information = "local"

    def __init__(self, env: BeamEnv):
        self.beams = env.config.beams
        self.backlog_feature = self.beams + 1  # own features: B beam gains, distance, backlog, ...

    def act(self, observation):
        own = observation.own
        best = own[..., : self.beams].argmax(dim=-1) + 1
        return torch.where(own[..., self.backlog_feature] > 0, best, 0)


def max_gain_actions(state: BeamState) -> torch.Tensor:
    direct = torch.diagonal(state.received, dim1=1, dim2=3)  # (E, A, K)
    return torch.where(state.backlog > 0, direct[:, 1:].argmax(dim=1) + 1, 0)


def coordinate_descent(state: BeamState, max_sweeps: int, start: torch.Tensor | None = None,
                       return_trace: bool = False):
    """Gauss-Seidel descent on the queue-weighted sum-rate over the discrete joint action space.

    Agents are visited in order; each takes the action that maximizes the objective with the
    others fixed, changing only on a strict improvement, until a sweep changes no agent (or
    ``max_sweeps``). Empty queues stay silent. Starts from max-gain unless ``start`` is given.
    Returns actions (E, K) and, with ``return_trace``, the objective after every agent update.
    """
    weights = queue_weights(state)
    active = state.backlog > 0
    actions = (max_gain_actions(state) if start is None else start.clone()) * active
    E, K, A, _ = state.received.shape
    rows = torch.arange(E, device=actions.device)
    candidates = torch.arange(A, device=actions.device)
    current = weighted_sum_rate(state, actions[:, None, :], weights)[:, 0]
    trace = [current]
    for _ in range(max_sweeps):
        changed = torch.zeros(E, dtype=torch.bool, device=actions.device)
        for k in range(K):  # Gauss-Seidel: each agent sees the others' latest choices
            trial = actions[:, None, :].repeat(1, A, 1)
            trial[:, :, k] = candidates
            value = weighted_sum_rate(state, trial, weights)  # (E, A)
            value = torch.where(active[:, k, None] | (candidates == 0), value, -torch.inf)
            best = value.argmax(dim=1)
            better = value[rows, best] > current * (1 + 1e-12) + 1e-300
            actions[:, k] = torch.where(better, best, actions[:, k])
            current = torch.where(better, value[rows, best], current)
            changed |= better
            trace.append(current)
        if not changed.any():
            break
    return (actions, torch.stack(trace)) if return_trace else actions


class CoordinateDescent(GlobalPolicy):
    """The queue-weighted coordinate-descent expert (genie: the current slot's received powers of
    every AP-user pair and every backlog)."""

    information = "genie"

    def __init__(self, env: BeamEnv, config: BaselineConfig):
        self.max_sweeps = config.descent_max_sweeps

    def act(self, state: BeamState):
        return coordinate_descent(state, self.max_sweeps)


def joint_action_digits(num_agents: int, num_actions: int, device) -> torch.Tensor:
    """Every joint action (A^K, K), agent 0 the most significant digit."""
    n = torch.arange(num_actions**num_agents, device=device)
    powers = num_actions ** torch.arange(num_agents - 1, -1, -1, device=device)
    return (n[:, None] // powers) % num_actions


def exhaustive_optimum(state: BeamState, digit_tables: dict | None = None):
    """The best joint action and its objective by enumerating every joint action.

    APs with an empty queue are silent and add nothing to the objective, so only the A^n joint
    actions of the n APs with traffic are enumerated (A^K = 531,441 when all six have traffic).
    Their received powers are built as a Kronecker sum over agents, one episode at a time.
    ``digit_tables`` caches the enumerations by n between calls.
    """
    digit_tables = {} if digit_tables is None else digit_tables
    weights = queue_weights(state)
    E, K, A, _ = state.received.shape
    device = state.received.device
    best_actions = torch.zeros(E, K, dtype=torch.long, device=device)
    best_values = torch.zeros(E, dtype=state.received.dtype, device=device)
    for e in range(E):
        busy = torch.nonzero(state.backlog[e] > 0).flatten()
        n = busy.numel()
        if n == 0:
            continue
        if n not in digit_tables:
            digit_tables[n] = joint_action_digits(n, A, device)
        digits = digit_tables[n]  # (A^n, n)
        received = state.received[e][busy][:, :, busy]  # (n, A, n): busy APs -> busy users
        total = received[0]
        for j in range(1, n):
            total = (total[:, None, :] + received[j][None, :, :]).reshape(-1, n)  # (A^(j+1), n)
        direct = torch.diagonal(received, dim1=0, dim2=2).T  # (n, A): [k, a] = received[k, a, k]
        signal = torch.gather(direct, 1, digits.T).T  # (A^n, n)
        se = torch.log2(1.0 + signal / (total - signal + state.noise_w))
        value = (weights[e, busy] * se).sum(dim=-1)
        index = value.argmax()
        best_actions[e, busy] = digits[index]
        best_values[e] = value[index]
    return best_actions, best_values


class Exhaustive(GlobalPolicy):
    """The queue-weighted optimum over all joint actions: an upper bound the paper does not have.

    On every slot it also runs coordinate descent on the same state and counts how often that
    reaches the optimum (``optimal_slots`` of ``slots``; ``contested_*`` counts slots where at least
    two APs have traffic, the only ones where coordination matters). A genie, as coordinate descent.
    """

    information = "genie"

    def __init__(self, env: BeamEnv, config: BaselineConfig):
        self.max_sweeps = config.descent_max_sweeps
        self.digit_tables: dict = {}
        self.optimal_slots = self.slots = self.contested_optimal = self.contested = 0

    def act(self, state: BeamState):
        actions, optimum = exhaustive_optimum(state, self.digit_tables)
        descent = coordinate_descent(state, self.max_sweeps)
        value = weighted_sum_rate(state, descent[:, None, :], queue_weights(state))[:, 0]
        reached = value >= optimum - 1e-9 * optimum.abs()
        contested = (state.backlog > 0).sum(dim=1) >= 2
        self.slots += reached.numel()
        self.optimal_slots += int(reached.sum())
        self.contested += int(contested.sum())
        self.contested_optimal += int((reached & contested).sum())
        return actions


# method -> policy class; make_beam_policy builds each
BEAM_POLICIES = {
    "random": UniformRandom,
    "max_gain": MaxGain,
    "coordinate_descent": CoordinateDescent,
    "exhaustive": Exhaustive,
}
BEAM_METHODS = tuple(BEAM_POLICIES)
# what each method reads: genie (the current slot's global state), delayed (the previous slot's
# global state), local (its own and its neighbors' measurements only)
BEAM_INFORMATION = {name: cls.information for name, cls in BEAM_POLICIES.items()}


def make_beam_policy(name: str, env: BeamEnv, config: BaselineConfig, seed: int = 0):
    if name == "random":
        return UniformRandom(env, seed)
    if name == "max_gain":
        return MaxGain(env)
    if name == "coordinate_descent":
        return CoordinateDescent(env, config)
    if name == "exhaustive":
        return Exhaustive(env, config)
    raise KeyError(name)
