"""Joint scheduling and power allocation on a hexagonal cellular layout (paper Sec. III-A).

K = 1 + 3 r (r + 1) pointy-top hexagonal cells (r rings around the centre), one AP and one user
per cell; every AP transmits to its own user on a shared channel. Gains are
``gain[e, j, k] = alpha_{j->k} |beta_{j->k}|^2``, transmitter j to receiver k, with path loss
alpha fixed per episode and Rayleigh fading beta following the Gauss-Markov process
``beta_t = rho beta_{t-1} + sqrt(1 - rho^2) e_t``, ``rho = J0(2 pi f_d T)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from hodt.config import PowerConfig
from hodt.envs import tr38901
from hodt.envs.base import BatchedEnv, Observation, neighbor_table
from hodt.envs.seeding import ChunkedDraws, generators
from hodt.files import check_memory

# Slots of fading innovations drawn per generator call: FADING_CHUNK, fewer where a chunk of one
# episode's float32 normals would pass FADING_CHUNK_BYTES (above 409 links). It depends on K only,
# so realizations never depend on E; the split into chunks is part of the random stream.
FADING_CHUNK = 50
FADING_CHUNK_BYTES = 2**26
OWN_FEATURES = (
    "direct_gain",
    "previous_power_w",
    "backlog_bits",
    "previous_interference_plus_noise_w",
    "previous_spectral_efficiency",
)


def dbm_to_watt(dbm):
    return 10.0 ** ((dbm - 30.0) / 10.0)


def hex_centers(rings: int, cell_radius: float) -> torch.Tensor:
    """AP positions (K, 2) of a pointy-top hexagonal grid: centre first, then ring by ring."""
    cells = []
    for q in range(-rings, rings + 1):
        for r in range(-rings, rings + 1):
            ring = max(abs(q), abs(r), abs(q + r))
            if ring <= rings:
                x = math.sqrt(3.0) * cell_radius * (q + r / 2.0)
                y = 1.5 * cell_radius * r
                cells.append((ring, math.atan2(y, x) % (2 * math.pi), x, y))
    cells.sort(key=lambda c: (c[0], round(c[1], 9)))
    return torch.tensor([(c[2], c[3]) for c in cells], dtype=torch.float64)


def inside_hexagon(offset: torch.Tensor, cell_radius: float) -> torch.Tensor:
    """Whether offsets (..., 2) from a cell centre lie in the pointy-top hexagon of circumradius R."""
    x, y = offset[..., 0].abs(), offset[..., 1].abs()
    return (x <= math.sqrt(3.0) / 2.0 * cell_radius) & (y <= cell_radius - x / math.sqrt(3.0))


def drop_users(config: PowerConfig, generator: torch.Generator) -> torch.Tensor:
    """User offsets (K, 2) from their APs, uniform in the cell and at least min_distance_m away."""
    K, R = config.num_links, config.cell_radius_m
    offsets = torch.zeros(K, 2, dtype=torch.float64)
    missing = torch.ones(K, dtype=torch.bool)
    half_width = math.sqrt(3.0) / 2.0 * R
    scale = torch.tensor([half_width, R], dtype=torch.float64)
    while missing.any():  # rejection sampling; one pass suffices with overwhelming probability
        candidates = (torch.rand(K, 64, 2, generator=generator, dtype=torch.float64) * 2 - 1) * scale
        ok = inside_hexagon(candidates, R) & (candidates.norm(dim=-1) >= config.min_distance_m)
        first = ok.float().argmax(dim=1)
        found = ok.any(dim=1) & missing
        offsets[found] = candidates[found, first[found]]
        missing &= ~found
    return offsets


def path_loss_gain(config: PowerConfig, distance_m: torch.Tensor) -> torch.Tensor:
    """Linear large-scale gain alpha of 128.1 + 37.6 log10(d / km) dB."""
    loss_db = config.pathloss_intercept_db + config.pathloss_slope_db * torch.log10(distance_m / 1e3)
    return 10.0 ** (-loss_db / 10.0)


def fading_correlation(config: PowerConfig) -> float:
    """rho = J0(2 pi f_d T)."""
    argument = torch.tensor(2 * math.pi * config.doppler_hz * config.traffic.slot_s, dtype=torch.float64)
    return float(torch.special.bessel_j0(argument))


def power_levels_w(config: PowerConfig) -> torch.Tensor:
    """The action set: 0 and (levels - 1) powers equally spaced in dB from min to max (W)."""
    steps = config.power_levels - 2
    if steps == 0:
        nonzero = torch.tensor([config.max_power_dbm], dtype=torch.float64)
    else:
        fraction = torch.arange(steps + 1, dtype=torch.float64) / steps
        nonzero = config.min_power_dbm + (config.max_power_dbm - config.min_power_dbm) * fraction
    return torch.cat([torch.zeros(1, dtype=torch.float64), dbm_to_watt(nonzero)])


def fading_chunk(num_links: int) -> int:
    """Slots per fading chunk for K links: 50 up to 409 links, then as many as fit 64 MiB."""
    return max(1, min(FADING_CHUNK, FADING_CHUNK_BYTES // (8 * num_links * num_links)))


def simulator_bytes(config: PowerConfig, episodes: int) -> int:
    """Peak memory of a ``PowerEnv`` of ``episodes`` episodes, from its largest tensors: per episode
    the fading chunk served and the one drawn in the background (float32 normals, their stacked
    copy, float64 gains: 32 bytes a link pair a slot of each chunk), about 24 K x K float64
    matrices of channel state and its neighbor construction at reset, and the queues' per-slot
    records and the per-packet delay accounting. At 1,027 cells one episode of 1000 slots needs
    about 0.5 GiB (0.58 GiB resident measured for 60 slots)."""
    return episodes * sum(_simulator_terms(config).values())


def _simulator_terms(config: PowerConfig) -> dict[str, int]:
    """``simulator_bytes`` of one episode by the field that sizes each term."""
    K, traffic = config.num_links, config.traffic
    fading = 32 * fading_chunk(K) * K * K
    channel = 24 * 8 * K * K
    packets = traffic.slots * K * max(1.0, traffic.arrival_rate_pps * traffic.slot_s)
    records = 3 * 8 * traffic.slots * K + 10 * 8 * int(packets)
    return {"power.rings": fading + channel, "power.traffic.slots": records}


def complex_normal(normals: torch.Tensor) -> torch.Tensor:
    """float32 N(0, 1) pairs -> CN(0, 1) in float64: sqrt(1/2) of them."""
    return normals.double() * math.sqrt(0.5)


def fading_innovations(config: PowerConfig, purpose: str, seed: int, episodes: list[int],
                       device: torch.device, transform=complex_normal) -> ChunkedDraws:
    """CN(0, 1) draws (E, K, K, 2) [real, imaginary] per slot; the first draw is beta_{-1}.

    ``transform`` maps each chunk of the underlying float32 N(0, 1) normals (chunk, E, K, K, 2) in
    the background; None serves them raw. An episode uses slots + 1 draws; more are drawn on demand.
    """
    K = config.num_links

    def draw(generator, chunk):
        # Drawn and buffered in float32 (5x faster than float64 on CPU, half the memory): the fading
        # needs no more than float32 resolution; the state is float64.
        return torch.randn(chunk, K, K, 2, generator=generator)

    gens = generators(purpose, seed, episodes, "fading")
    return ChunkedDraws(gens, draw, fading_chunk(K), device, transform=transform,
                        limit=config.traffic.slots + 1)


class FadingGains:
    """Channel gains alpha |beta_t|^2 (E, K, K) slot by slot, from beta_{-1} on.

    The fading never depends on actions, so a whole chunk of slots is computed in the background
    while the simulator works through the previous one. The recursion runs slot by slot with the
    same in-place operations as a per-slot update, so the gains are bit-identical to one.
    """

    def __init__(self, config: PowerConfig, path_gain: torch.Tensor, purpose: str, seed: int,
                 episodes: list[int], device: torch.device):
        self.rho = fading_correlation(config)
        self._spread = math.sqrt(1.0 - self.rho**2) * math.sqrt(0.5)  # sqrt(1 - rho^2) x CN(0, 1)
        self._path_gain = path_gain
        self._beta: torch.Tensor | None = None  # owned by the background chunk transform
        self._draws = fading_innovations(config, purpose, seed, episodes, device,
                                         transform=self._gains_of_chunk)

    def _gains_of_chunk(self, normals: torch.Tensor) -> torch.Tensor:
        gains = torch.empty(normals.shape[:-1], dtype=torch.float64, device=normals.device)
        for t, normal in enumerate(normals):  # per slot, on cache-sized tensors
            if self._beta is None:
                self._beta = complex_normal(normal)  # beta_{-1}
            else:  # beta <- rho beta + sqrt(1 - rho^2) e, e = sqrt(1/2) x the raw normals
                self._beta.mul_(self.rho).add_(normal, alpha=self._spread)
            squared = self._beta * self._beta  # [..., 0] real^2, [..., 1] imaginary^2
            torch.mul(self._path_gain, squared[..., 0] + squared[..., 1], out=gains[t])
        return gains

    def next(self) -> torch.Tensor:
        return self._draws.next()


@dataclass
class PowerState:
    """Global information handed explicitly to genie baselines (never to local policies)."""

    gain: torch.Tensor  # (E, K, K) this slot, transmitter j -> receiver k
    previous_gain: torch.Tensor  # (E, K, K) last slot's
    backlog: torch.Tensor  # (E, K) bits after arrivals
    noise_w: float
    power_levels_w: torch.Tensor  # (A,)


class PowerEnv(BatchedEnv):
    """Batched joint scheduling + power allocation: actions index ``power_levels_w``."""

    def __init__(
        self,
        config: PowerConfig,
        purpose: str = "evaluation",
        seed: int = 0,
        episodes: list[int] | range = (0,),
        device: torch.device | str = "cpu",
    ):
        episodes = list(episodes)
        terms = _simulator_terms(config)
        lower = f"a lower {max(terms, key=terms.get)}"
        check_memory(simulator_bytes(config, len(episodes)),
                     f"the power simulator of {config.num_links} cells x {len(episodes)} episode(s)",
                     f"use fewer episodes or {lower}" if len(episodes) > 1 else f"use {lower}")
        super().__init__(config.traffic, config.num_links, purpose, seed, episodes, device)
        self.config = config
        self.num_actions = config.power_levels
        self.noise_w = float(dbm_to_watt(torch.tensor(config.noise_dbm, dtype=torch.float64)))
        self.rho = fading_correlation(config)  # as FadingGains uses it; read by tests and diagnostics
        self.levels = power_levels_w(config).to(self.device)
        self.ap_xy = hex_centers(config.rings, config.cell_radius_m)  # (K, 2)

    def _reset_channel(self) -> None:
        c, device = self.config, self.device
        layout = generators(self.purpose, self.seed, self.episode_ids, "layout")
        if c.channel == "paper":
            offsets = torch.stack([drop_users(c, g) for g in layout])  # (E, K, 2)
            self.user_xy = self.ap_xy + offsets
            # distance[e, j, k]: AP j to user k
            distance = (self.ap_xy[None, :, None, :] - self.user_xy[:, None, :, :]).norm(dim=-1)
            self.distance = distance.to(device)
            self.path_gain = path_loss_gain(c, self.distance)  # alpha (E, K, K)
        else:
            self._reset_tr38901(layout)
        direct = torch.diagonal(self.path_gain, dim1=1, dim2=2)  # (E, K)
        relative = self.path_gain / direct[:, None, :]  # [e, j, i] = alpha_{j->i} / alpha_{i->i}
        threshold = 10.0 ** (c.neighbor_threshold_db / 10.0)
        eye = torch.eye(self.num_agents, dtype=torch.bool, device=device)
        coupled = (relative > threshold).transpose(1, 2)  # [e, i, j]: j interferes with i
        adjacent = (coupled | coupled.transpose(1, 2)) & ~eye
        strength = torch.maximum(relative, relative.transpose(1, 2))
        index, mask = neighbor_table(adjacent, strength, c.max_neighbors)
        # Keep only mutual choices, so the relation stays symmetric after the cap.
        # Padding goes to an extra column K, sliced off, so it never overwrites a real neighbor.
        E, K = adjacent.shape[:2]
        chosen = torch.zeros(E, K, K + 1, dtype=torch.bool, device=device)
        chosen.scatter_(2, torch.where(mask, index, K), True)
        chosen = chosen[..., :K]
        index, mask = neighbor_table(chosen & chosen.transpose(1, 2), strength, c.max_neighbors)
        self.neighbor_index, self.neighbor_mask = index, mask
        self._fading = FadingGains(c, self.path_gain, self.purpose, self.seed, self.episode_ids, device)
        self.previous_gain = self._fading.next()  # from beta_{-1}
        self.gain = self._fading.next()
        E, K = self.num_episodes, self.num_agents
        self.previous_power = torch.zeros(E, K, dtype=torch.float64, device=device)
        self.previous_interference = torch.full((E, K), self.noise_w, dtype=torch.float64, device=device)
        self.previous_se = torch.zeros(E, K, dtype=torch.float64, device=device)

    def _reset_tr38901(self, layout: list[torch.Generator]) -> None:
        """Positions, wraparound distances and large-scale gains of each episode from Sionna's 38.901
        model, one drop per episode seeded from its layout stream."""
        c = self.config
        seeds = [int(torch.randint(0, 2**63 - 1, (1,), generator=g)) for g in layout]
        drops = [tr38901.large_scale(c.channel, c.rings, c.inter_site_distance_m, c.carrier_frequency_hz,
                                     c.indoor_probability, seed) for seed in seeds]
        self.ap_xy = drops[0].ap_xy  # Sionna's grid; the same in every episode
        self.user_xy = torch.stack([d.user_xy for d in drops])
        self.distance = torch.stack([d.distance for d in drops]).to(self.device)
        self.path_gain = torch.stack([d.path_gain for d in drops]).to(self.device)

    def _advance_channel(self) -> None:
        self.previous_gain = self.gain
        self.gain = self._fading.next()

    def powers(self, actions: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        return torch.where(active, self.levels.take(actions), 0.0)

    def _transmit(self, actions, active):
        power = self.powers(actions, active)  # (E, K)
        received = torch.bmm(power.unsqueeze(1), self.gain).squeeze(1)  # sum_j gain[e, j, k] p[e, j]
        signal = torch.diagonal(self.gain, dim1=1, dim2=2) * power
        interference = received - signal + self.noise_w
        se = torch.log2(1.0 + signal / interference)
        self.previous_power, self.previous_interference, self.previous_se = power, interference, se
        return se

    def _observe(self) -> Observation:
        own = torch.stack(
            [
                torch.diagonal(self.gain, dim1=1, dim2=2),
                self.previous_power,
                self.backlog,
                self.previous_interference,
                self.previous_se,
            ],
            dim=-1,
        )  # (E, K, 5)
        return Observation(own, self.share(own), self.neighbor_mask, self.slot)

    def global_state(self) -> PowerState:
        return PowerState(self.gain, self.previous_gain, self.backlog, self.noise_w, self.levels)
