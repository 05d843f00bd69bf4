"""The batched WMMSE solver against a naive per-link loop, and its documented properties."""

from __future__ import annotations

import math

import pytest
import torch

from hodt.baselines.wmmse import polish_levels, quantize_power, weighted_sum_rate, wmmse
from hodt.config import load
from hodt.envs.power import PowerEnv, power_levels_w
from hodt.errors import UserError


def naive_wmmse(gain, weights, p_max, noise, iterations):
    """Shi et al. (2011) for a SISO interference channel, one link at a time, in Python floats.

    gain[j][k]: transmitter j -> receiver k. Starts from full power; returns powers and the
    weighted sum-rate before the first and after every iteration.
    """
    K = len(weights)
    v = [math.sqrt(p_max)] * K

    def rate(v):
        total = 0.0
        for k in range(K):
            interference = noise + sum(gain[j][k] * v[j] ** 2 for j in range(K) if j != k)
            total += weights[k] * math.log2(1 + gain[k][k] * v[k] ** 2 / interference)
        return total

    history = [rate(v)]
    for _ in range(iterations):
        u, mu = [0.0] * K, [0.0] * K
        for k in range(K):
            received = noise + sum(gain[j][k] * v[j] ** 2 for j in range(K))
            u[k] = math.sqrt(gain[k][k]) * v[k] / received
            mu[k] = 1.0 / (1.0 - u[k] * math.sqrt(gain[k][k]) * v[k])
        new_v = [0.0] * K
        for k in range(K):
            numerator = weights[k] * mu[k] * u[k] * math.sqrt(gain[k][k])
            denominator = sum(weights[j] * mu[j] * u[j] ** 2 * gain[k][j] for j in range(K))
            value = numerator / denominator if numerator > 0 else 0.0
            new_v[k] = min(max(value, 0.0), math.sqrt(p_max))
        v = new_v
        history.append(rate(v))
    return [x * x for x in v], history


def random_problems(shape, K, seed=0, dtype=torch.float64, zero_weights=False):
    """Gains spanning 4 decades, strong direct links, unit noise."""
    g = torch.Generator().manual_seed(seed)
    gain = 10 ** (torch.rand(*shape, K, K, generator=g, dtype=torch.float64) * 4 - 3)
    gain = gain + torch.diag_embed(10 ** (torch.rand(*shape, K, generator=g, dtype=torch.float64) * 2 + 0.5))
    weights = torch.rand(*shape, K, generator=g, dtype=torch.float64)
    if zero_weights:
        weights[..., 0] = 0.0
    return gain.to(dtype), weights.to(dtype)


def env_problem(seed=0):
    """A realistic problem: gains ~1e-12 from the 19-cell layout, -114 dBm noise, 23 dBm."""
    config = load(overrides={"power.traffic.slots": 2}).power
    env = PowerEnv(config, "dataset", seed, [0, 1])
    env.reset()
    g = torch.Generator().manual_seed(seed)
    weights = torch.rand(2, config.num_links, generator=g, dtype=torch.float64)
    return env.gain, weights, float(env.levels[-1]), env.noise_w


@pytest.mark.parametrize("iterations", [1, 3, 7])
def test_matches_naive_loop_random(iterations):
    gain, weights = random_problems((3,), 5, seed=iterations)
    power = wmmse(gain, weights, 2.0, 1.0, max_iters=iterations, tol=0.0)
    assert power.shape == (3, 5) and power.dtype == torch.float64
    for b in range(3):
        expected, _ = naive_wmmse(gain[b].tolist(), weights[b].tolist(), 2.0, 1.0, iterations)
        torch.testing.assert_close(power[b], torch.tensor(expected, dtype=torch.float64), rtol=1e-8, atol=0.0)


def test_matches_naive_loop_on_the_cellular_layout():
    gain, weights, p_max, noise = env_problem(seed=3)
    iterations = 5
    power, history = wmmse(gain, weights, p_max, noise, max_iters=iterations, tol=0.0, return_history=True)
    for e in range(2):
        expected, rates = naive_wmmse(gain[e].tolist(), weights[e].tolist(), p_max, noise, iterations)
        torch.testing.assert_close(
            power[e], torch.tensor(expected, dtype=torch.float64), rtol=1e-8, atol=1e-20
        )
        torch.testing.assert_close(
            history[:, e], torch.tensor(rates, dtype=torch.float64), rtol=1e-8, atol=0.0
        )
    # WMMSE moved away from full power somewhere
    assert (power < p_max * (1 - 1e-6)).any()


