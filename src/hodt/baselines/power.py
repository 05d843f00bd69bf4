"""Baselines of the power-allocation scenario (paper Sec. IV-A)."""

from __future__ import annotations

import torch

from hodt.baselines.policy import GlobalPolicy, LocalPolicy, UniformRandom
from hodt.baselines.wmmse import polish_levels, quantize_power, wmmse
from hodt.config import BaselineConfig
from hodt.envs.power import PowerEnv, PowerState


class FullPower(LocalPolicy):
    """Every AP transmits at the largest power level (the simulator silences empty queues)."""

    information = "local"

    def __init__(self, env: PowerEnv):
        self.action = env.num_actions - 1

    def act(self, observation):
        E, K, _ = observation.own.shape
        return torch.full((E, K), self.action, dtype=torch.long, device=observation.own.device)


def itlinq_schedule(gain: torch.Tensor, backlog: torch.Tensor, power_w, noise_w: float, m: float,
                    eta: float, own_snr: bool = False) -> torch.Tensor:
    """ITLinQ's greedy schedule (E, K) of booleans: links in decreasing backlog, each scheduled iff
    it is compatible with every link scheduled before it and its queue is non-empty.

    Candidate i and scheduled j are compatible when INR_{j->i} <= M SNR_i^eta and
    INR_{i->j} <= M SNR_j^eta (``own_snr`` false: each test against its victim's SNR), or
    INR_{j->i} <= M SNR_i^eta and INR_{i->j} <= M SNR_i^eta (``own_snr`` true: both against the
    candidate's own SNR, as in Naderializadeh and Avestimehr 2014). SNR and INR at ``power_w``.
    """
    inr = gain * power_w / noise_w  # [e, j, i]: INR of transmitter j at receiver i
    snr = torch.diagonal(inr, dim1=1, dim2=2)  # (E, K)
    limit = m * snr.pow(eta)
    E, K = snr.shape
    # compatible[e, i, j]: candidate i may join scheduled j
    victim = limit[:, :, None] if own_snr else limit[:, None, :]
    compatible = (inr.transpose(1, 2) <= limit[:, :, None]) & (inr <= victim)
    order = torch.argsort(-backlog, dim=1, stable=True)
    scheduled = torch.zeros(E, K, dtype=torch.bool, device=snr.device)
    rows = torch.arange(E, device=snr.device)
    for rank in range(K):  # greedy in priority order: each decision depends on the earlier ones
        i = order[:, rank]
        clash = (scheduled & ~compatible[rows, i]).any(dim=1)
        scheduled[rows, i] = (backlog[rows, i] > 0) & ~clash
    return scheduled


class ITLinQ(GlobalPolicy):
    """Information-theoretic link scheduling (after Naderializadeh and Avestimehr, 2014).

    Links are visited in decreasing backlog; a link is scheduled at full power if, with every link
    scheduled before it, both INR_{j->i} <= M SNR_i^eta and INR_{i->j} <= M SNR_j^eta, and stays
    silent otherwise. SNR and INR use the current gains at full power. A genie: it is handed the
    current slot's gains of every pair and every link's backlog (the order of visits is global).
    """

    information = "genie"
    use_previous_gain = False  # true: decide on the previous slot's gains (delayed ITLinQ)
    own_snr = False  # true: both tests against the candidate's own SNR (the original paper's form)
    m_field, eta_field = "itlinq_m_db", "itlinq_eta"  # the BaselineConfig fields of M and eta

    def __init__(self, env: PowerEnv, config: BaselineConfig):
        self.m = 10.0 ** (getattr(config, self.m_field) / 10.0)
        self.eta = getattr(config, self.eta_field)
        self.full = env.num_actions - 1

    def act(self, state: PowerState):
        gain = state.previous_gain if self.use_previous_gain else state.gain
        scheduled = itlinq_schedule(gain, state.backlog, state.power_levels_w[-1], state.noise_w, self.m,
                                    self.eta, self.own_snr)
        return torch.where(scheduled, self.full, 0)


class ITLinQOwnSNR(ITLinQ):
    """The original paper's test: candidate i joins iff, for every scheduled j, both
    INR_{j->i} <= M SNR_i^eta and INR_{i->j} <= M SNR_i^eta (its own SNR on both). Genie, as ITLinQ."""

    own_snr = True
    m_field, eta_field = "itlinq_own_snr_m_db", "itlinq_own_snr_eta"


class DelayedITLinQ(ITLinQ):
    """ITLinQ's rule on the previous slot's gains with the current backlogs (the information of
    delayed WMMSE: one-slot-delayed global CSI; slot 0 uses the channel of slot -1)."""

    information = "delayed"
    use_previous_gain = True
    m_field, eta_field = "delayed_itlinq_m_db", "delayed_itlinq_eta"


class IdealWMMSE(GlobalPolicy):
    """Queue-weighted WMMSE on the current slot's global CSI, mapped to the discrete levels, then
    (``baselines.wmmse_polish_sweeps``) polished by discrete coordinate ascent."""

    information = "genie"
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

    information = "delayed"
    use_previous_gain = True


# method -> policy class; make_power_policy builds each
POWER_POLICIES = {
    "full_power": FullPower,
    "random_power": UniformRandom,
    "itlinq": ITLinQ,
    "itlinq_own_snr": ITLinQOwnSNR,
    "delayed_itlinq": DelayedITLinQ,
    "wmmse": IdealWMMSE,
    "delayed_wmmse": DelayedWMMSE,
}
POWER_METHODS = tuple(POWER_POLICIES)
# what each method reads: genie (the current slot's global state), delayed (the previous slot's
# global channel), local (its own and its neighbors' measurements only)
POWER_INFORMATION = {name: cls.information for name, cls in POWER_POLICIES.items()}


def make_power_policy(name: str, env: PowerEnv, config: BaselineConfig, seed: int = 0):
    if name == "full_power":
        return FullPower(env)
    if name == "random_power":
        return UniformRandom(env, seed)
    if name in POWER_POLICIES:
        return POWER_POLICIES[name](env, config)
    raise KeyError(name)
