"""The multi-agent decision transformer shared by all agents (paper Sec. II-B).

Each agent's trajectory is a sequence of slots; slot t contributes three tokens in this order,

    R_t (return-to-go)   X_t (aggregate information)   a_t (action)

each from its own embedding, plus a learned embedding of the within-episode slot index t shared by
the slot's three tokens. A causal GPT reads the interleaved sequence and the action head reads the
output at X_t, so a_t is predicted from R_{<=t}, X_{<=t} and a_{<t}.

The action head, as the paper's, gives one logit per action.

Context. The policy conditions on at most L slots. Its context restarts every L slots (slot t sees
slots L floor(t / L) .. t): training windows contain every such prefix, and a restart makes the
incremental path exact. A sliding window would force a full recompute at every slot in every layer
above the first (the cached keys of deeper layers depend on tokens that leave the window), which is
the cost the key/value cache exists to avoid. ``context_start`` is the single definition both
paths use.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class DTConfig:
    num_actions: int  # |A_k|
    own_features: int  # F: entries of O_k
    shared_features: int  # F_s: entries each neighbor shares
    max_neighbors: int  # N: padded neighbor slots
    context: int  # L: slots of history
    max_slots: int  # episode length: size of the slot-index embedding
    d_model: int  # embedding width
    n_layer: int  # transformer blocks
    n_head: int  # attention heads
    dropout: float  # dropout probability in training

    @property
    def x_dim(self) -> int:
        return self.own_features + self.max_neighbors * (self.shared_features + 1)


def context_start(slot: int, context: int) -> int:
    """First slot of the context at ``slot``: the context restarts every ``context`` slots."""
    return (slot // context) * context


class FeatureScaler(nn.Module):
    """Raw features -> signed log1p, standardized; statistics from the training dataset.

    Features span many orders of magnitude (gains ~1e-12 W, backlogs ~1e6 bits), so each entry is
    mapped to sign(x) log1p(|x| / s) with s its median non-zero magnitude, then standardized. The
    statistics are buffers: they are saved with the model and reused at evaluation.
    """

    def __init__(self, own_features: int, shared_features: int):
        super().__init__()
        for prefix, n in (("own", own_features), ("shared", shared_features)):
            self.register_buffer(f"{prefix}_scale", torch.ones(n))
            self.register_buffer(f"{prefix}_mean", torch.zeros(n))
            self.register_buffer(f"{prefix}_std", torch.ones(n))
        self.register_buffer("return_scale", torch.ones(()))
        # the largest return-to-go of the training data: the cap of a capped rollout's target
        self.register_buffer("return_ceiling", torch.tensor(float("inf"), dtype=torch.float64))

    @staticmethod
    def _squash(x: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        return torch.sign(x) * torch.log1p(x.abs() / scale)

    @torch.no_grad()
    def fit(self, own: torch.Tensor, shared: torch.Tensor, episode_returns: torch.Tensor,
            returns_to_go: torch.Tensor) -> None:
        """own (..., F); shared (M, F_s) rows of real neighbors only; episode returns and every
        return-to-go of the dataset."""
        for prefix, values in (("own", own.reshape(-1, own.shape[-1])), ("shared", shared)):
            if values.shape[0] == 0:  # e.g. a single link: no neighbor ever shares anything
                continue  # keep the identity transform (scale 1, mean 0, std 1)
            values = values.double()
            magnitude = values.abs()
            scale = torch.stack([
                magnitude[:, f][magnitude[:, f] > 0].median() if (magnitude[:, f] > 0).any()
                else torch.tensor(1.0, dtype=torch.float64) for f in range(values.shape[1])
            ])
            squashed = self._squash(values, scale)
            getattr(self, f"{prefix}_scale").copy_(scale)
            getattr(self, f"{prefix}_mean").copy_(squashed.mean(0))
            getattr(self, f"{prefix}_std").copy_(squashed.std(0).clamp(min=1e-6))
        self.return_scale.copy_(episode_returns.double().abs().mean().clamp(min=1.0))
        self.return_ceiling.copy_(returns_to_go.double().max())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a model saved before the ceiling existed loads uncapped (+inf)
        state_dict.setdefault(prefix + "return_ceiling", self.return_ceiling.clone())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, own: torch.Tensor, neighbors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """own (..., F), neighbors (..., N, F_s), mask (..., N) -> X token input (..., x_dim)."""
        own_n = (self._squash(own.float(), self.own_scale) - self.own_mean) / self.own_std
        shared_n = (self._squash(neighbors.float(), self.shared_scale) - self.shared_mean) / self.shared_std
        m = mask.float()
        shared_n = shared_n * m[..., None]  # padded neighbors contribute nothing
        return torch.cat([own_n, shared_n.flatten(-2), m], dim=-1)

    def returns(self, returns_to_go: torch.Tensor) -> torch.Tensor:
        return (returns_to_go / self.return_scale).float()


class LayerCache:
    """One layer's keys and values for one context, preallocated for its 3 L tokens.

    Appending writes in place; a growing ``torch.cat`` would copy the whole cache at every slot.
    In reduced precision the keys are stored transposed, (B, H, hd, capacity), so that the scores
    are a plain batched matmul: against a transposed view, bfloat16's matmul copies the keys first
    (measured 3.3x slower at 1,027 agents). float32 keeps (B, H, capacity, hd), whose matmul gives
    the bits every committed result was computed with.
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.keys: torch.Tensor | None = None  # (B, H, capacity, hd), or (B, H, hd, capacity) transposed
        self.values: torch.Tensor | None = None  # (B, H, capacity, hd)
        self.transposed = False
        self.length = 0

    def append(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """k, v (B, H, S, hd) -> the scores' right operand, every cached key so far transposed
        (B H, hd, length), and every value so far (B H, length, hd), as views."""
        B, H, S, hd = k.shape
        if self.keys is None:
            self.transposed = k.dtype != torch.float32
            keys_shape = (B, H, hd, self.capacity) if self.transposed else (B, H, self.capacity, hd)
            self.keys = k.new_empty(keys_shape)
            self.values = v.new_empty(B, H, self.capacity, hd)
            # the same memory as (B H, ...): the attention's batched matmuls read these
            self._heads = (self.keys.view(B * H, *keys_shape[2:]), self.values.view(B * H, self.capacity, hd))
        end = self.length + S
        if end > self.capacity:
            raise RuntimeError(f"the context holds {self.capacity} tokens; restart it (context_start)")
        if self.transposed:
            self.keys.narrow(3, self.length, S).copy_(k.transpose(2, 3))
        else:
            self.keys.narrow(2, self.length, S).copy_(k)
        self.values.narrow(2, self.length, S).copy_(v)
        self.length = end
        keys, values = self._heads
        keys_t = keys[:, :, :end] if self.transposed else keys[:, :end].transpose(1, 2)
        return keys_t, values[:, :end]


class CausalSelfAttention(nn.Module):
    def __init__(self, config: DTConfig):
        super().__init__()
        assert config.d_model % config.n_head == 0
        self.n_head = config.n_head
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model)
        self.proj = nn.Linear(config.d_model, config.d_model)
        self.dropout = config.dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, S, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)
        heads = (B, S, self.n_head, C // self.n_head)
        q, k, v = (t.view(heads).transpose(1, 2) for t in (q, k, v))  # (B, H, S, hd)
        dropout = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=dropout)
        y = y.transpose(1, 2).contiguous().view(B, S, C)  # (B, S, C)
        return F.dropout(self.proj(y), dropout, self.training)

    def incremental(
        self, x: torch.Tensor, cache: LayerCache, bias: torch.Tensor | None, last_only: bool
    ) -> torch.Tensor:
        """The new tokens x (B, S, C) attend to every cached token and causally among themselves
        (``bias`` (S, past + S): 0 where allowed, -inf elsewhere; None when S = 1). With
        ``last_only`` only the last token's output is computed (the top layer needs no other)."""
        B, S, C = x.shape
        hd = C // self.n_head
        q, k, v = incremental_linear(self.qkv, x).split(C, dim=2)
        k, v = (t.view(B, S, self.n_head, hd).transpose(1, 2) for t in (k, v))
        keys_t, values = cache.append(k, v)
        if last_only:
            q, S, bias = q[:, -1:], 1, None  # the last token may attend to everything
        q = q.view(B, S, self.n_head, hd).transpose(1, 2).reshape(B * self.n_head, S, hd)
        # Explicit softmax attention, scale and mask fused into one baddbmm: for a handful of
        # queries this is cheaper than the fused attention kernel (measured).
        if bias is None:
            scores = torch.bmm(q, keys_t).mul_(hd**-0.5)
        else:
            scores = torch.baddbmm(bias, q, keys_t, alpha=hd**-0.5)
        y = torch.bmm(torch.softmax(scores, dim=-1), values).view(B, self.n_head, S, hd)
        return incremental_linear(self.proj, y.transpose(1, 2).reshape(B, S, C))