def test_weighted_sum_rate_matches_naive():
    gain, weights = random_problems((4,), 6, seed=1)
    power = torch.rand(4, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    rate = weighted_sum_rate(gain, power, weights, 0.7)
    for b in range(4):
        g, w, p = gain[b].tolist(), weights[b].tolist(), power[b].tolist()
        expected = 0.0
        for k in range(6):
            interference = 0.7 + sum(g[j][k] * p[j] for j in range(6) if j != k)
            expected += w[k] * math.log2(1 + g[k][k] * p[k] / interference)
        assert float(rate[b]) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("tol", [0.0, 1e-6])
def test_history_never_decreases(tol):
    gain, weights = random_problems((4, 3), 7, seed=5, zero_weights=True)
    max_iters = 40
    power, history = wmmse(gain, weights, 1.0, 0.5, max_iters=max_iters, tol=tol, return_history=True)
    assert history.shape == (max_iters + 1, 4, 3)
    steps = history[1:] - history[:-1]
    assert torch.all(steps >= -1e-12 * history[:-1].abs())
    assert torch.all(history[-1] > history[0])  # it improved on full power
    # the last entry is the rate of the returned powers
    torch.testing.assert_close(
        history[-1], weighted_sum_rate(gain, power, weights, 0.5), rtol=1e-12, atol=0.0
    )
    assert torch.all((power >= 0) & (power <= 1.0 * (1 + 1e-12)))


def test_tol_zero_runs_exactly_max_iters():
    gain, weights = random_problems((2,), 5, seed=8)
    for max_iters in (0, 1, 4, 9):
        power, history = wmmse(gain, weights, 1.0, 1.0, max_iters=max_iters, tol=0.0, return_history=True)
        assert history.shape == (max_iters + 1, 2)
        for b in range(2):
            expected, rates = naive_wmmse(gain[b].tolist(), weights[b].tolist(), 1.0, 1.0, max_iters)
            torch.testing.assert_close(
                power[b], torch.tensor(expected, dtype=torch.float64), rtol=1e-8, atol=0.0
            )
            torch.testing.assert_close(
                history[:, b], torch.tensor(rates, dtype=torch.float64), rtol=1e-8, atol=0.0
            )
    # max_iters = 0 is full power
    assert torch.equal(
        wmmse(gain, weights, 1.0, 1.0, max_iters=0, tol=0.0), torch.ones(2, 5, dtype=torch.float64)
    )


def test_tolerance_stops_each_problem_at_its_first_small_change():
    gain, weights = random_problems((4,), 5, seed=2)
    tol, max_iters = 1e-3, 500
    power, history = wmmse(gain, weights, 1.0, 1.0, max_iters=max_iters, tol=tol, return_history=True)
    assert history.shape == (max_iters + 1, 4)
    _, full_history = wmmse(gain, weights, 1.0, 1.0, max_iters=max_iters, tol=0.0, return_history=True)
    stops = []
    for b in range(4):
        h = full_history[:, b].tolist()
        stop = next(i for i in range(1, max_iters + 1) if abs(h[i] - h[i - 1]) < tol * abs(h[i - 1]))
        stops.append(stop)
        # it ran exactly `stop` iterations, then kept its powers: the history is padded with that rate
        exact = wmmse(gain[b], weights[b], 1.0, 1.0, max_iters=stop, tol=0.0)
        torch.testing.assert_close(power[b], exact, rtol=1e-12, atol=0.0)
        torch.testing.assert_close(history[: stop + 1, b], full_history[: stop + 1, b], rtol=1e-12, atol=0.0)
        assert torch.all(history[stop:, b] == history[stop, b])
    assert max(stops) < max_iters and len(set(stops)) > 1  # problems stopped at different times


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_dtypes(dtype):
    gain, weights = random_problems((2,), 4, seed=4, dtype=dtype)
    power = wmmse(gain, weights, 1.0, 1.0, max_iters=20, tol=0.0)
    assert power.dtype == dtype and torch.isfinite(power).all()
    reference = wmmse(gain.double(), weights.double(), 1.0, 1.0, max_iters=20, tol=0.0)
    rtol = 1e-12 if dtype == torch.float64 else 1e-3
    torch.testing.assert_close(
        power.double(), reference, rtol=rtol, atol=1e-6 if dtype == torch.float32 else 0.0
    )


def test_float64_on_realistic_scales():
    """Gains ~1e-12 and noise ~4e-15 W stay finite in float64."""
    gain, weights, p_max, noise = env_problem(seed=1)
    power = wmmse(gain, weights, p_max, noise, max_iters=100, tol=1e-6)
    assert power.dtype == torch.float64 and torch.isfinite(power).all()
    assert torch.all((power >= 0) & (power <= p_max * (1 + 1e-12)))
    full = torch.full_like(power, p_max)
    assert torch.all(
        weighted_sum_rate(gain, power, weights, noise) >= weighted_sum_rate(gain, full, weights, noise)
    )


def test_zero_weights_give_zero_power():
    gain, weights = random_problems((3,), 5, seed=6, zero_weights=True)
    power = wmmse(gain, weights, 1.0, 1.0, max_iters=10, tol=1e-6)
    assert torch.all(power[:, 0] == 0)
    assert torch.all(power[:, 1:] > 0)
    zero = wmmse(gain, torch.zeros_like(weights), 1.0, 1.0, max_iters=10, tol=1e-6)
    assert torch.all(zero == 0)
    zero = wmmse(gain, torch.zeros_like(weights), 1.0, 1.0, max_iters=10, tol=0.0)
    assert torch.all(zero == 0)


@pytest.mark.parametrize("tol", [0.0, 1e-4])
def test_batch_invariance(tol):
    gain, weights = random_problems((6,), 7, seed=9)
    batched, history = wmmse(gain, weights, 1.0, 1.0, max_iters=60, tol=tol, return_history=True)
    for b in (0, 3, 5):
        alone, alone_history = wmmse(
            gain[b], weights[b], 1.0, 1.0, max_iters=60, tol=tol, return_history=True
        )
        torch.testing.assert_close(alone, batched[b], rtol=1e-12, atol=0.0)
        torch.testing.assert_close(alone_history, history[:, b], rtol=1e-12, atol=0.0)
    # a two-dimensional batch gives the same answers as the flat one
    grid = wmmse(gain.reshape(2, 3, 7, 7), weights.reshape(2, 3, 7), 1.0, 1.0, max_iters=60, tol=tol)
    torch.testing.assert_close(grid.reshape(6, 7), batched, rtol=1e-12, atol=0.0)


def test_per_link_p_max_and_noise():
    gain, weights = random_problems((2,), 4, seed=10)
    p_max = torch.tensor([[1.0, 0.5, 2.0, 0.1], [0.3, 0.3, 0.3, 0.3]], dtype=torch.float64)
    power = wmmse(gain, weights, p_max, 1.0, max_iters=30, tol=0.0)
    assert torch.all(power <= p_max * (1 + 1e-12))
    same = wmmse(gain[1:], weights[1:], 0.3, 1.0, max_iters=30, tol=0.0)
    torch.testing.assert_close(power[1:], same, rtol=1e-12, atol=0.0)


def test_bad_shapes_are_user_errors():
    gain, weights = random_problems((2,), 4)
    with pytest.raises(UserError):
        wmmse(gain, weights[:, :3], 1.0, 1.0)
    with pytest.raises(UserError):
        wmmse(gain[..., :3], weights, 1.0, 1.0)
    with pytest.raises(UserError):
        wmmse(gain, weights, 1.0, 1.0, max_iters=-1)


# --- quantization -------------------------------------------------------------------------------------


def naive_quantize(p: float, levels: list[float]) -> int:
    if p < levels[1] / 2:
        return 0
    distances = [abs(10 * math.log10(p) - 10 * math.log10(level)) for level in levels[1:]]
    return 1 + distances.index(min(distances))


def test_quantize_power_nearest_db_level():
    config = load().power
    levels = power_levels_w(config)
    values = levels.tolist()
    g = torch.Generator().manual_seed(0)
    # log-uniform over [1e-5, 1] W, plus the levels, midpoints in dB and edge cases
    power = 10 ** (torch.rand(500, generator=g, dtype=torch.float64) * 5 - 5)
    between = torch.sqrt(levels[1:-1] * levels[2:]) * torch.tensor([0.999, 1.001]).double()[:, None]
    extra = torch.cat([levels, levels[1:] * 1.0001, between.reshape(-1), torch.tensor([0.0, 5.0]).double()])
    power = torch.cat([power, extra])
    index = quantize_power(power, levels)
    assert index.dtype == torch.long
    assert index.tolist() == [naive_quantize(p, values) for p in power.tolist()]
    assert set(index.tolist()) == set(range(len(values)))  # every level reached


def test_quantize_power_half_minimum_threshold():
    levels = power_levels_w(load().power)
    lowest = float(levels[1])
    power = torch.tensor(
        [0.0, 1e-300, lowest * 0.4999, lowest * 0.5001, lowest * 0.7, lowest], dtype=torch.float64
    )
    assert quantize_power(power, levels).tolist() == [0, 0, 0, 1, 1, 1]
    # batched shape is kept
    assert quantize_power(power.reshape(2, 3), levels).shape == (2, 3)


def test_batched_matvec_numpy_and_torch_paths_agree():
    from hodt.baselines.wmmse import batched_matvec

    generator = torch.Generator().manual_seed(0)
    matrices = torch.rand(3, 5, 7, 7, generator=generator, dtype=torch.float64)
    vectors = torch.rand(3, 5, 7, generator=generator, dtype=torch.float64)
    expected = torch.einsum("...kj,...j->...k", matrices, vectors)
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):  # one thread: NumPy's stacked matmul; more: PyTorch's
            torch.set_num_threads(count)
            assert torch.allclose(batched_matvec(matrices, vectors), expected, rtol=1e-14, atol=0)
    finally:
        torch.set_num_threads(threads)


