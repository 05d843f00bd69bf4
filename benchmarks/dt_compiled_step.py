"""Whether torch.compile (inductor's CPU backend) makes the cached decision step faster.

The package's eager step (``DecisionTransformer.step``: a key/value cache that grows with the
context) cannot be traced as it is: its cache is Python state whose length changes every slot, and
``incremental_linear`` keys a copy of each weight on its storage. The compiled candidate is the same
computation in static shapes, the form inductor needs: every layer's keys and values in one
full-capacity tensor (3 L tokens) written in place at the new tokens' positions, and every query
attending over the whole capacity with an additive mask that hides the positions not yet written.
Each block is two compiled graphs (layer norm and projections; attention, output projection and
MLP) with the cache write between them in eager mode; ``--whole-graph`` compiles the blocks, the
writes and the head as one graph instead, whose in-place writes into its inputs inductor copies.

Workload: the paper-default DT (d_model 128, 3 blocks, 4 heads, L = 20 slots) with PyTorch's
default initialization, ``--rows`` agent rows (default 2 x 19, a fine-tuning rollout), random
features and returns-to-go, ``--slots`` slots (two contexts by default), greedy actions fed back;
one thread. Timed: whole episodes of decisions (tokens, blocks, head, argmax), ``--repeats`` each
after a warm-up (the compiled one's warm-up compiles); median per slot. Check: both choose the
same action at every slot for every row, and their logits agree to float32 rounding (the script
exits non-zero otherwise).

Run:  uv run python benchmarks/dt_compiled_step.py [--rows 38 --slots 40 --repeats 5 --whole-graph]
Last line: {"name": "dt_compiled_step_ms", "value": compiled ms per slot, "unit": "ms",
"reference": eager ms per slot, "ratio": reference / value} (above 1: compiling pays).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

from hodt.config import ModelConfig
from hodt.models.decision_transformer import DecisionTransformer, DTConfig

OWN_FEATURES, SHARED_FEATURES, NEIGHBORS, ACTIONS = 5, 5, 6, 7  # the power scenario's shapes


def make_model() -> DecisionTransformer:
    m = ModelConfig()
    torch.manual_seed(0)
    model = DecisionTransformer(DTConfig(
        num_actions=ACTIONS, own_features=OWN_FEATURES, shared_features=SHARED_FEATURES,
        max_neighbors=NEIGHBORS, context=m.context, max_slots=1000, d_model=m.d_model,
        n_layer=m.n_layer, n_head=m.n_head, dropout=0.0,
    ))
    for module in model.modules():  # decisive weights: the argmax depends on the inputs
        if isinstance(module, (torch.nn.Linear, torch.nn.Embedding)):
            module.reset_parameters()
    return model.eval()


def eager_episode(model, returns, x) -> torch.Tensor:
    """The package's cached step over every slot; logits (slots, rows, A)."""
    logits, previous = [], None
    with torch.inference_mode():
        for slot in range(x.shape[0]):
            if slot % model.config.context == 0:
                cache, previous = model.new_cache(), None
            out = model.step(cache, returns[slot], x[slot], slot, previous)
            previous = out.argmax(-1)
            logits.append(out)
    return torch.stack(logits)


