"""The 3GPP TR 38.901 channels of the power scenario (power.channel = uma | umi), from Sionna.

Skipped where the extra ``sionna`` is not installed; the refusal without it is tested either way.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from hodt.config import PowerConfig, validate
from hodt.envs.power import PowerEnv
from hodt.errors import UserError


def tr38901_config(channel: str = "uma", **fields) -> PowerConfig:
    return dataclasses.replace(PowerConfig(), channel=channel, **fields)


def test_without_sionna_the_channel_is_refused_in_one_line_naming_the_extra(monkeypatch):
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None)
    with pytest.raises(UserError, match=r"uv sync --extra sionna") as refused:
        validate(tr38901_config("umi"))
    assert "\n" not in str(refused.value)
    validate(PowerConfig())  # the paper's channel needs nothing


def test_a_field_the_chosen_channel_does_not_read_is_refused(monkeypatch):
    monkeypatch.setattr("importlib.util.find_spec", lambda name: object())
    with pytest.raises(UserError, match=r"cell_radius_m is not read by channel=uma"):
        validate(tr38901_config("uma", cell_radius_m=250.0), "")
    with pytest.raises(UserError, match=r"power.indoor_probability is not read by power.channel=paper"):
        validate(dataclasses.replace(PowerConfig(), indoor_probability=0.8), "power.")
    validate(tr38901_config("umi", inter_site_distance_m=300.0, indoor_probability=0.8))


sionna = pytest.importorskip("sionna", reason="the extra sionna is not installed")


def reset(config: PowerConfig, episodes, seed: int = 7) -> PowerEnv:
    env = PowerEnv(config, "evaluation", seed, list(episodes))
    env.reset()
    return env


@pytest.mark.parametrize("channel", ["uma", "umi"])
def test_an_episode_has_the_same_gains_bit_for_bit_whatever_it_is_batched_with(channel):
    config = tr38901_config(channel)
    pair = reset(config, [0, 1])
    alone = reset(config, [1])
    again = reset(config, [0, 1])
    assert torch.equal(pair.path_gain[1], alone.path_gain[0])
    assert torch.equal(pair.path_gain, again.path_gain) and torch.equal(pair.gain, again.gain)
    assert not torch.equal(pair.path_gain[0], pair.path_gain[1])
    assert not torch.equal(reset(config, [0], seed=8).path_gain[0], pair.path_gain[0])


def test_a_drop_leaves_the_callers_torch_random_state_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    reset(tr38901_config(), [0])
    assert torch.equal(torch.rand(3), expected)


def test_the_gains_are_sionnas_coupling_loss_of_the_same_drop():
    """The backend's gain from AP j to user k is 10^(-CL/10), CL Sionna's coupling loss of the
    path gain -PL + SF (dB) that its UMa model samples for the same topology and seed."""
    from sionna.phy import config as sionna_config
    from sionna.phy.channel.tr38901 import PanelArray, UMa
    from sionna.sys import coupling_loss_db, gen_hexgrid_topology

    from hodt.envs import tr38901

    config = tr38901_config("uma", rings=1, indoor_probability=0.5)
    drop = tr38901.large_scale("uma", 1, 0.0, config.carrier_frequency_hz, config.indoor_probability, seed=11)
    with torch.random.fork_rng():  # Sionna's seed reseeds torch's default generator too
        sionna_config.seed = 11
        ut, bs, ut_o, bs_o, ut_v, indoor, _, virtual = gen_hexgrid_topology(
            1, 1, 1, "uma", indoor_probability=0.5, precision="double", device="cpu")
        users = torch.arange(7) * 3 + torch.randint(0, 3, (7,), generator=sionna_config.torch_rng("cpu"))
        sites = torch.arange(7) * 3
        antenna = PanelArray(num_rows_per_panel=1, num_cols_per_panel=1, polarization="single",
                             polarization_type="V", antenna_pattern="omni", carrier_frequency=2e9,
                             precision="double", device="cpu")
        model = UMa(carrier_frequency=2e9, o2i_model="low", ut_array=antenna, bs_array=antenna,
                    direction="downlink", precision="double", device="cpu")
        model.set_topology(ut[:, users], bs[:, sites], ut_o[:, users], bs_o[:, sites], ut_v[:, users],
                           indoor[:, users], bs_virtual_loc=virtual[:, sites][:, :, users])
        lsp = model.sample_lsp()
    coupling = coupling_loss_db(-lsp.pathloss[0] + 10 * torch.log10(lsp.sf[0]), precision="double")
    assert torch.allclose(drop.path_gain, 10 ** (-coupling / 10), rtol=1e-12, atol=0)
    assert torch.equal(drop.user_xy, ut[0, users, :2])
    # every user in its own cell: its AP is its nearest (images included)
    assert torch.equal(drop.distance.argmin(dim=0), torch.arange(7))


def _mean_interference_db(config: PowerConfig, drops: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per drop and cell, the interference the cell's user receives at full power from every
    other AP (dB); and whether the cell is on the outer ring."""
    env = reset(config, range(drops), seed=3)
    gain = env.path_gain  # (E, K APs, K users)
    received = gain.sum(dim=1) - torch.diagonal(gain, dim1=1, dim2=2)
    radius = env.ap_xy.norm(dim=-1)
    return 10 * torch.log10(received), radius > radius.max() * 0.9


def test_wraparound_makes_edge_cells_see_the_interference_centre_cells_see():
    tr, outer = _mean_interference_db(tr38901_config("uma", indoor_probability=0.0), drops=40)
    centre, edge = tr[:, 0], tr[:, outer]
    standard_error = math.sqrt(centre.var() / centre.numel() + edge.var() / edge.numel())
    assert abs(centre.mean() - edge.mean()) < 3 * standard_error
    # the paper's layout has no wraparound: there the edge cells are far quieter
    paper, outer = _mean_interference_db(PowerConfig(), drops=40)
    assert paper[:, 0].mean() - paper[:, outer].mean() > 3.0
