"""Poisson packet traffic, FIFO bit queues and exact per-packet delays (both scenarios).

Timing model (docs/model.md): slot ``t`` spans ``[t T, (t+1) T)``. Packets of ``M`` bits arrive at the
start of their arrival slot. In slot ``t`` a link serves its backlog at the constant rate
``C_t W`` bits/s until the slot ends or the queue empties, and a packet leaves at the instant its
last bit is served, so delays have sub-slot resolution.

State is kept as cumulative counts per link in float64: arrived bits ``A_t = N_t M`` (``N_t`` the
cumulative packet count, exact) and served bits ``S_t = min(A_t, S_{t-1} + C_t W T)``. Because a
queue that empties sets ``S_t`` to the exact value ``A_t``, packet ``n`` leaves in the first slot
with ``S_t >= n M`` with no rounding ambiguity, and delays follow after the episode from the per-slot
counts of arrived and of completed packets, with no loop over packets:

    arrival slot    a_n = min{t : N_t >= n}
    departure slot  c_n = min{t : S_t >= n M}
    delay           (c_n - a_n) T + (n M - S_{c_n - 1}) / (C_{c_n} W)

A packet still queued (fully or partly) when the episode ends has no delay yet; it is listed with
its age at the end, ``(slots - a_n) T``, a lower bound on its delay, so that a statistic can count
every packet (``PacketDelays.all_ms``) instead of leaving the slowest ones out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hodt.config import TrafficConfig
from hodt.envs.seeding import ChunkedDraws, generators

# Slots of arrivals drawn per generator call; fixed so that realizations never depend on batching.
ARRIVAL_CHUNK = 100


def poisson_arrivals(
    traffic: TrafficConfig, num_links: int, purpose: str, seed: int, episodes: list[int], device: torch.device
) -> ChunkedDraws:
    """Per-slot packet arrival counts zeta (E, K), one seeded stream per episode."""
    mean = torch.full(
        (ARRIVAL_CHUNK, num_links), traffic.arrival_rate_pps * traffic.slot_s, dtype=torch.float64
    )

    def draw(generator, _chunk):
        return torch.poisson(mean, generator=generator)

    return ChunkedDraws(generators(purpose, seed, episodes, "arrivals"), draw, ARRIVAL_CHUNK, device,
                        limit=traffic.slots)


@dataclass
class PacketDelays:
    """Delays of delivered packets and ages of undelivered ones, flattened over episodes and links."""

    delay_s: torch.Tensor  # (P,) seconds
    episode: torch.Tensor  # (P,) episode index within the batch
    link: torch.Tensor  # (P,) link index
    arrival_slot: torch.Tensor  # (P,)
    undelivered: torch.Tensor  # (E,) packets still queued (fully or partly) at the end
    pending_age_s: torch.Tensor  # (U,) seconds from arrival to the episode's end, undelivered packets
    pending_episode: torch.Tensor  # (U,) episode index within the batch

    def all_s(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every packet: delivered ones at their delay, undelivered ones at their age at the end
        (a lower bound), with the episode of each: ``(seconds, episode)``."""
        return (torch.cat([self.delay_s, self.pending_age_s]),
                torch.cat([self.episode, self.pending_episode]))

    def episodes(self, rows) -> PacketDelays:
        """The packets of the batch's episodes ``rows``, renumbered 0..len(rows)-1 in that order."""
        rows = torch.as_tensor(list(rows), dtype=torch.long, device=self.episode.device)
        new_index = torch.full((int(self.undelivered.numel()),), -1, dtype=torch.long, device=rows.device)
        new_index[rows] = torch.arange(rows.numel(), device=rows.device)
        keep, pending = torch.isin(self.episode, rows), torch.isin(self.pending_episode, rows)
        return PacketDelays(self.delay_s[keep], new_index[self.episode[keep]], self.link[keep],
                            self.arrival_slot[keep], self.undelivered[rows], self.pending_age_s[pending],
                            new_index[self.pending_episode[pending]])

    @staticmethod
    def joined(parts: list[PacketDelays]) -> PacketDelays:
        """Consecutive batches' packets as one record, episode indices running on."""
        offsets, total = [], 0
        for part in parts:
            offsets.append(total)
            total += int(part.undelivered.numel())
        return PacketDelays(
            delay_s=torch.cat([p.delay_s for p in parts]),
            episode=torch.cat([p.episode + o for p, o in zip(parts, offsets, strict=True)]),
            link=torch.cat([p.link for p in parts]),
            arrival_slot=torch.cat([p.arrival_slot for p in parts]),
            undelivered=torch.cat([p.undelivered for p in parts]),
            pending_age_s=torch.cat([p.pending_age_s for p in parts]),
            pending_episode=torch.cat([p.pending_episode + o for p, o in zip(parts, offsets, strict=True)]),
        )