def _layer_norm(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def incremental_linear(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` for the incremental path, against a copy of the weight stored transposed.

    On the 19-57 rows of a decision step, ``addmm`` against a contiguous (in, out) weight is up to
    3x faster than against ``F.linear``'s transposed view of the (out, in) one (19 x 512 -> 128:
    23 against 68 us, one thread), and it gives the same bits: the same kernel and summation order,
    only the layout of one operand differs (the tests compare both paths bit for bit). The copy is
    remade whenever the weight changed (an optimizer step, ``load_state_dict``, ``.to``). While
    autograd records, it is plain ``F.linear``: a detached copy would cut the weight's gradient.
    """
    weight = layer.weight
    if (torch.is_grad_enabled() and weight.requires_grad) or weight.is_inference():
        return F.linear(x, weight, layer.bias)  # (inference tensors keep no version to check)
    stamp = (weight.data_ptr(), weight._version)
    cached = getattr(layer, "_transposed_weight", None)
    if cached is None or cached[0] != stamp:
        cached = (stamp, weight.detach().t().contiguous())
        layer._transposed_weight = cached
    rows = x.reshape(-1, x.shape[-1])
    out = torch.addmm(layer.bias, rows, cached[1]) if layer.bias is not None else rows.mm(cached[1])
    return out.view(*x.shape[:-1], out.shape[-1])


class Block(nn.Module):
    def __init__(self, config: DTConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(config.d_model)
        self.attn = CausalSelfAttention(config)
        self.ln2 = nn.LayerNorm(config.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(config.d_model, 4 * config.d_model),
            nn.GELU(),
            nn.Linear(4 * config.d_model, config.d_model),
            nn.Dropout(config.dropout),
        )

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))

    def incremental(self, x, cache: LayerCache, bias, last_only: bool = False):
        """``forward``'s module calls in their functional forms, without the eval-mode dropout call:
        the same kernels, hence the same bits, without ``nn.Module.__call__``'s overhead (a
        decision step is about 120 small operations, and overhead was half its time)."""
        attended = self.attn.incremental(_layer_norm(self.ln1, x), cache, bias, last_only)
        x = (x[:, -1:] if last_only else x) + attended
        fc, gelu, out, dropout = self.mlp
        hidden = F.gelu(incremental_linear(fc, _layer_norm(self.ln2, x)), approximate=gelu.approximate)
        h = incremental_linear(out, hidden)
        return x + (dropout(h) if self.training else h)


class DecisionTransformer(nn.Module):
    def __init__(self, config: DTConfig):
        super().__init__()
        self.config = config
        d = config.d_model
        self.scaler = FeatureScaler(config.own_features, config.shared_features)
        self.embed_return = nn.Linear(1, d)
        self.embed_x = nn.Sequential(nn.Linear(config.x_dim, d), nn.Tanh(), nn.Linear(d, d))
        self.embed_action = nn.Embedding(config.num_actions, d)
        self.embed_slot = nn.Embedding(config.max_slots, d)
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, config.num_actions)
        self._biases: dict = {}
        self.apply(self._init)

    @staticmethod
    def _init(module):
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, std=0.02)

    def _tokens(self, returns, x, actions, slots):
        """returns (B, S), x (B, S, x_dim), actions (B, S), slots (B, S) -> (B, 3S, d)."""
        slot = self.embed_slot(slots)  # (B, S, d)
        r = self.embed_return(returns.unsqueeze(-1)) + slot
        o = self.embed_x(x) + slot
        a = self.embed_action(actions) + slot
        B, S, d = r.shape
        return torch.stack([r, o, a], dim=2).reshape(B, 3 * S, d)  # R_1, X_1, a_1, R_2, ...

    def forward(self, returns, x, actions, slots) -> torch.Tensor:
        """Full-context path: logits (B, S, A) for a_t at every slot of the windows."""
        h = self.drop(self._tokens(returns, x, actions, slots))
        for block in self.blocks:
            h = block(h)
        return self.head(self.ln_f(h[:, 1::3]))  # outputs at the X_t tokens

    def new_cache(self) -> list[LayerCache]:
        """An empty key/value cache for one context (every layer, up to 3 L tokens)."""
        return [LayerCache(3 * self.config.context) for _ in self.blocks]

    def step(self, cache: list[LayerCache], returns, x, slot: int, previous_action=None) -> torch.Tensor:
        """Incremental path: feed slot ``slot`` (and the action of the slot before it, unless the
        context restarts here) into ``cache``; returns logits (B, A) for a_slot.

        returns (B,), x (B, x_dim), previous_action (B,) or None at a context start.
        """
        return self.step_head(self.step_hidden(cache, returns, x, slot, previous_action))

    def step_hidden(self, cache: list[LayerCache], returns, x, slot: int,
                    previous_action=None) -> torch.Tensor:
        """``step`` up to the last block's output at X_slot (B, d). Each row depends on its own
        agent's inputs and cache only, so blocks of agents may be stepped separately."""
        B = x.shape[0]
        slot_embedding = self.embed_slot.weight[slot]
        r = incremental_linear(self.embed_return, returns.view(B, 1, 1)) + slot_embedding
        x_in, _, x_out = self.embed_x
        o = incremental_linear(x_out, torch.tanh(incremental_linear(x_in, x.view(B, 1, -1)))) + slot_embedding
        tokens = [r, o]
        if previous_action is not None:
            a = F.embedding(previous_action.view(B, 1), self.embed_action.weight)
            a = a + self.embed_slot.weight[slot - 1]
            tokens.insert(0, a)
        h = torch.cat(tokens, dim=1)  # (B, 2 or 3, d)
        bias = self._causal_bias(h.shape[1], cache[0].length, x.device, h.dtype)
        last = len(self.blocks) - 1
        for depth, (block, layer_cache) in enumerate(zip(self.blocks, cache, strict=True)):
            h = block.incremental(h, layer_cache, bias, last_only=depth == last)
        return h[:, -1]

    def step_head(self, hidden: torch.Tensor) -> torch.Tensor:
        """The last block's outputs (B, d) -> logits (B, A): final layer norm and action head."""
        return incremental_linear(self.head, _layer_norm(self.ln_f, hidden))

    def _causal_bias(self, new: int, past: int, device, dtype=torch.float32) -> torch.Tensor:
        """(new, past + new) additive mask: 0 where a new token may attend, -inf elsewhere; built
        once per shape (a context has 3 L of them) instead of at every slot."""
        key = (new, past, str(device), dtype)
        bias = self._biases.get(key)
        if bias is None:
            allowed = torch.ones(new, past + new, dtype=torch.bool, device=device).tril(diagonal=past)
            bias = torch.zeros(new, past + new, device=device, dtype=dtype)
            bias.masked_fill_(~allowed, float("-inf"))
            self._biases[key] = bias
        return bias

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
