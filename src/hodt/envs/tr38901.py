"""Large-scale channels of 3GPP TR 38.901 urban macro (UMa) and urban micro (UMi) for the power
scenario, from Sionna (the optional extra ``sionna``): the hexagonal layout with wraparound, the
line-of-sight state, path loss and shadow fading. hodt keeps its own small-scale Gauss-Markov
fading on top, so observations, actions, rewards and baselines are the paper channel's.

Sionna drops one user per sector of each three-sector site; a cell keeps one of its three users,
chosen uniformly, so its user is uniform over the whole cell, and the site's (co-sited) base station
as its access point. The antennas are single omnidirectional elements: the gains are path loss and
shadowing only, as in the paper's channel.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hodt.errors import UserError

SCENARIOS = ("uma", "umi")
SECTORS = 3  # base stations per site in Sionna's hexagonal grid


@dataclass
class LargeScale:
    """One episode's large-scale channel: AP and user positions (K, 2), the wraparound distance
    (K, K) and the linear gain (K, K) from AP j (row) to user k (column)."""

    ap_xy: torch.Tensor
    user_xy: torch.Tensor
    distance: torch.Tensor
    path_gain: torch.Tensor


def sionna_modules():
    """Sionna's topology and channel modules, or a one-line error naming the extra."""
    try:
        from sionna.phy import config as sionna_config
        from sionna.phy.channel.tr38901 import PanelArray, UMa, UMi
        from sionna.sys import gen_hexgrid_topology
    except ImportError as error:
        raise UserError("power.channel=uma and umi need Sionna: install the extra with "
                        f"`uv sync --extra sionna` ({error})") from None
    return sionna_config, gen_hexgrid_topology, {"uma": UMa, "umi": UMi}, PanelArray


def large_scale(scenario: str, rings: int, inter_site_distance_m: float, carrier_frequency_hz: float,
                indoor_probability: float, seed: int) -> LargeScale:
    """One drop of ``scenario``'s network of ``rings`` rings of cells around a centre one from
    Sionna, its random numbers all from ``seed``; the caller's torch random state is left as it was.
    ``inter_site_distance_m`` 0 takes the scenario's (UMa 500 m, UMi 200 m); the minimum distance
    and the heights are always the scenario's (TR 38.901 Table 7.2-1)."""
    sionna_config, gen_hexgrid_topology, channels, PanelArray = sionna_modules()
    torch_state = torch.random.get_rng_state()
    try:
        sionna_config.seed = seed  # reseeds Sionna's generators and torch's default one
        drop = gen_hexgrid_topology(1, rings, 1, scenario, isd=inter_site_distance_m or None,
                                    indoor_probability=indoor_probability, precision="double", device="cpu")
        ut_loc, bs_loc, ut_orientations, bs_orientations, ut_velocities, indoor, _, bs_virtual = drop
        cells = bs_loc.shape[1] // SECTORS
        chosen = torch.randint(0, SECTORS, (cells,), generator=sionna_config.torch_rng("cpu"))
        users = torch.arange(cells) * SECTORS + chosen  # user u sits in sector u
        sites = torch.arange(cells) * SECTORS
        antenna = PanelArray(num_rows_per_panel=1, num_cols_per_panel=1, polarization="single",
                             polarization_type="V", antenna_pattern="omni",
                             carrier_frequency=carrier_frequency_hz, precision="double", device="cpu")
        channel = channels[scenario](carrier_frequency=carrier_frequency_hz, o2i_model="low",
                                     ut_array=antenna, bs_array=antenna, direction="downlink",
                                     precision="double", device="cpu")
        virtual = bs_virtual[:, sites][:, :, users]  # (1, K APs, K users, 3)
        channel.set_topology(ut_loc[:, users], bs_loc[:, sites], ut_orientations[:, users],
                             bs_orientations[:, sites], ut_velocities[:, users], indoor[:, users],
                             bs_virtual_loc=virtual)
        lsp = channel.sample_lsp()
    finally:
        torch.random.set_rng_state(torch_state)
    gain = 10.0 ** (-lsp.pathloss[0] / 10.0) * lsp.sf[0]  # (K APs, K users), downlink: tx = AP
    distance = (virtual[0, ..., :2] - ut_loc[0, users, :2][None]).norm(dim=-1)  # to the nearest image
    return LargeScale(bs_loc[0, sites, :2].clone(), ut_loc[0, users, :2].clone(), distance, gain)
