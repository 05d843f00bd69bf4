"""The batched beamforming simulator against a per-AP Python reference, plus its invariants."""

from __future__ import annotations

import math

import pytest
import torch

from hodt.cli import main
from hodt.config import load
from hodt.envs.beam import (
    SHARED_FEATURES,
    BeamEnv,
    beam_centers_deg,
    beam_gain,
    noise_power_w,
    own_feature_names,
    peak_gain_db,
    reflect,
    ring_geometry,
    spectral_efficiency,
)
from hodt.errors import UserError
from reference_beam import ap_positions, bounds, fold, gain, gain_db, noise_w, simulate
from reference_beam import close as reference_close

RTOL = 1e-9


def beam(**overrides):
    """A beam config with short episodes."""
    values = {"beam.traffic.slots": 30}
    values.update(overrides)
    return load(overrides=values).beam


def random_actions(slots: int, episodes: int, aps: int, actions: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(actions, (slots, episodes, aps), generator=generator)


def close(actual, expected, rtol=RTOL, atol=0.0) -> None:
    reference_close(actual, expected, rtol=rtol, atol=atol)


def own_atol(config) -> list[float]:
    """Per-feature absolute tolerance of O_k (gains ~1, distances ~100 m, backlogs ~1e6 bits, W ~1e-5)."""
    B = config.beams
    return [1e-12] * B + [1e-9, 1e-6, 0.0, 1e-12, 1e-18, 1e-18, 1e-18]


def close_own(config, actual, expected) -> None:
    actual = torch.as_tensor(actual, dtype=torch.float64)
    expected = torch.as_tensor(expected, dtype=torch.float64)
    for f, atol in enumerate(own_atol(config)):
        close(actual[..., f], expected[..., f], atol=atol)


def run_env(env: BeamEnv, actions: torch.Tensor):
    """Step ``env`` through ``actions``; record what the env exposes before and after each step."""
    records = []
    observation = env.reset()
    for t in range(actions.shape[0]):
        before = {
            "angle": env.user_angle.clone(),
            "distance_user": env.user_distance.clone(),
            "user_xy": env.user_xy.clone(),
            "distance": env.distance.clone(),
            "theta": env.theta_deg.clone(),
            "received": env.received.clone(),
            "backlog": env.backlog.clone(),
            "own": observation.own.clone(),
            "neighbors": observation.neighbors.clone(),
            "mask": observation.neighbor_mask.clone(),
            "slot": observation.slot,
        }
        step = env.step(actions[t])
        after = {"action": env.previous_action.clone(), "interference": env.previous_interference.clone()}
        records.append((before, step, after))
        observation = step.observation
        assert step.done == (t == actions.shape[0] - 1)
    return records


def delays_by_link(delays, E: int, K: int):
    out = [[[] for _ in range(K)] for _ in range(E)]
    for d, e, k, a in zip(delays.delay_s.tolist(), delays.episode.tolist(), delays.link.tolist(),
                          delays.arrival_slot.tolist(), strict=True):
        out[e][k].append((a, d))
    for row in out:
        for pairs in row:
            pairs.sort()
    return out


# --- the batched env equals the per-AP reference ------------------------------------------------------


CASES = {
    "default": ({}, 30),
    # heavy traffic, whole-cell users, SNR at the beam peak, a reward offset, across a draw chunk
    "cell-heavy": ({"beam.traffic.arrival_rate_pps": 40.0, "beam.users": "cell",
                    "beam.snr_reference": "beam_peak", "beam.reward_offset_bits": 2e6,
                    "beam.traffic.slots": 110}, 110),
    "wide-band-floor20": ({"beam.traffic.arrival_rate_pps": 25.0, "beam.band_half_width_deg": 30.0,
                           "beam.sidelobe_floor_db": 20.0}, 30),
}


@pytest.mark.parametrize("case", list(CASES))
def test_env_matches_reference_step_for_step(case):
    overrides, slots = CASES[case]
    config = beam(**overrides)
    episodes, purpose, seed = [1, 4], "dataset", 7
    E, K, A = len(episodes), config.aps, config.beams + 1
    env = BeamEnv(config, purpose, seed, episodes)
    actions = random_actions(slots, E, K, A, seed=3)
    records = run_env(env, actions)
    ref = simulate(config, purpose, seed, episodes, actions)
    assert len(ref.slots) == slots

    for t, ((before, step, after), slot) in enumerate(zip(records, ref.slots, strict=True)):
        assert before["slot"] == t
        close(before["angle"], slot.user_angle, atol=1e-12)
        close(before["distance_user"], slot.user_distance)
        close(before["user_xy"], slot.user_xy, atol=1e-9)
        close(before["distance"], slot.distance)
        close(before["theta"], slot.theta, atol=1e-9)
        close(before["received"], slot.received, atol=1e-20)  # [e, j, a, k]
        close(before["backlog"], slot.backlog, atol=1e-6)
        assert before["own"].shape == (E, K, len(own_feature_names(config)))
        close_own(config, before["own"], slot.own)
        assert before["neighbors"].shape == (E, K, 2, len(SHARED_FEATURES))
        assert bool(before["mask"].all())
        close(before["neighbors"][..., 0], [[[m[0] for m in row] for row in ep] for ep in slot.messages],
              atol=1e-12)
        close(before["neighbors"][..., 1], [[[m[1] for m in row] for row in ep] for ep in slot.messages])
        close(before["neighbors"][..., 2], [[[m[2] for m in row] for row in ep] for ep in slot.messages],
              atol=1e-6)
        assert after["action"].tolist() == [[float(a) for a in row] for row in slot.action]
        close(after["interference"], slot.interference, atol=1e-18)
        close(step.spectral_efficiency, slot.se, atol=1e-12)
        close(step.reward, slot.reward, atol=1e-6)
    close(env.backlog, ref.slots[-1].queue, atol=1e-6)

    # the run exercised both silence (empty queues) and transmission
    effective = torch.tensor([s.action for s in ref.slots])
    assert (effective == 0).any() and (effective > 0).any()

    delays = env.delays()
    got = delays_by_link(delays, E, K)
    delivered = 0
    for e in range(E):
        for k in range(K):
            expected = sorted(ref.delivered[e][k])
            assert [a for a, _ in got[e][k]] == [a for a, _ in expected]
            if expected:
                close([d for _, d in got[e][k]], [d for _, d in expected])
            delivered += len(expected)
    assert delivered > 3
    assert delays.undelivered.tolist() == ref.undelivered


def test_reference_accepts_positions_read_from_the_env():
    """Seeding the reference with env.user_angle/user_distance after reset gives the same run."""
    config = beam(**{"beam.traffic.arrival_rate_pps": 30.0, "beam.traffic.slots": 12})
    env = BeamEnv(config, "exploration", 2, [0, 3])
    env.reset()
    actions = random_actions(12, 2, config.aps, config.beams + 1, seed=9)
    a = simulate(config, "exploration", 2, [0, 3], actions,
                 angles=env.user_angle.tolist(), distances=env.user_distance.tolist())
    b = simulate(config, "exploration", 2, [0, 3], actions)
    for x, y in zip(a.slots, b.slots, strict=True):
        assert x.user_angle == y.user_angle and x.se == y.se and x.reward == y.reward


# --- the beam pattern -------------------------------------------------------------------------------


def gain_db_of(config, theta: float) -> list[float]:
    """dB gain of beams 1..B toward theta, from the package."""
    g = beam_gain(config, torch.tensor([theta], dtype=torch.float64))[0]
    assert g[0] == 0.0  # silent
    return (10 * torch.log10(g[1:])).tolist()


def test_beam_centres_tile_the_sector():
    config = beam()
    centres = beam_centers_deg(config).tolist()
    assert centres == pytest.approx([-52.5 + 15.0 * b for b in range(8)])
    assert peak_gain_db(config) == pytest.approx(10 * math.log10(8)) == pytest.approx(9.0309, abs=1e-4)


def test_beam_gain_pattern():
    config = beam()
    peak = 10 * math.log10(8)
    for b, centre in enumerate(beam_centers_deg(config).tolist()):
        at_centre = gain_db_of(config, centre)
        assert at_centre[b] == pytest.approx(peak, abs=1e-12)  # 9.03 dB at its own centre
        assert max(at_centre) == pytest.approx(at_centre[b])
        for side in (-7.5, 7.5):  # the 3 dB width is 15 deg
            assert gain_db_of(config, centre + side)[b] == pytest.approx(peak - 3.0, abs=1e-12)
        # far off the beam (more than 15 sqrt(2.5) = 23.7 deg away) only the floor remains
        far = centre + 40.0 if centre < 0 else centre - 40.0
        assert gain_db_of(config, far)[b] == pytest.approx(peak - 30.0, abs=1e-12)
    # the floor is -21 dB relative to omni
    assert peak - 30.0 == pytest.approx(-20.969, abs=1e-3)
    # behind the antenna (outside +-60 deg) every beam sees only the floor, even next to a lobe
    for theta in (-180.0, -90.0, -60.01, 60.01, 75.0, 120.0, 179.9):
        assert gain_db_of(config, theta) == pytest.approx([peak - 30.0] * 8, abs=1e-12)
    assert gain_db_of(config, 60.0)[7] == pytest.approx(peak - 3.0, abs=1e-12)  # the sector edge
    # monotone decay away from the centre, down to the floor
    offsets = torch.linspace(0.0, 30.0, 61, dtype=torch.float64)
    profile = 10 * torch.log10(beam_gain(config, 7.5 + offsets)[:, 5])
    assert bool((profile.diff() <= 1e-12).all())
    assert float(profile.min()) == pytest.approx(peak - 30.0)


def test_beam_gain_equals_reference_on_a_grid():
    for overrides in ({}, {"beam.sidelobe_floor_db": 20.0}, {"beam.beams": 4, "beam.beam_width_deg": 30.0}):
        config = beam(**overrides)
        thetas = torch.linspace(-180.0, 180.0, 721, dtype=torch.float64)
        got = beam_gain(config, thetas)
        expected = [[gain(config, a, th) for a in range(config.beams + 1)] for th in thetas.tolist()]
        close(got, expected, rtol=1e-12)


@pytest.mark.parametrize("floor_db", [20.0, 40.0])
def test_sidelobe_floor_is_configurable(floor_db):
    config = beam(**{"beam.sidelobe_floor_db": floor_db})
    assert gain_db_of(config, 180.0)[0] == pytest.approx(peak_gain_db(config) - floor_db, abs=1e-12)
    assert gain_db(config, 1, 0.0) == pytest.approx(peak_gain_db(config) - floor_db, abs=1e-12)


# --- SNR calibration ----------------------------------------------------------------------------------


def edge_user_snr_db(config, angle: float) -> float:
    """SNR (dB) of AP 0's user at distance R and ``angle`` from boresight on its best beam, alone."""
    env = BeamEnv(config, "evaluation", 0, [0])
    env.reset()
    env.user_angle = torch.full_like(env.user_angle, angle)
    env.user_distance = torch.full_like(env.user_distance, config.cell_radius_m)
    env._place()
    best = int(env.received[0, 0, 1:, 0].argmax()) + 1
    actions = torch.zeros(1, 1, config.aps, dtype=torch.long)
    actions[0, 0, 0] = best
    se, _ = spectral_efficiency(env.received, actions, env.noise_w)
    snr = 2.0 ** float(se[0, 0, 0]) - 1.0
    assert snr == pytest.approx(float(env.received[0, 0, best, 0]) / env.noise_w, rel=1e-9)
    return 10 * math.log10(snr)


def test_cell_edge_snr_calibration_omni():
    config = beam()
    R = config.cell_radius_m
    # the omni reference at distance R: P / R^2 / sigma^2 = 10 dB
    assert 10 * math.log10(1.0 / R**2 / noise_power_w(config)) == pytest.approx(10.0, abs=1e-12)
    assert noise_power_w(config) == pytest.approx(noise_w(config), rel=1e-12)
    # at a beam centre the best beam adds its 9.03 dB peak: ~19 dB
    assert edge_user_snr_db(config, 7.5) == pytest.approx(10.0 + 10 * math.log10(8), abs=1e-9)
    # at boresight (between beams 4 and 5) the best beam is 3 dB down: ~16 dB
    assert edge_user_snr_db(config, 0.0) == pytest.approx(10.0 + 10 * math.log10(8) - 3.0, abs=1e-9)


def test_cell_edge_snr_calibration_beam_peak():
    config = beam(**{"beam.snr_reference": "beam_peak"})
    assert edge_user_snr_db(config, 7.5) == pytest.approx(10.0, abs=1e-9)
    assert edge_user_snr_db(config, -22.5) == pytest.approx(10.0, abs=1e-9)
    # the noise is 9 dB higher than with the omni reference
    ratio = noise_power_w(config) / noise_power_w(beam())
    assert 10 * math.log10(ratio) == pytest.approx(10 * math.log10(8), abs=1e-12)


def test_edge_snr_db_sets_the_noise():
    config = beam(**{"beam.edge_snr_db": 0.0})
    assert edge_user_snr_db(config, 7.5) == pytest.approx(10 * math.log10(8), abs=1e-9)


# --- geometry, placement and mobility -----------------------------------------------------------------


def test_ring_geometry():
    config = beam()
    positions, boresight = ring_geometry(config)
    K = config.aps
    for j in range(K):
        # adjacent APs are one inter-site distance apart, each boresight aims at the ring centre
        d = float((positions[j] - positions[(j + 1) % K]).norm())
        assert d == pytest.approx(config.inter_site_distance_m, rel=1e-12)
        to_centre = -positions[j] / positions[j].norm()
        aim = torch.stack([torch.cos(boresight[j]), torch.sin(boresight[j])])
        close(aim, to_centre, atol=1e-12)
        x, y, b = ap_positions(config)[j]
        close(positions[j], [x, y], atol=1e-9)
    # hexagon: every AP sits 200 m from the centre
    close(positions.norm(dim=-1), [200.0] * K, rtol=1e-12)


def walk(config, slots: int, episodes=(0, 1, 2, 3), purpose="evaluation", seed=0):
    """User angle and distance (T, E, K) over an episode of silence."""
    env = BeamEnv(config, purpose, seed, list(episodes))
    env.reset()
    angles, distances, xy = [], [], []
    actions = torch.zeros(len(episodes), config.aps, dtype=torch.long)
    for _ in range(slots):
        angles.append(env.user_angle.clone())
        distances.append(env.user_distance.clone())
        xy.append(env.user_xy.clone())
        env.step(actions)
    return torch.stack(angles), torch.stack(distances), torch.stack(xy), env


def test_users_stay_in_the_edge_band():
    config = beam(**{"beam.traffic.slots": 200})
    R = config.cell_radius_m
    angles, distances, _, env = walk(config, 200)
    assert float(angles.abs().max()) <= 3.0 + 1e-12
    assert float(distances.min()) >= 0.9 * R - 1e-9 and float(distances.max()) <= R + 1e-9
    # the walk visits the whole band (reflected at its edges, not stuck)
    assert float(angles.max()) > 2.0 and float(angles.min()) < -2.0
    # the direct angle and distance seen by the env agree with the walk state
    close(torch.diagonal(env.theta_deg, dim1=1, dim2=2), env.user_angle, atol=1e-9)
    close(torch.diagonal(env.distance, dim1=1, dim2=2), env.user_distance)


def test_users_stay_in_the_sector_for_whole_cell_placement():
    config = beam(**{"beam.traffic.slots": 200, "beam.users": "cell"})
    angles, distances, _, _ = walk(config, 200)
    assert float(angles.abs().max()) <= 60.0 + 1e-12
    assert float(distances.min()) >= config.min_distance_m - 1e-9
    assert float(distances.max()) <= config.cell_radius_m + 1e-9
    assert bounds(config) == (-60.0, 60.0, 10.0, 160.0)
    # initial drops spread over the sector (uniform in angle, uniform in area)
    first = BeamEnv(config, "evaluation", 0, range(200))._initial_users()
    assert float(first[0].abs().max()) > 50.0 and float(first[0].mean().abs()) < 5.0
    area_median = math.sqrt((10.0**2 + 160.0**2) / 2)
    assert abs(float(first[1].median()) - area_median) < 8.0


def test_consecutive_positions_are_correlated():
    config = beam(**{"beam.traffic.slots": 200, "beam.users": "cell"})
    angles, distances, xy, _ = walk(config, 200)
    d_angle = angles.diff(dim=0).flatten()
    d_dist = distances.diff(dim=0).flatten()
    # steps of about 1 deg and 1 m per slot (a few reflections at the edges barely change that)
    assert 0.9 < float(d_angle.std()) < 1.1
    assert 0.9 < float(d_dist.std()) < 1.1
    assert abs(float(d_angle.mean())) < 0.1 and abs(float(d_dist.mean())) < 0.1
    # a user moves by metres per slot, not across the cell
    step_m = (xy[1:] - xy[:-1]).norm(dim=-1)
    assert float(step_m.max()) < 15.0
    # lag-one correlation of positions across users and slots is close to one
    a0, a1 = angles[:-1].flatten(), angles[1:].flatten()
    assert float(torch.corrcoef(torch.stack([a0, a1]))[0, 1]) > 0.99
    # the band walk is a reflected walk: steps are the mobility draws folded into the band
    config = beam(**{"beam.traffic.slots": 5})
    env = BeamEnv(config, "evaluation", 3, [0])
    env.reset()
    start_angle, start_distance = env.user_angle.clone(), env.user_distance.clone()
    draws = env._mobility().next()  # the first slot's steps of a fresh stream
    env.step(torch.zeros(1, config.aps, dtype=torch.long))
    lo, hi, dlo, dhi = bounds(config)
    expected_angle = [fold(a + config.step_deg * z[0], lo, hi)
                      for a, z in zip(start_angle[0].tolist(), draws[0].tolist(), strict=True)]
    expected_distance = [fold(d + config.step_m * z[1], dlo, dhi)
                         for d, z in zip(start_distance[0].tolist(), draws[0].tolist(), strict=True)]
    close(env.user_angle[0], expected_angle, atol=1e-12)
    close(env.user_distance[0], expected_distance)


def test_reflect_folds_into_the_interval():
    x = torch.tensor([-7.0, -3.5, -3.0, 0.0, 3.0, 4.0, 10.0, 17.5], dtype=torch.float64)
    got = reflect(x, -3.0, 3.0)
    close(got, [fold(v, -3.0, 3.0) for v in x.tolist()], atol=1e-12)
    close(got, [1.0, -2.5, -3.0, 0.0, 3.0, 2.0, -2.0, 0.5], atol=1e-12)
    close(reflect(x, 1.0, 1.0), [1.0] * 8)


def test_zero_band_width_pins_the_users():
    config = beam(**{"beam.band_half_width_deg": 0.0, "beam.traffic.slots": 20})
    angles, _, _, _ = walk(config, 20, episodes=(0,))
    assert bool((angles == 0.0).all())


# --- neighbours, messages, rewards ---------------------------------------------------------------------


def test_neighbors_are_the_two_ring_adjacent_aps():
    for aps in (3, 6, 9):
        config = beam(**{"beam.aps": aps})
        env = BeamEnv(config, "evaluation", 0, [0, 1])
        env.reset()
        K = config.aps
        expected = [[(k - 1) % K, (k + 1) % K] for k in range(K)]
        assert env.neighbor_index.tolist() == [expected, expected]
        assert bool(env.neighbor_mask.all())
        # the ring neighbours are the two geometrically nearest APs
        positions, _ = ring_geometry(config)
        for k in range(K):
            d = (positions - positions[k]).norm(dim=-1)
            d[k] = math.inf
            nearest = sorted(torch.argsort(d)[:2].tolist())
            assert nearest == sorted(expected[k])


def test_messages_are_the_neighbors_previous_se_action_and_backlog():
    config = beam(**{"beam.traffic.arrival_rate_pps": 30.0, "beam.traffic.slots": 25})
    env = BeamEnv(config, "dataset", 1, [0, 1])
    observation = env.reset()
    names = own_feature_names(config)
    columns = [names.index(n) for n in SHARED_FEATURES]
    assert SHARED_FEATURES == ("previous_spectral_efficiency", "previous_action", "backlog_bits")
    actions = random_actions(25, 2, config.aps, config.beams + 1, seed=1)
    for t in range(25):
        backlog = env.backlog.clone()
        shared = observation.own[..., columns]  # what each agent would share
        for n in range(2):
            neighbour = env.neighbor_index[..., n]  # (E, K)
            expected = torch.gather(shared, 1, neighbour[..., None].expand(-1, -1, 3))
            assert torch.equal(observation.neighbors[:, :, n], expected)
        if t == 0:  # nothing happened yet
            assert bool((observation.own[..., columns[:2]] == 0).all())
        step = env.step(actions[t])
        if step.done:
            break
        observation = step.observation
        # previous SE / action in the new observation are what the step just realized
        close(observation.own[..., names.index("previous_spectral_efficiency")], step.spectral_efficiency)
        effective = torch.where(backlog > 0, actions[t], 0).to(torch.float64)  # silent when empty
        assert torch.equal(observation.own[..., names.index("previous_action")], effective)


def test_rewards_sum_backlogs_over_the_neighborhood():
    config = beam(**{"beam.traffic.arrival_rate_pps": 40.0, "beam.traffic.slots": 15})
    env = BeamEnv(config, "dataset", 0, [0])
    env.reset()
    K = config.aps
    actions = random_actions(15, 1, K, config.beams + 1, seed=4)
    for t in range(15):
        backlog = env.backlog.clone()  # q_{t-1} + zeta_t M
        step = env.step(actions[t])
        q = (backlog - step.served_bits)[0].tolist()  # end-of-slot q_t
        expected = [-(q[k] + q[(k - 1) % K] + q[(k + 1) % K]) for k in range(K)]
        close(step.reward[0], expected, atol=1e-6)
    assert float(step.reward.min()) < 0


def test_reward_offset():
    u0 = 3e6
    base = beam(**{"beam.traffic.arrival_rate_pps": 30.0})
    shifted = beam(**{"beam.traffic.arrival_rate_pps": 30.0, "beam.reward_offset_bits": u0})
    actions = random_actions(30, 2, base.aps, base.beams + 1, seed=8)
    plain = run_env(BeamEnv(base, "dataset", 2, [0, 1]), actions)
    offset = run_env(BeamEnv(shifted, "dataset", 2, [0, 1]), actions)
    for (b0, s0, _), (b1, s1, _) in zip(plain, offset, strict=True):
        close(s1.reward, s0.reward + 3 * u0, atol=1e-6)  # r_k = 3 u_0 - sum_{D(k)} q_i
        assert torch.equal(s0.spectral_efficiency, s1.spectral_efficiency)
        assert torch.equal(b0["own"], b1["own"])
    # with empty neighbourhoods the reward is exactly 3 u_0
    idle = beam(**{"beam.traffic.arrival_rate_pps": 0.0, "beam.reward_offset_bits": u0,
                   "beam.traffic.slots": 3})
    env = BeamEnv(idle, "dataset", 0, [0])
    env.reset()
    step = env.step(torch.ones(1, idle.aps, dtype=torch.long))
    close(step.reward, torch.full((1, idle.aps), 3 * u0))


# --- transmission rules and reproducibility ----------------------------------------------------------


def test_empty_queue_is_silent():
    config = beam(**{"beam.traffic.arrival_rate_pps": 0.0, "beam.traffic.slots": 5})
    env = BeamEnv(config, "evaluation", 0, [0, 1])
    env.reset()
    for _ in range(5):
        step = env.step(torch.full((2, config.aps), 5, dtype=torch.long))
        assert bool((step.spectral_efficiency == 0).all())
        assert bool((env.previous_action == 0).all()) and bool((env.previous_interference == 0).all())
        assert bool((step.reward == 0).all())


def test_step_after_the_end_raises():
    config = beam(**{"beam.traffic.slots": 2})
    env = BeamEnv(config, "evaluation", 0, [0])
    env.reset()
    zeros = torch.zeros(1, config.aps, dtype=torch.long)
    env.step(zeros)
    assert env.step(zeros).done
    with pytest.raises(RuntimeError):
        env.step(zeros)


def trajectory(config, purpose, seed, episodes, actions):
    records = run_env(BeamEnv(config, purpose, seed, episodes), actions)
    xy = torch.stack([before["user_xy"] for before, _, _ in records])
    own = torch.stack([before["own"] for before, _, _ in records])
    se = torch.stack([step.spectral_efficiency for _, step, _ in records])
    reward = torch.stack([step.reward for _, step, _ in records])
    return xy, own, se, reward


def test_same_seed_same_trajectory_and_different_seeds_differ():
    config = beam(**{"beam.traffic.arrival_rate_pps": 30.0})
    actions = random_actions(30, 2, config.aps, config.beams + 1, seed=2)
    a = trajectory(config, "dataset", 4, [0, 1], actions)
    b = trajectory(config, "dataset", 4, [0, 1], actions)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    for other in (
        trajectory(config, "dataset", 5, [0, 1], actions),  # another seed
        trajectory(config, "evaluation", 4, [0, 1], actions),  # another purpose
        trajectory(config, "dataset", 4, [2, 3], actions),  # other episodes
    ):
        assert not torch.equal(a[0], other[0])
        backlog = config.beams + 1
        assert not torch.equal(a[1][:, :, :, backlog], other[1][:, :, :, backlog])
    assert not torch.equal(a[0][:, 0], a[0][:, 1])


def test_episode_identical_alone_or_in_batch():
    config = beam(**{"beam.traffic.arrival_rate_pps": 30.0, "beam.traffic.slots": 120})
    actions = random_actions(120, 2, config.aps, config.beams + 1, seed=6)
    batched = trajectory(config, "evaluation", 0, [0, 3], actions)
    alone = trajectory(config, "evaluation", 0, [3], actions[:, 1:])
    close(alone[0][:, 0], batched[0][:, 1], rtol=1e-12)
    for x, y in zip(alone[1:], batched[1:], strict=True):
        close(x[:, 0], y[:, 1], rtol=1e-12, atol=1e-15)


# --- user mistakes through the CLI --------------------------------------------------------------------


@pytest.mark.parametrize("assignment", [
    "beam.users=foo",
    "beam.traffic.arrival_rate_pps=-1",
    "beam.snr_reference=peak",
    "beam.aps=2",
    "beam.beams=0",
    "beam.beams=2.5",
    "beam.sidelobe_floor_db=abc",
    "beam.band_inner_fraction=1.5",
    "beam.nonexistent=1",
])
def test_bad_beam_config_is_a_one_line_error(assignment, capsys, tmp_path):
    code = main(["baselines", "beam", "--slots", "2", "--out", str(tmp_path / "out"), "--set", assignment])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hodt: error:")
    assert assignment.split("=")[0].split(".")[-1] in lines[0]
    assert "Traceback" not in captured.err
    assert not (tmp_path / "out").exists()


# --- configurations that would put users or beams outside the sector are refused ------------------


def test_codebook_must_tile_the_sector():
    with pytest.raises(UserError, match="tile"):
        beam(**{"beam.beams": 4})
    assert beam(**{"beam.beams": 4, "beam.beam_width_deg": 30.0}).beams == 4


def test_edge_band_wider_than_the_sector_is_rejected_or_clipped():
    # with a +-90 deg band, users sit outside AP k's +-60 deg sector and see only the side-lobe floor;
    # a fix may reject the value at load time or keep the band inside the sector
    try:
        config = beam(**{"beam.band_half_width_deg": 90.0, "beam.traffic.slots": 50})
    except UserError as error:
        assert "band_half_width_deg" in str(error)
        return
    angles, _, _, _ = walk(config, 50, episodes=(0,))
    assert float(angles.abs().max()) <= config.sector_width_deg / 2, "users left their own sector"
