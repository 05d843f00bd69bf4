"""Training throughput of the decision transformer, and its FLOP/s against a dense fp32 matmul.

One training step is what ``hodt.train.pretrain`` does per step: forward over a batch of windows of
L slots (3 L tokens each), cross-entropy, backward, gradient-norm clipping and an AdamW step. The
model is the paper-default ``ModelConfig`` (d_model 128, 3 layers, 4 heads, context L = 20) on a
power-allocation-shaped input (5 own features, 5 shared, 6 neighbors, 7 actions, 1000 slots);
inputs are random (throughput does not depend on their values).

FLOPs per token, counted exactly (the usual 6 N + 12 n_layer d (3L) estimate overcounts here: the
embeddings and the head run on one token in three, the action embedding is a lookup, the first
layer of the X embedding needs no input gradient, and causal attention uses (3L + 1) / 2
keys per query on average). This script counts: per token, averaged over a window,
    6 N_blocks + 12 n_layer d (3L + 1) / 2 + (4 N_xembed,1 + 6 N_xembed,2 + 4 N_return + 6 N_head
    + 6 N_ln_f) / 3,
and reports achieved FLOP/s with that count (the optimizer step, the
layer norms' elementwise work and the softmax are not counted: they are overhead, not FLOPs the
model needs).

Reference: a dense fp32 2048 x 2048 @ 2048 x 2048 matmul (2 n^3 FLOPs) on the same device, timed
between the training repeats (so a change of machine load hits both); the ratio is the fraction of
that matmul rate the training step achieves.

Run:  uv run python benchmarks/dt_train_throughput.py [--batch 64 --steps 8 --repeats 5 --device cpu]
The last line printed is one JSON object {name, value, unit, reference, ratio}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch
import torch.nn.functional as F

from hodt.config import ModelConfig, PretrainConfig
from hodt.models.decision_transformer import DecisionTransformer, DTConfig

OWN_FEATURES, SHARED_FEATURES, MAX_NEIGHBORS, NUM_ACTIONS, MAX_SLOTS = 5, 5, 6, 7, 1000


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def paper_model() -> DecisionTransformer:
    m = ModelConfig()
    return DecisionTransformer(DTConfig(
        num_actions=NUM_ACTIONS, own_features=OWN_FEATURES, shared_features=SHARED_FEATURES,
        max_neighbors=MAX_NEIGHBORS, context=m.context, max_slots=MAX_SLOTS, d_model=m.d_model,
        n_layer=m.n_layer, n_head=m.n_head, dropout=m.dropout,
    ))


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def exact_flops_per_token(model: DecisionTransformer) -> float:
    """Forward + backward FLOPs per token of a training window (see the module docstring)."""
    c = model.config
    tokens = 3 * c.context
    every_token = 6 * count(model.blocks)
    attention = 12 * c.n_layer * c.d_model * (tokens + 1) / 2  # QK^T and AV, fwd + 2x bwd, causal
    one_in_three = (4 * count(model.embed_x[0]) + 6 * count(model.embed_x[2]) + 4 * count(model.embed_return)
                    + 6 * count(model.head) + 6 * count(model.ln_f))
    return every_token + attention + one_in_three / 3


def random_batch(batch: int, context: int, x_dim: int, device, generator):
    returns = torch.randn(batch, context, generator=generator)
    x = torch.randn(batch, context, x_dim, generator=generator)
    actions = torch.randint(NUM_ACTIONS, (batch, context), generator=generator)
    start = torch.randint(MAX_SLOTS - context + 1, (batch, 1), generator=generator)
    slots = start + torch.arange(context)
    return tuple(t.to(device) for t in (returns, x, actions, slots))


def time_training(model, optimizer, batches, steps: int, grad_clip: float, device) -> float:
    model.train()
    sync(device)
    started = time.perf_counter()
    for i in range(steps):
        returns, x, actions, slots = batches[i % len(batches)]
        logits = model(returns, x, actions, slots)
        loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        optimizer.step()
    sync(device)
    return time.perf_counter() - started


def make_matmul(n: int, device):
    generator = torch.Generator().manual_seed(1)
    a = torch.randn(n, n, generator=generator).to(device)
    b = torch.randn(n, n, generator=generator).to(device)
    torch.matmul(a, b)  # warm-up

    def timed() -> float:
        sync(device)
        started = time.perf_counter()
        torch.matmul(a, b)
        sync(device)
        return time.perf_counter() - started

    return timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=64, help="windows per step (pretrain.batch_size)")
    parser.add_argument("--steps", type=int, default=8, help="training steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    parser.add_argument("--matmul-size", type=int, default=2048, help="n of the n x n reference matmul")
    parser.add_argument("--matmul-repeats", type=int, default=2, help="timed reference matmuls per repeat")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = parser.parse_args()
    if min(args.batch, args.steps, args.repeats, args.matmul_size, args.matmul_repeats) < 1:
        raise SystemExit("--batch, --steps, --repeats, --matmul-size and --matmul-repeats must be >= 1")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = False  # an fp32 reference, and fp32 training
    torch.backends.cudnn.allow_tf32 = False

    torch.manual_seed(0)
    model = paper_model().to(device)
    c = model.config
    p = PretrainConfig()
    optimizer = torch.optim.AdamW(model.parameters(), lr=p.learning_rate, weight_decay=p.weight_decay)
    generator = torch.Generator().manual_seed(0)
    batches = [random_batch(args.batch, c.context, c.x_dim, device, generator) for _ in range(4)]
    tokens_per_step = 3 * args.batch * c.context
    exact = exact_flops_per_token(model)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, load {load:.2f}")
    print(f"model: d_model {c.d_model}, {c.n_layer} layers, {c.n_head} heads, context {c.context} slots "
          f"({3 * c.context} tokens), x_dim {c.x_dim}, {NUM_ACTIONS} actions, {model.num_parameters():,} "
          f"parameters ({count(model.blocks):,} in the blocks)")
    print(f"FLOPs/token (fwd+bwd), exact count: {exact:,.0f}")

    time_training(model, optimizer, batches, 2, p.grad_clip, device)  # warm-up
    matmul = make_matmul(args.matmul_size, device)
    n = args.matmul_size
    rates, matmul_rates = [], []
    for r in range(args.repeats):  # training and reference interleaved: load drifts hit both alike
        seconds = time_training(model, optimizer, batches, args.steps, p.grad_clip, device)
        rates.append(tokens_per_step * args.steps / seconds)
        matmul_rates += [2.0 * n**3 / matmul() for _ in range(args.matmul_repeats)]
        print(f"train  batch {args.batch} x {args.steps} steps, run {r + 1}: {seconds:.3f} s, "
              f"{1e3 * seconds / args.steps:.1f} ms/step, {rates[-1]:,.0f} tokens/s; matmul "
              f"{matmul_rates[-1] / 1e9:,.1f} GFLOP/s")
    tokens_per_s = statistics.median(rates)
    achieved = tokens_per_s * exact
    reference = statistics.median(matmul_rates)
    print(f"training median: {tokens_per_s:,.0f} tokens/s = {tokens_per_s / (3 * c.context):,.0f} windows/s "
          f"= {achieved / 1e9:,.2f} GFLOP/s")
    print(f"dense fp32 matmul {n}x{n} @ {n}x{n} median: {reference / 1e9:,.2f} GFLOP/s")
    print(f"fraction of matmul rate: {achieved / reference:.3f}")
    print(json.dumps({"name": "dt_train_throughput", "value": achieved, "unit": "FLOP/s",
                      "reference": reference, "ratio": achieved / reference}))


if __name__ == "__main__":
    main()