def naive_polish(gain, weights, levels, noise, index, max_sweeps):
    """Coordinate ascent over the levels, one link at a time, the rate recomputed from scratch."""
    K, index = len(weights), list(index)

    def rate(choice):
        total = 0.0
        for k in range(K):
            interference = noise + sum(gain[j][k] * levels[choice[j]] for j in range(K) if j != k)
            total += weights[k] * math.log2(1 + gain[k][k] * levels[choice[k]] / interference)
        return total

    for _ in range(max_sweeps):
        moved = False
        for k in range(K):
            rates = [rate(index[:k] + [c] + index[k + 1:]) for c in range(len(levels))]
            best = max(range(len(levels)), key=lambda c: (rates[c], -c))
            if rates[best] - rates[index[k]] > 1e-9 * abs(rates[index[k]]):
                index[k], moved = best, True
        if not moved:
            break
    return index, rate(index)


def _quantized_problems(seed=0):
    gain, weights, p_max, noise = env_problem(seed)
    levels = power_levels_w(load().power)
    start = quantize_power(wmmse(gain, weights, p_max, noise), levels)
    return gain, weights, levels, noise, start


def test_polish_matches_a_naive_coordinate_ascent_and_never_lowers_the_rate():
    gain, weights, levels, noise, start = _quantized_problems()
    polished = polish_levels(gain, weights, levels, noise, start, max_sweeps=20)
    for e in range(gain.shape[0]):
        expected, rate = naive_polish(gain[e].tolist(), weights[e].tolist(), levels.tolist(), noise,
                                      start[e].tolist(), 20)
        assert polished[e].tolist() == expected
        before = weighted_sum_rate(gain[e], levels[start[e]], weights[e], noise)
        after = weighted_sum_rate(gain[e], levels[polished[e]], weights[e], noise)
        assert float(after) == pytest.approx(rate, rel=1e-12) and float(after) >= float(before)
    assert not torch.equal(polished, start)  # quantized WMMSE is not a discrete local optimum here