def projections(block, h):
    """Layer norm and the q, k, v projections of new tokens h (B, S, d), each (B, H, S, hd)."""
    B, S, d = h.shape
    heads = block.attn.n_head
    z = F.layer_norm(h, (d,), block.ln1.weight, block.ln1.bias, block.ln1.eps)
    return tuple(t.view(B, S, heads, d // heads).transpose(1, 2)
                 for t in F.linear(z, block.attn.qkv.weight, block.attn.qkv.bias).split(d, dim=2))


def attend(block, h, q, keys, values, mask):
    """The rest of a block: q over the whole capacity of keys/values (B, H, 3 L, hd) with the
    additive ``mask`` (S, 3 L), the output projection and the MLP, each with its residual."""
    B, S, d = h.shape
    scores = torch.matmul(q, keys.transpose(-1, -2)) * (d // block.attn.n_head) ** -0.5 + mask
    y = torch.matmul(torch.softmax(scores, -1), values).transpose(1, 2).reshape(B, S, d)
    h = h + F.linear(y, block.attn.proj.weight, block.attn.proj.bias)
    fc, _, out, _ = block.mlp
    z = F.layer_norm(h, (d,), block.ln2.weight, block.ln2.bias, block.ln2.eps)
    return h + F.linear(F.gelu(F.linear(z, fc.weight, fc.bias)), out.weight, out.bias)


def head(model, h):
    z = F.layer_norm(h[:, -1], h.shape[-1:], model.ln_f.weight, model.ln_f.bias, model.ln_f.eps)
    return F.linear(z, model.head.weight, model.head.bias)


def static_blocks(model, h, keys, values, index, mask, parts=(projections, attend, head)) -> torch.Tensor:
    """The blocks and head on new tokens h (B, S, d), the caches (n_layer, B, H, 3 L, hd) written at
    ``index`` (S,); ``parts`` computes the pieces between the writes."""
    project, rest, final = parts
    for depth, block in enumerate(model.blocks):
        q, k, v = project(block, h)
        keys[depth].index_copy_(2, index, k)
        values[depth].index_copy_(2, index, v)
        if depth == len(model.blocks) - 1:  # the top block: the last token's output only
            q, mask, h = q[:, :, -1:].contiguous(), mask[-1:], h[:, -1:]
        h = rest(block, h, q, keys[depth], values[depth], mask)
    return final(model, h)


def new_tokens(model, returns, x, slot: int, previous) -> torch.Tensor:
    """(B, 2 or 3, d): the previous action's token (within a context), R_slot and X_slot."""
    B, d = x.shape[0], model.config.d_model
    position = model.embed_slot.weight[slot]
    r = model.embed_return(returns.view(B, 1, 1)) + position
    o = model.embed_x(x.view(B, 1, -1)) + position
    tokens = [r, o]
    if previous is not None:
        tokens.insert(0, model.embed_action(previous).view(B, 1, d) + model.embed_slot.weight[slot - 1])
    return torch.cat(tokens, 1)


def static_episode(model, blocks, returns, x) -> torch.Tensor:
    """``eager_episode`` with full-capacity caches and masks, through ``blocks``."""
    c = model.config
    B, capacity, hd = x.shape[1], 3 * c.context, c.d_model // c.n_head
    masks = {}
    logits, previous = [], None
    with torch.no_grad():
        for slot in range(x.shape[0]):
            if slot % c.context == 0:
                keys = torch.zeros(c.n_layer, B, c.n_head, capacity, hd)
                values, length, previous = torch.zeros_like(keys), 0, None
            h = new_tokens(model, returns[slot], x[slot], slot, previous)
            S = h.shape[1]
            if (S, length) not in masks:
                allowed = torch.ones(S, capacity, dtype=torch.bool).tril(diagonal=length)
                masks[S, length] = torch.zeros(S, capacity).masked_fill_(~allowed, float("-inf"))
            out = blocks(model, h, keys, values, torch.arange(length, length + S), masks[S, length])
            length += S
            previous = out.argmax(-1)
            logits.append(out)
    return torch.stack(logits)


def per_slot_ms(episode, slots: int, repeats: int) -> tuple[float, torch.Tensor]:
    times, logits = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        logits = episode()
        times.append(time.perf_counter() - started)
    return statistics.median(times) / slots * 1e3, logits


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rows", type=int, default=38, help="agent rows E x K (default 2 x 19)")
    parser.add_argument("--slots", type=int, default=40, help="slots per episode")
    parser.add_argument("--repeats", type=int, default=5, help="timed episodes per path (median)")
    parser.add_argument("--whole-graph", action="store_true",
                        help="compile each step as one graph, cache writes included")
    args = parser.parse_args()
    if min(args.rows, args.slots, args.repeats) < 1:
        raise SystemExit("--rows, --slots and --repeats must be >= 1")
    torch.set_num_threads(1)
    model = make_model()
    generator = torch.Generator().manual_seed(1)
    x = torch.randn(args.slots, args.rows, model.config.x_dim, generator=generator)
    returns = torch.randn(args.slots, args.rows, generator=generator)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, 1 thread, load {load:.2f}; {args.rows} agent rows, {args.slots} slots")

    if args.whole_graph:
        compiled_blocks = torch.compile(static_blocks, dynamic=False)
    else:
        parts = tuple(torch.compile(part, dynamic=False) for part in (projections, attend, head))
        compiled_blocks = functools.partial(static_blocks, parts=parts)
    eager_ms, eager = per_slot_ms(lambda: eager_episode(model, returns, x), args.slots, args.repeats)
    static_ms, static = per_slot_ms(lambda: static_episode(model, static_blocks, returns, x), args.slots,
                                    args.repeats)
    started = time.perf_counter()
    static_episode(model, compiled_blocks, returns, x)
    compile_s = time.perf_counter() - started
    compiled_ms, compiled = per_slot_ms(lambda: static_episode(model, compiled_blocks,
                                                               returns, x), args.slots, args.repeats)
    for name, logits in (("static eager", static), ("compiled", compiled)):
        same = bool((logits.argmax(-1) == eager.argmax(-1)).all())
        difference = float((logits - eager).abs().max())
        print(f"{name}: same actions as the package's step {same}, largest logit difference {difference:.1e}")
        if not same or difference > 1e-4:
            print(f"{name} disagrees with the package's step", file=sys.stderr)
            return 1
    print(f"package's eager step {eager_ms:.2f} ms per slot; static shapes, eager {static_ms:.2f}; "
          f"static shapes, compiled {compiled_ms:.2f} (compiling and its first episode: {compile_s:.0f} s)")
    print(json.dumps({"name": "dt_compiled_step_ms", "value": round(compiled_ms, 3), "unit": "ms",
                      "reference": round(eager_ms, 3), "ratio": round(eager_ms / compiled_ms, 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
