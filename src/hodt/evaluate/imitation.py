"""How a policy's greedy actions differ from a teacher's, in the decisions that matter.

Action 0 is silence in every scenario, and an agent with an empty queue is silent whatever it
chooses, so the measures below count queued agent-slots only (``accuracy`` alone counts every slot).
On a queued slot a disagreement is one of three kinds, each a share of the queued slots (the three
add up to 1 - ``queued_accuracy``):

- ``silent_when_teacher_transmits``: the policy is silent, the teacher transmits;
- ``transmit_when_teacher_silent``: the reverse;
- ``level_errors``: both transmit, with different actions (power levels, beams);

and ``level_error_distance`` is the mean |a - a_teacher| over the level errors, in actions (levels
of the power ladder, adjacent beams).
"""

from __future__ import annotations

import torch

KEYS = ("accuracy", "queued_accuracy", "silent_when_teacher_transmits", "transmit_when_teacher_silent",
        "level_errors", "level_error_distance", "queued_slots")


def imitation_metrics(predicted: torch.Tensor, teacher: torch.Tensor, queued: torch.Tensor) -> dict:
    """predicted, teacher: actions (any shape, the same); queued: bool, True where the agent had
    packets queued. Every rate is None when nothing was queued, the distance when no level error."""
    p, t = predicted[queued], teacher[queued]
    if p.numel() == 0:
        return {key: None for key in KEYS} | {"accuracy": (predicted == teacher).double().mean().item(),
                                                 "queued_slots": 0}

    def share(wrong: torch.Tensor) -> float:
        return wrong.double().mean().item()

    level = (p > 0) & (t > 0) & (p != t)
    distance = (p[level] - t[level]).abs().double()
    return {
        "accuracy": share(predicted == teacher),
        "queued_accuracy": share(p == t),
        "silent_when_teacher_transmits": share((p == 0) & (t > 0)),
        "transmit_when_teacher_silent": share((p > 0) & (t == 0)),
        "level_errors": share(level),
        "level_error_distance": distance.mean().item() if distance.numel() else None,
        "queued_slots": int(p.numel()),
    }
