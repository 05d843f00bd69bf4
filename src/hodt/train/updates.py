"""The networks online fine-tuning trains (paper Sec. II-C) and one gradient update of each: the
twin critics' TD regression onto the target critics and the target actor (Eq. critic loss), and the
actor's hybrid loss (Eq. online loss), each followed by a Polyak step of its target network."""

from __future__ import annotations

import copy
import dataclasses

import torch

from hodt.config import Config
from hodt.data.replay import Batch
from hodt.models.critic import TwinCritics, polyak_update
from hodt.models.decision_transformer import DecisionTransformer
from hodt.train.losses import critic_regression, hybrid_actor_loss, td_target


class FineTuner:
    """Actor, target actor, twin critics and their optimizers; one update of each."""

    def __init__(self, model: DecisionTransformer, config: Config):
        f = config.finetune
        self.f = f
        self.actor = model
        self.target_actor = copy.deepcopy(model).requires_grad_(False).eval()
        # the policy the run started from; not checkpointed, since a resumed run rebuilds it from
        # the same source before loading the tuner's state
        self.reference_actor = copy.deepcopy(model).requires_grad_(False).eval() if f.lambda_kl > 0 else None
        c = model.config
        self.critics = TwinCritics(
            c.x_dim,
            c.max_neighbors,
            c.num_actions,
            f.critic_hidden,
            neighbor_actions=f.neighbor_actions,
            twin=f.twin_critics,
        ).to(next(model.parameters()).device)
        self.actor_optimizer = torch.optim.AdamW(
            model.parameters(), lr=f.actor_learning_rate, weight_decay=config.pretrain.weight_decay
        )
        self.critic_optimizer = torch.optim.Adam(self.critics.online.parameters(), lr=f.critic_learning_rate)

    def recentre_trust_region(self, weights: dict) -> None:
        """With ``kl_reference = selected``, the KL term's reference becomes the policy ``weights``
        (the one validation just selected); otherwise it stays the pretrained policy."""
        if self.f.kl_reference == "selected" and self.reference_actor is not None:
            self.reference_actor.load_state_dict(weights)

    def _to(self, batch: Batch) -> Batch:
        device = next(self.actor.parameters()).device
        moved = {f.name: getattr(batch, f.name) for f in dataclasses.fields(batch)}
        return Batch(**{name: None if value is None else value.to(device) for name, value in moved.items()})

    def critic_step(self, batch: Batch) -> float:
        batch = self._to(batch)
        B, L = batch.actions.shape
        mask = batch.neighbor_mask[:, None].expand(B, L, -1)
        with torch.no_grad():
            probs = torch.softmax(self.target_actor(batch.returns, batch.x, batch.actions, batch.slots), -1)
            next_slot = (batch.slots[:, -1] + batch.has_next.long())[:, None]
            first = torch.softmax(
                self.target_actor(
                    batch.next_returns[:, None], batch.next_x[:, None], batch.actions[:, :1], next_slot
                ),
                -1,
            )
            next_probs = torch.cat([probs[:, 1:], first], dim=1)
            next_x = torch.cat([batch.x[:, 1:], batch.next_x[:, None]], dim=1)
            next_neighbors = torch.cat(
                [batch.neighbor_actions[:, 1:], batch.next_neighbor_actions[:, None]], 1
            )
            has_next = torch.cat(
                [torch.ones(B, L - 1, dtype=torch.bool, device=mask.device), batch.has_next[:, None]], dim=1
            )
            min_q = self.critics.target_minimum(next_x, next_neighbors, mask)
            targets = td_target(batch.rewards, next_probs, min_q, has_next, self.f.critic_gamma)
        q_values = self.critics.values(batch.x, batch.neighbor_actions, mask)
        loss = critic_regression(q_values, batch.actions, targets)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critics.online.parameters(), self.f.grad_clip)
        self.critic_optimizer.step()
        polyak_update(self.critics.target, self.critics.online, self.f.polyak)
        return loss.item()

    def actor_step(self, batch: Batch, lambda_rl: float) -> dict:
        batch = self._to(batch)
        self.actor.train()
        logits = self.actor(batch.returns, batch.x, batch.actions, batch.slots)
        q_values = None
        if lambda_rl > 0:
            B, L = batch.actions.shape
            with torch.no_grad():
                mask = batch.neighbor_mask[:, None].expand(B, L, -1)
                q_values = self.critics.values(batch.x, batch.neighbor_actions, mask)[0]
        reference_logits = None
        if self.reference_actor is not None:
            with torch.no_grad():
                reference_logits = self.reference_actor(batch.returns, batch.x, batch.actions, batch.slots)
        imitate = None if self.f.imitate_exploration else ~batch.explored
        loss, info = hybrid_actor_loss(
            logits,
            batch.actions,
            q_values,
            lambda_rl,
            self.f.lambda_entropy,
            imitate,
            reference_logits,
            self.f.lambda_kl,
            batch.weights,
        )
        self.actor_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.f.grad_clip)
        self.actor_optimizer.step()
        polyak_update(self.target_actor, self.actor, self.f.polyak)
        return info

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "critics": self.critics.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
