"""Baselines of the power-allocation scenario (paper Sec. IV-A)."""

from __future__ import annotations

import torch

from hodt.baselines.policy import GlobalPolicy, LocalPolicy, UniformRandom
from hodt.baselines.wmmse import polish_levels, quantize_power, wmmse
from hodt.config import BaselineConfig
from hodt.envs.power import PowerEnv, PowerState


class FullPower(LocalPolicy):
    """Every AP transmits at the largest power level (the simulator silences empty queues)."""

    def __init__(self, env: PowerEnv):
        self.action = env.num_actions - 1

    def act(self, observation):
        E, K, _ = observation.own.shape
        return torch.full((E, K), self.action, dtype=torch.long, device=observation.own.device)


class ITLinQ(GlobalPolicy):
    """Information-theoretic link scheduling (Naderializadeh and Avestimehr, 2014).

    Links are visited in decreasing backlog; a link is scheduled at full power if, with every link
    scheduled before it, both INR_{j->i} <= M SNR_i^eta and INR_{i->j} <= M SNR_j^eta, and stays
    silent otherwise. SNR and INR use the current gains at full power. It needs only each link's
    own SNR and its INRs toward higher-priority links, measurable locally; here the simulator hands
    them over as gains.
    """

    def __init__(self, env: PowerEnv, config: BaselineConfig):
        self.m = 10.0 ** (config.itlinq_m_db / 10.0)
        self.eta = config.itlinq_eta
        self.full = env.num_actions - 1

    def act(self, state: PowerState):
        p = state.power_levels_w[-1]
        inr = state.gain * p / state.noise_w  # [e, j, i]: INR of transmitter j at receiver i
        snr = torch.diagonal(inr, dim1=1, dim2=2)  # (E, K)
        limit = self.m * snr.pow(self.eta)
        E, K = snr.shape
        # compatible[e, i, j]: links i and j may be on together
        compatible = (inr.transpose(1, 2) <= limit[:, :, None]) & (inr <= limit[:, None, :])
        order = torch.argsort(-state.backlog, dim=1, stable=True)
        scheduled = torch.zeros(E, K, dtype=torch.bool, device=snr.device)
        rows = torch.arange(E, device=snr.device)
        for rank in range(K):  # greedy in priority order: each decision depends on the earlier ones
            i = order[:, rank]
            clash = (scheduled & ~compatible[rows, i]).any(dim=1)
            scheduled[rows, i] = (state.backlog[rows, i] > 0) & ~clash
        return torch.where(scheduled, self.full, 0)


class IdealWMMSE(GlobalPolicy):
    """Queue-weighted WMMSE on the current slot's global CSI, mapped to the discrete levels, then
    (``baselines.wmmse_polish_sweeps``) polished by discrete coordinate ascent."""

    use_previous_gain = False

    def __init__(self, env: PowerEnv, config: BaselineConfig):
        self.max_iters, self.tol = config.wmmse_max_iters, config.wmmse_tol
        self.polish_sweeps = config.wmmse_polish_sweeps

    def act(self, state: PowerState):
        gain = state.previous_gain if self.use_previous_gain else state.gain
        weights = state.backlog / state.backlog.amax(dim=1, keepdim=True).clamp(min=1.0)
        power = wmmse(
            gain, weights, state.power_levels_w[-1], state.noise_w, max_iters=self.max_iters, tol=self.tol
        )
        index = quantize_power(power, state.power_levels_w)
        if self.polish_sweeps:
            levels = state.power_levels_w
            index = polish_levels(gain, weights, levels, state.noise_w, index, self.polish_sweeps)
        return index


class DelayedWMMSE(IdealWMMSE):
    """The same solver on the previous slot's channel (one-slot-delayed global CSI)."""

    use_previous_gain = True


POWER_METHODS = ("full_power", "random_power", "itlinq", "wmmse", "delayed_wmmse")


def make_power_policy(name: str, env: PowerEnv, config: BaselineConfig, seed: int = 0):
    if name == "full_power":
        return FullPower(env)
    if name == "random_power":
        return UniformRandom(env, seed)
    if name == "itlinq":
        return ITLinQ(env, config)
    if name == "wmmse":
        return IdealWMMSE(env, config)
    if name == "delayed_wmmse":
        return DelayedWMMSE(env, config)
    raise KeyError(name)