def test_polish_ends_at_a_discrete_local_optimum_and_is_batch_invariant():
    gain, weights, levels, noise, start = _quantized_problems(1)
    polished = polish_levels(gain, weights, levels, noise, start, max_sweeps=50)
    for e in range(gain.shape[0]):
        best = float(weighted_sum_rate(gain[e], levels[polished[e]], weights[e], noise))
        for k in range(weights.shape[-1]):
            for c in range(len(levels)):
                trial = polished[e].clone()
                trial[k] = c
                trial_rate = float(weighted_sum_rate(gain[e], levels[trial], weights[e], noise))
                assert trial_rate <= best * (1 + 1e-9)
        alone = polish_levels(gain[e : e + 1], weights[e : e + 1], levels, noise, start[e : e + 1], 50)
        assert torch.equal(alone[0], polished[e])
    assert torch.equal(polish_levels(gain, weights, levels, noise, start, max_sweeps=0), start)


def test_wmmse_starts_where_it_is_told():
    gain, weights, p_max, noise = env_problem()
    full = wmmse(gain, weights, p_max, noise, max_iters=0)
    assert torch.allclose(full, torch.full_like(full, p_max))
    half = wmmse(gain, weights, p_max, noise, max_iters=0, start=torch.full_like(full, p_max / 2))
    assert torch.allclose(half, full / 2, rtol=1e-12)
    clipped = wmmse(gain, weights, p_max, noise, max_iters=0, start=torch.full_like(full, 2 * p_max))
    assert torch.allclose(clipped, full, rtol=1e-12)