class BitQueues:
    """Batched FIFO queues in bits for E episodes x K links, with a record for delay accounting."""

    def __init__(self, traffic: TrafficConfig, episodes: int, links: int, device: torch.device):
        self.traffic = traffic
        self.packet_bits = traffic.packet_bits
        self.slot_bits_per_se = traffic.bandwidth_hz * traffic.slot_s  # bits per (bit/s/Hz) per slot
        shape = (episodes, links)
        self.arrived_packets = torch.zeros(shape, dtype=torch.float64, device=device)
        self.served_bits = torch.zeros(shape, dtype=torch.float64, device=device)
        self._arrived_bits = torch.zeros(shape, dtype=torch.float64, device=device)
        self._backlog = torch.zeros(shape, dtype=torch.float64, device=device)
        slots = traffic.slots
        # Per-slot record (T, E, K): cumulative packets, cumulative served bits, spectral efficiency.
        self._cum_packets = torch.zeros((slots, *shape), dtype=torch.float64, device=device)
        self._cum_served = torch.zeros((slots, *shape), dtype=torch.float64, device=device)
        self._se = torch.zeros((slots, *shape), dtype=torch.float64, device=device)
        self.slot = 0

    @property
    def backlog(self) -> torch.Tensor:
        """Queued bits (E, K): after arrivals within a slot, end-of-slot q_t after ``serve``.

        Computed once per change and shared by every reader of the slot: treat it as read-only.
        """
        return self._backlog

    def arrive(self, packets: torch.Tensor) -> None:
        """Add zeta_t packets (E, K) at the start of the current slot."""
        self.arrived_packets += packets
        self._arrived_bits = self.arrived_packets * self.packet_bits
        self._backlog = self._arrived_bits - self.served_bits

    def serve(self, spectral_efficiency: torch.Tensor) -> torch.Tensor:
        """Serve the current slot at C_t (E, K) bit/s/Hz; returns bits served (E, K)."""
        before = self.served_bits
        capacity = spectral_efficiency * self.slot_bits_per_se
        self.served_bits = torch.minimum(self._arrived_bits, before + capacity)
        t = self.slot
        self._cum_packets[t] = self.arrived_packets
        self._cum_served[t] = self.served_bits
        self._se[t] = spectral_efficiency
        self.slot += 1
        self._backlog = self._arrived_bits - self.served_bits
        return self.served_bits - before

    def delays(self) -> PacketDelays:
        """Exact delays of every packet delivered in the slots served so far.

        Packets are listed link by link in FIFO order. Arrival and departure slots come from one
        ``repeat_interleave`` each over per-slot packet counts, with no search per packet.
        """
        slots = self.slot
        E, K = self.arrived_packets.shape
        device = self.arrived_packets.device
        M = self.packet_bits
        if slots == 0:
            empty = torch.zeros(0, dtype=torch.float64, device=device)
            none = torch.zeros(0, dtype=torch.long, device=device)
            return PacketDelays(empty, none, none, none, torch.zeros(E, dtype=torch.float64, device=device),
                                empty, none)
        rows = E * K
        cum_packets = self._cum_packets[:slots].permute(1, 2, 0).reshape(rows, slots)
        cum_served = self._cum_served[:slots].permute(1, 2, 0).reshape(rows, slots)
        se = self._se[:slots].permute(1, 2, 0).reshape(-1)
        # completed[r, t] = #{n : n M <= S_t}; exact, as S_t < n M makes S_t / M round below n
        completed = torch.floor(cum_served / M)
        delivered = completed[:, -1:]
        undelivered = (cum_packets[:, -1:] - delivered).reshape(E, K).sum(dim=1)
        # Arrivals counted only up to each row's delivered total, so both lists hold the same packets.
        arrived = torch.minimum(cum_packets, delivered)
        cell = torch.arange(rows * slots, device=device)  # row * slots + slot

        def cells_of_packets(cumulative):  # packet n of row r -> the cell of min{t : cumulative_t >= n}
            cumulative = cumulative.long()  # exact: whole packet counts
            counts = cumulative.clone()
            counts[:, 1:] -= cumulative[:, :-1]
            return torch.repeat_interleave(cell, counts.reshape(-1))

        departure_cell = cells_of_packets(completed)
        arrival_cell = cells_of_packets(arrived)
        row = torch.div(departure_cell, slots, rounding_mode="floor")
        row_start_cell = row * slots
        departure = departure_cell - row_start_cell
        arrival = arrival_cell - row_start_cell
        per_row = delivered.reshape(-1).long()
        first_packet = torch.cumsum(per_row, 0) - per_row  # index of each row's first packet
        number = torch.arange(1, departure.numel() + 1, device=device) - first_packet.take(row)  # n
        target_bits = number.to(torch.float64) * M
        served_before = torch.where(
            departure > 0, cum_served.reshape(-1).take((departure_cell - 1).clamp(min=0)), 0.0
        )
        departure_rate = se.take(departure_cell) * self.traffic.bandwidth_hz
        within = (target_bits - served_before) / departure_rate.clamp(min=1e-300)
        delay = (departure - arrival).to(torch.float64) * self.traffic.slot_s + within
        # the packets beyond each row's delivered total, by arrival slot: their ages at the end
        pending_cell = cells_of_packets((cum_packets - delivered).clamp(min=0))
        pending_row = torch.div(pending_cell, slots, rounding_mode="floor")
        pending_age = (slots - (pending_cell - pending_row * slots)).to(torch.float64) * self.traffic.slot_s
        return PacketDelays(delay, row // K, row % K, arrival, undelivered, pending_age, pending_row // K)
