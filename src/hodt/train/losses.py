"""The fine-tuning objectives as functions of plain tensors (paper Sec. II-C).

Kept apart from the training loop so each can be checked against a hand computation.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def imitation_loss(logits: torch.Tensor, actions: torch.Tensor,
                   weights: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. (offline loss): the mean cross-entropy of the data's ``actions`` (...) under ``logits``
    (..., A); with ``weights`` (...) bool or >= 0, the weighted mean (a bool mask: the mean over the
    kept slots), 0 when every weight is 0."""
    flat, target = logits.reshape(-1, logits.shape[-1]), actions.reshape(-1)
    if weights is None:
        return F.cross_entropy(flat, target)
    nll = F.cross_entropy(flat, target, reduction="none")
    weights = weights.reshape(-1).to(nll.dtype)
    return (nll * weights).sum() / weights.sum().clamp(min=torch.finfo(nll.dtype).tiny)


def hybrid_actor_loss(
    logits: torch.Tensor,
    actions: torch.Tensor,
    q_values: torch.Tensor | None,
    lambda_rl: float,
    lambda_entropy: float,
    imitate: torch.Tensor | None = None,
    reference_logits: torch.Tensor | None = None,
    lambda_kl: float = 0.0,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict]:
    """L_online = L_CE + lambda_RL L_RL - lambda_ent H (Eq. online loss), plus lambda_KL times
    KL(pi_ref || pi) when ``reference_logits`` (..., A) of a frozen reference policy are given.

    logits (..., A) of the actor, actions (...) taken in the data, q_values (..., A) from Q_phi1
    (treated as constants). The advantage A(a) = Q(a) - sum_a' pi(a') Q(a') uses the policy as a
    constant baseline: with a differentiable baseline sum_a pi(a) A(a) would vanish identically.
    sigma_A is the standard deviation of A over every (sample, action) entry of the batch, also a
    constant, so the RL gradient's scale does not depend on the reward's. With the baseline taken
    under the same policy, L_RL's *value* is zero by construction (its gradient is not), so the info
    also reports ``max_advantage``: the mean over samples of max_a A(a) / sigma_A, the improvement
    the critic still sees over the current policy. ``imitate`` (...) bool restricts L_CE to the
    marked samples (the others still enter L_RL and the entropy); ``weights`` (...) >= 0 makes L_CE
    the weighted mean over them (``imitation_loss``'s).
    """
    log_probs = F.log_softmax(logits, dim=-1)
    probs = log_probs.exp()
    nll = F.nll_loss(log_probs.reshape(-1, log_probs.shape[-1]), actions.reshape(-1), reduction="none")
    if weights is not None:
        keep = weights.reshape(-1).to(nll.dtype)
        keep = keep if imitate is None else keep * imitate.reshape(-1).to(nll.dtype)
        ce = (nll * keep).sum() / keep.sum().clamp(min=torch.finfo(nll.dtype).tiny)
    elif imitate is None:
        ce = nll.mean()
    else:
        keep = imitate.reshape(-1).to(nll.dtype)
        ce = (nll * keep).sum() / keep.sum().clamp(min=1.0)
    entropy = -(probs * log_probs).sum(-1).mean()
    info = {"ce": ce.item(), "entropy": entropy.item(), "rl_loss": 0.0, "sigma_a": 0.0, "max_advantage": 0.0,
            "kl": 0.0}
    loss = ce - lambda_entropy * entropy
    if reference_logits is not None and lambda_kl > 0:
        reference = F.log_softmax(reference_logits.detach(), dim=-1)
        kl = (reference.exp() * (reference - log_probs)).sum(-1).mean()
        loss = loss + lambda_kl * kl
        info["kl"] = kl.item()
    if q_values is not None and lambda_rl > 0:
        q = q_values.detach()
        advantage = q - (probs.detach() * q).sum(-1, keepdim=True)
        sigma = advantage.std().clamp(min=1e-8)
        rl = -(probs * advantage).sum(-1).mean() / sigma
        loss = loss + lambda_rl * rl
        info.update(
            rl_loss=rl.item(), sigma_a=sigma.item(), max_advantage=(advantage.amax(-1) / sigma).mean().item()
        )
    return loss, info


def td_target(
    rewards: torch.Tensor,
    next_probs: torch.Tensor,
    next_min_q: torch.Tensor,
    has_next: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma_c sum_a' pi_bar(a'|h_{t+1}) min_i Q_bar_i(X_{t+1}, a'); no bootstrap at the
    episode's last slot. rewards (...), next_probs and next_min_q (..., A), has_next (...)."""
    bootstrap = (next_probs * next_min_q).sum(-1)
    return rewards + gamma * has_next.to(rewards.dtype) * bootstrap


def critic_regression(
    q_values: list[torch.Tensor], actions: torch.Tensor, targets: torch.Tensor
) -> torch.Tensor:
    """Eq. (critic loss): sum over the critics of the mean squared TD error at the taken action."""
    taken = actions.unsqueeze(-1)
    return sum(((q.gather(-1, taken).squeeze(-1) - targets) ** 2).mean() for q in q_values)
