"""Batched weighted minimum mean-squared error (WMMSE) power allocation (Shi et al., 2011).

Single-antenna interference channel: maximize sum_k w_k log2(1 + SINR_k) over 0 <= p_k <= p_max by
block-coordinate descent on the equivalent weighted-MSE problem, in amplitudes v_k = sqrt(p_k):

    u_k  = sqrt(g_kk) v_k / (sum_j g_jk v_j^2 + sigma^2)          receiver
    mu_k = 1 / (1 - u_k sqrt(g_kk) v_k)                            MSE weight
    v_k  = clip(w_k mu_k u_k sqrt(g_kk) / sum_j w_j mu_j u_j^2 g_kj, 0, sqrt(p_max))

Each pass cannot lower the weighted sum-rate. Every leading index of the inputs is an independent
problem; problems stop individually once converged, so a result never depends on the batch.
"""

from __future__ import annotations

import numpy as np
import torch

from hodt.errors import UserError


def batched_matvec(matrices: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """matrices [..., m, n] @ vectors [..., n] -> [..., m].

    On a CPU with one intra-op thread this goes through NumPy's stacked matmul, which beats
    PyTorch's batched GEMM on many tiny matrices; with more threads PyTorch's, which spreads the
    batch over them. Measured with ``benchmarks/wmmse_speed.py`` (256 problems of 19 links, float64,
    2-core machine, idle): one thread 22.7k slot-solves/s against 17.9k; two threads 20.6k
    through NumPy against 24.8k through PyTorch.
    """
    if (
        matrices.device.type == "cpu"
        and torch.get_num_threads() == 1
        and not (matrices.requires_grad or vectors.requires_grad)
        and matrices.dtype == vectors.dtype
        and matrices.dtype in (torch.float32, torch.float64)
    ):
        return torch.from_numpy(np.matmul(matrices.numpy(), vectors.numpy()[..., None])[..., 0])
    return matrices.matmul(vectors.unsqueeze(-1)).squeeze(-1)


def weighted_sum_rate(gain: torch.Tensor, power: torch.Tensor, weights: torch.Tensor, noise) -> torch.Tensor:
    """sum_k w_k log2(1 + SINR_k) for gain[..., j, k] (tx j -> rx k), power and weights [..., k]."""
    received = torch.einsum("...jk,...j->...k", gain, power)
    signal = torch.diagonal(gain, dim1=-2, dim2=-1) * power
    return (weights * torch.log2(1.0 + signal / (received - signal + noise))).sum(dim=-1)


def wmmse(
    gain: torch.Tensor,
    weights: torch.Tensor,
    p_max,
    noise,
    max_iters: int = 100,
    tol: float = 1e-6,
    return_history: bool = False,
    start: torch.Tensor | None = None,
):
    """Continuous WMMSE powers [..., k] in watts.

    gain: [..., j, k] power gain from transmitter j to receiver k. weights: [..., k] >= 0.
    p_max: scalar or [..., k]. noise: scalar or [..., k] (W). Starts from ``start`` (powers [..., k],
    clipped to [0, p_max]; default full power); a problem
    stops when its weighted sum-rate changes by less than ``tol`` (relative), and ``tol=0`` runs
    exactly ``max_iters`` iterations. With ``return_history`` also returns the weighted sum-rate
    after every iteration, shape [max_iters + 1, ...].
    """
    if gain.shape[-1] != gain.shape[-2] or gain.shape[:-1] != weights.shape:
        raise UserError(
            f"wmmse: gain must be [..., K, K] and weights [..., K], got "
            f"{tuple(gain.shape)} and {tuple(weights.shape)}"
        )
    if max_iters < 0 or tol < 0:
        raise UserError("wmmse: max_iters and tol must be >= 0")
    p_max = torch.as_tensor(p_max, dtype=gain.dtype, device=gain.device).expand_as(weights)
    noise = torch.as_tensor(noise, dtype=gain.dtype, device=gain.device)
    tiny = torch.finfo(gain.dtype).tiny
    direct = torch.diagonal(gain, dim1=-2, dim2=-1).sqrt()  # sqrt(g_kk)
    gain_to = gain.transpose(-2, -1).contiguous()  # [..., k, j] = g_jk: rows sum over transmitters
    weighted_direct = weights * direct
    v_max = p_max.sqrt()
    v = v_max.clone() if start is None else torch.minimum(start.to(gain.dtype).clamp(min=0).sqrt(), v_max)
    track = tol > 0 or return_history  # the rate is needed only to stop early or to report it
    history = []
    rate = None
    active = torch.ones(weights.shape[:-1], dtype=torch.bool, device=gain.device)
    for iteration in range(max_iters + 1):
        # received[..., k] = sum_j g_jk v_j^2 + sigma^2, shared by the rate and the update
        received = batched_matvec(gain_to, v * v) + noise
        amplitude = direct * v  # sqrt(g_kk) v_k
        signal = amplitude * amplitude
        interference = received - signal  # interference plus noise
        if track:
            new_rate = (weights * torch.log2(received / interference)).sum(dim=-1)
            if rate is not None:
                # a frozen problem kept its powers; stop it once the rate moves by less than tol
                converged = (new_rate - rate).abs() < tol * rate.abs().clamp(min=tiny)
                active = active & ~converged
            rate = new_rate
            if return_history:
                history.append(rate)
        if iteration == max_iters or (tol > 0 and not active.any()):
            break
        # With u_k = a_k / R_k and mu_k = 1 / (1 - u_k a_k) = R_k / (R_k - a_k^2):
        #   w_k mu_k u_k sqrt(g_kk) = w_k sqrt(g_kk) a_k / (R_k - a_k^2)
        #   w_k mu_k u_k^2          = w_k a_k^2 / (R_k (R_k - a_k^2))
        # (in-place steps on fresh temporaries: the loop is bound by per-operation overhead)
        inverse = interference.reciprocal_()
        numerator = torch.mul(weighted_direct, amplitude).mul_(inverse)
        coefficient = torch.mul(weights, signal).mul_(inverse).div_(received)
        denominator = batched_matvec(gain, coefficient)  # sum_j g_kj w_j mu_j u_j^2
        update = torch.minimum(numerator.div_(denominator.clamp_(min=tiny)), v_max)
        v = torch.where(active.unsqueeze(-1), update, v) if tol > 0 else update
    if return_history and len(history) < max_iters + 1:  # converged: the value stays
        history.extend([rate] * (max_iters + 1 - len(history)))
    power = v * v
    return (power, torch.stack(history)) if return_history else power


def quantize_power(power: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
    """Nearest discrete level in dB (action index); below half the smallest non-zero level -> 0."""
    nonzero = levels[1:]
    distance = (torch.log(power.clamp(min=1e-300))[..., None] - torch.log(nonzero)).abs()
    index = distance.argmin(dim=-1) + 1
    return torch.where(power < nonzero[0] / 2, torch.zeros_like(index), index)


def polish_levels(gain: torch.Tensor, weights: torch.Tensor, levels: torch.Tensor, noise, index: torch.Tensor,
                  max_sweeps: int) -> torch.Tensor:
    """Discrete coordinate ascent on the weighted sum-rate from the action indices ``index``.

    Links are visited in order; each moves to the power level that most raises sum_k w_k log2(1 +
    SINR_k) with every other link fixed, and only when that is a strict gain (relative 1e-9), so
    the rate never falls and the ascent ends. A sweep visits every link once; it stops after a sweep
    where no link of any problem moved, or after ``max_sweeps``. What it returns is then a discrete
    local optimum: no single link gains by changing its level. Shapes as in ``wmmse``; ``levels``
    (L,) in watts, ``index`` [..., k]. Problems are independent: a converged one no longer moves.
    """
    index = index.clone()
    power = levels[index]
    noise = torch.as_tensor(noise, dtype=gain.dtype, device=gain.device)
    direct = torch.diagonal(gain, dim1=-2, dim2=-1)
    received = batched_matvec(gain.transpose(-2, -1).contiguous(), power) + noise  # [..., k]
    tiny = torch.finfo(gain.dtype).tiny
    for _ in range(max_sweeps):
        moved = torch.zeros(weights.shape[:-1], dtype=torch.bool, device=gain.device)
        for k in range(weights.shape[-1]):
            change = levels - power[..., k : k + 1]  # [..., L]: each level against link k's own
            candidate = received[..., None, :] + change[..., :, None] * gain[..., k, None, :]  # [..., L, k]
            signal = (direct * power)[..., None, :].expand_as(candidate).clone()
            signal[..., k] = direct[..., k, None] * levels
            rate = (weights[..., None, :] * torch.log2(candidate / (candidate - signal))).sum(dim=-1)
            current = rate.gather(-1, index[..., k : k + 1]).squeeze(-1)
            best_rate, best = rate.max(dim=-1)
            better = best_rate - current > 1e-9 * current.abs().clamp(min=tiny)
            new = torch.where(better, best, index[..., k])
            received = received + (levels[new] - power[..., k])[..., None] * gain[..., k, :]
            power[..., k] = levels[new]
            index[..., k] = new
            moved |= better
        if not moved.any():
            break
    return index
