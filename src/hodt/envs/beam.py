"""Coordinated beamforming in a ring of inward-facing sectors (paper Sec. III-B, IV-B).

K APs sit at the vertices of a regular polygon whose side is the inter-site distance; AP k's
120-degree sector faces the ring centre. Each slot an AP is silent (action 0) or transmits at the
fixed power P on one of B beams (actions 1..B) that tile its sector. Users random-walk inside a
placement region (a narrow cell-edge band around boresight by default), so channels are temporally
correlated. There is no small-scale fading: a channel is an antenna gain over a path loss.

``received[e, j, a, k] = P G(a, theta_{j->k}) / l(d_{j->k})`` is the power user k would receive
from AP j if AP j took action a; every quantity of the model (signal, per-source interference
I_{j->k}, spectral efficiency, the genie objective) is read from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hodt.config import BeamConfig
from hodt.envs.base import BatchedEnv, Observation
from hodt.envs.seeding import ChunkedDraws, generators

MOBILITY_CHUNK = 100
TRANSMIT_POWER_W = 1.0  # only P / sigma^2 matters; sigma^2 is calibrated from the edge SNR


def beam_centers_deg(config: BeamConfig) -> torch.Tensor:
    """Centre of beam b = 1..B relative to boresight: -W_s/2 + W_b/2 + W_b (b - 1)."""
    b = torch.arange(config.beams, dtype=torch.float64)
    return -config.sector_width_deg / 2 + config.beam_width_deg / 2 + config.beam_width_deg * b


def peak_gain_db(config: BeamConfig) -> float:
    """Beam peak gain over an omnidirectional antenna: sector width / beam width (120/15 = 9 dB)."""
    return 10.0 * math.log10(config.sector_width_deg / config.beam_width_deg)


def beam_gain(config: BeamConfig, theta_deg: torch.Tensor) -> torch.Tensor:
    """G(a, theta) for a = 0..B: (..., B + 1), linear, relative to omni; G(0, .) = 0 (silent).

    Parabolic main lobe in dB, -3 dB at +-W_b/2 from the beam centre, floored ``sidelobe_floor_db``
    below the peak; outside the sector (behind the antenna) only the floor remains.
    """
    peak = peak_gain_db(config)
    offset = theta_deg[..., None] - beam_centers_deg(config).to(theta_deg.device)  # (..., B)
    main = peak - 12.0 * (offset / config.beam_width_deg) ** 2
    floor = peak - config.sidelobe_floor_db
    gain_db = torch.clamp(main, min=floor)
    outside = theta_deg.abs() > config.sector_width_deg / 2
    gain_db = torch.where(outside[..., None], torch.full_like(gain_db, floor), gain_db)
    gain = 10.0 ** (gain_db / 10.0)
    return torch.cat([torch.zeros_like(gain[..., :1]), gain], dim=-1)


def noise_power_w(config: BeamConfig) -> float:
    """sigma^2 such that the SNR at distance R equals edge_snr_db (omni antenna or beam peak)."""
    reference_gain_db = 0.0 if config.snr_reference == "omni" else peak_gain_db(config)
    path = config.cell_radius_m**config.pathloss_exponent
    return TRANSMIT_POWER_W * 10 ** (reference_gain_db / 10) / path / 10 ** (config.edge_snr_db / 10)


def ring_geometry(config: BeamConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """AP positions (K, 2) and boresight directions (K,) in radians, pointing at the ring centre."""
    K = config.aps
    radius = config.inter_site_distance_m / (2 * math.sin(math.pi / K))
    phi = 2 * math.pi * torch.arange(K, dtype=torch.float64) / K
    positions = radius * torch.stack([torch.cos(phi), torch.sin(phi)], dim=-1)
    return positions, phi + math.pi


def placement_bounds(config: BeamConfig) -> tuple[tuple[float, float], tuple[float, float]]:
    """(angle low, high) in degrees from boresight and (distance low, high) in metres."""
    R = config.cell_radius_m
    if config.users == "edge_band":
        half = config.band_half_width_deg
        return (-half, half), (config.band_inner_fraction * R, R)
    half = config.sector_width_deg / 2
    return (-half, half), (min(config.min_distance_m, R), R)


def reflect(x: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """Fold x back into [low, high] (a random walk reflected at the region's edges)."""
    if high <= low:
        return torch.full_like(x, low)
    span = high - low
    y = torch.remainder(x - low, 2 * span)
    return low + torch.where(y > span, 2 * span - y, y)


@dataclass
class BeamState:
    """Global information handed explicitly to genie baselines (never to local policies)."""

    received: torch.Tensor  # (E, K, A, K): power at user k from AP j taking action a
    backlog: torch.Tensor  # (E, K) bits after arrivals
    noise_w: float


def own_feature_names(config: BeamConfig) -> tuple[str, ...]:
    beams = tuple(f"beam_gain_{b}" for b in range(1, config.beams + 1))
    return beams + ("distance_m", "backlog_bits", "previous_action", "previous_spectral_efficiency",
                    "previous_interference_w", "previous_interference_from_neighbor_1_w",
                    "previous_interference_from_neighbor_2_w")


SHARED_FEATURES = ("previous_spectral_efficiency", "previous_action", "backlog_bits")


def spectral_efficiency(received: torch.Tensor, actions: torch.Tensor, noise_w: float):
    """SE (E, N, K) and per-source power (E, N, K_tx, K_rx) of joint actions (E, N, K)."""
    E, K, A, _ = received.shape
    N = actions.shape[1]
    index = actions[..., None, None].expand(E, N, K, 1, K)
    power = received.unsqueeze(1).expand(E, N, K, A, K).gather(3, index).squeeze(3)  # (E,N,K,K)
    signal = torch.diagonal(power, dim1=-2, dim2=-1)  # (E, N, K)
    interference = power.sum(dim=-2) - signal
    return torch.log2(1.0 + signal / (interference + noise_w)), power


class BeamEnv(BatchedEnv):
    """Batched ring of sectors: actions are 0 (silent) or a beam 1..B."""

    def __init__(self, config: BeamConfig, purpose: str = "evaluation", seed: int = 0,
                 episodes: list[int] | range = (0,), device: torch.device | str = "cpu"):
        super().__init__(config.traffic, config.aps, purpose, seed, list(episodes), device)
        self.config = config
        self.num_actions = config.beams + 1
        self.noise_w = noise_power_w(config)
        self.ap_xy, self.boresight = ring_geometry(config)
        (self._angle_low, self._angle_high), (self._dist_low, self._dist_high) = placement_bounds(config)

    # --- user placement and mobility ----------------------------------------------------------
    def _initial_users(self) -> tuple[torch.Tensor, torch.Tensor]:
        angles, distances = [], []
        for generator in generators(self.purpose, self.seed, self.episode_ids, "layout"):
            u = torch.rand(2, self.num_agents, generator=generator, dtype=torch.float64)
            angles.append(self._angle_low + (self._angle_high - self._angle_low) * u[0])
            low2, high2 = self._dist_low**2, self._dist_high**2  # uniform in area
            distances.append(torch.sqrt(low2 + (high2 - low2) * u[1]))
        return torch.stack(angles).to(self.device), torch.stack(distances).to(self.device)

    def _mobility(self) -> ChunkedDraws:
        shape = (MOBILITY_CHUNK, self.num_agents, 2)

        def draw(generator, _chunk):
            return torch.randn(shape, generator=generator, dtype=torch.float64)

        gens = generators(self.purpose, self.seed, self.episode_ids, "mobility")
        return ChunkedDraws(gens, draw, MOBILITY_CHUNK, self.device, limit=self.traffic.slots)

    def _place(self) -> None:
        """User positions from (angle, distance) and the received-power table of this slot."""
        c = self.config
        ap = self.ap_xy.to(self.device)
        direction = self.boresight.to(self.device) + torch.deg2rad(self.user_angle)  # (E, K)
        self.user_xy = ap + self.user_distance[..., None] * torch.stack(
            [torch.cos(direction), torch.sin(direction)], dim=-1)  # (E, K, 2)
        delta = self.user_xy[:, None, :, :] - ap[None, :, None, :]  # [e, j, k]: AP j -> user k
        self.distance = delta.norm(dim=-1).clamp(min=1.0)
        bearing = torch.atan2(delta[..., 1], delta[..., 0]) - self.boresight.to(self.device)[None, :, None]
        self.theta_deg = torch.rad2deg(torch.atan2(torch.sin(bearing), torch.cos(bearing)))
        gain = beam_gain(c, self.theta_deg)  # (E, K, K, A) [e, j, k, a]
        path = self.distance ** (-c.pathloss_exponent)
        self.received = (TRANSMIT_POWER_W * gain * path[..., None]).permute(0, 1, 3, 2).contiguous()

    def _reset_channel(self) -> None:
        E, K = self.num_episodes, self.num_agents
        self.user_angle, self.user_distance = self._initial_users()
        self._steps = self._mobility()
        ring = torch.arange(K, device=self.device)
        index = torch.stack([(ring - 1) % K, (ring + 1) % K], dim=-1)  # neighbors: ring order
        self.neighbor_index = index.expand(E, K, 2).clone()
        self.neighbor_mask = torch.ones(E, K, 2, dtype=torch.bool, device=self.device)
        self._place()
        zeros = torch.zeros(E, K, dtype=torch.float64, device=self.device)
        self.previous_action = zeros.clone()
        self.previous_se = zeros.clone()
        self.previous_interference = zeros.clone()
        self.previous_neighbor_interference = torch.zeros(E, K, 2, dtype=torch.float64, device=self.device)

    def _advance_channel(self) -> None:
        c = self.config
        step = self._steps.next()  # (E, K, 2)
        angle = self.user_angle + c.step_deg * step[..., 0]
        distance = self.user_distance + c.step_m * step[..., 1]
        self.user_angle = reflect(angle, self._angle_low, self._angle_high)
        self.user_distance = reflect(distance, self._dist_low, self._dist_high)
        self._place()

    def _transmit(self, actions, active):
        effective = torch.where(active, actions, 0)
        se, power = spectral_efficiency(self.received, effective[:, None, :], self.noise_w)
        se, power = se[:, 0], power[:, 0]  # (E, K), (E, K_tx, K_rx)
        signal = torch.diagonal(power, dim1=-2, dim2=-1)
        self.previous_action = effective.to(torch.float64)
        self.previous_se = se
        self.previous_interference = power.sum(dim=-2) - signal
        from_neighbor = power.transpose(1, 2)  # [e, k, j] = I_{j->k}
        self.previous_neighbor_interference = torch.gather(from_neighbor, 2, self.neighbor_index)
        return se

    def _observe(self) -> Observation:
        direct = torch.diagonal(self.theta_deg, dim1=1, dim2=2)  # (E, K)
        beam_gains = beam_gain(self.config, direct)[..., 1:]  # (E, K, B)
        distance = torch.diagonal(self.distance, dim1=1, dim2=2)
        own = torch.cat([
            beam_gains,
            torch.stack([distance, self.backlog, self.previous_action, self.previous_se,
                         self.previous_interference], dim=-1),
            self.previous_neighbor_interference,
        ], dim=-1)  # (E, K, B + 7)
        shared = torch.stack([self.previous_se, self.previous_action, self.backlog], dim=-1)
        return Observation(own, self.share(shared), self.neighbor_mask, self.slot)

    def neighborhood_sum(self, values):
        total = super().neighborhood_sum(values)
        # u_k = u_0 - q_k, so r_k = |D(k)| u_0 - sum_{i in D(k)} q_i; the reward is -total + offset
        return total - self.config.reward_offset_bits * (1 + self.neighbor_mask.sum(dim=-1))

    def global_state(self) -> BeamState:
        return BeamState(self.received, self.backlog, self.noise_w)
