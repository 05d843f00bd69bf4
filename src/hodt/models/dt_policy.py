"""The decision transformer as a LocalPolicy: each agent acts on its own X_k history only."""

from __future__ import annotations

import copy
import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import cache

import torch

from hodt.baselines.policy import LocalPolicy
from hodt.config import ModelConfig
from hodt.errors import UserError
from hodt.files import check_memory
from hodt.models.decision_transformer import DecisionTransformer, DTConfig, context_start

# Intra-op thread counts that enclosing ``rollout_threads`` replaced (the outermost is the process's).
_replaced_threads: list[int] = []

# Fewest agent rows a worker steps: below this the hand-off costs more than a second core saves
# (docs/scaling.md, "Agents in blocks").
MIN_BLOCK_ROWS = 128


@contextmanager
def rollout_threads(device) -> Iterator[None]:
    """One intra-op thread while the DT decides slot by slot on a CPU; torch's default afterwards.

    A decision is a few small matmuls (E K agents x 3 tokens). For those, PyTorch's thread pool
    gains nothing on an idle machine, and it loses badly as soon as anything else wants a core.
    Measured with ``benchmarks/dt_rollout.py`` on the 2-core development machine, per slot with the
    key/value cache:
    - idle: 19 agents 1.8-2.4 ms with one thread against 2.3-2.7 ms with two;
    - other processes contending: 19 agents 3.9 ms against 12.0 ms; 38 agents 7.3 against 23.9;
      304 agents 37.5 against 55.6.
    Training batches are large enough to gain from threads (``dt_train_throughput``: 42 against
    38 GFLOP/s), so only rollouts run under this. Many agents use the other cores as blocks of
    agents instead (``rollout_workers``, ``DecisionTransformerPolicy``).
    """
    if torch.device(device).type != "cpu":
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    _replaced_threads.append(threads)
    try:
        yield
    finally:
        _replaced_threads.pop()
        torch.set_num_threads(threads)


def rollout_workers() -> int:
    """Threads a CPU rollout may step blocks of agents on: torch's intra-op thread count, the one
    the outermost ``rollout_threads`` replaced while inside it."""
    return _replaced_threads[0] if _replaced_threads else torch.get_num_threads()


def agent_blocks(rows: int, workers: int) -> list[slice]:
    """At most ``workers`` contiguous, near-equal blocks of ``rows`` agent rows, none smaller than
    ``MIN_BLOCK_ROWS`` (one block when ``rows`` is below twice that)."""
    count = max(1, min(workers, rows // MIN_BLOCK_ROWS))
    bounds = [rows * i // count for i in range(count + 1)]
    return [slice(start, end) for start, end in zip(bounds[:-1], bounds[1:], strict=True)]


@cache
def _block_pool(workers: int, process: int) -> ThreadPoolExecutor:
    """Worker threads for blocks of agents, each on one intra-op thread (torch releases the GIL
    inside its operations, so the blocks run on separate cores); one pool per ``process`` id, as a
    forked child inherits the pool but not its threads."""
    return ThreadPoolExecutor(workers, thread_name_prefix="hodt-agents", initializer=torch.set_num_threads,
                              initargs=(1,))


def rollout_bytes(config: DTConfig, rows: int, use_cache: bool) -> int:
    """Memory of one rollout's decisions for ``rows`` (E K) agents, float32: the key/value cache
    (2 n_layer rows 3 L d) and, counted eight times, the widest activation (rows x new tokens x
    4 d; with ``use_cache`` False every token of the context is new)."""
    tokens = 3 * config.context
    cache = 2 * config.n_layer * rows * tokens * config.d_model * 4
    work = 8 * rows * (3 if use_cache else tokens) * 4 * config.d_model * 4
    return cache + work


PRECISIONS = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def _in_precision(model: DecisionTransformer, precision: str) -> DecisionTransformer:
    """``model`` itself in float32; in bfloat16, a copy whose transformer weights are bfloat16 (its
    feature scaler keeps full precision: the inputs are scaled first, then rounded)."""
    if precision == "float32":
        return model
    network = copy.deepcopy(model).to(PRECISIONS[precision])
    network.scaler = model.scaler
    return network.eval()


def decide(logits: torch.Tensor, decoding: str = "greedy", silence_threshold: float = 0.5) -> torch.Tensor:
    """Greedy actions from logits (..., A): the most likely action (``greedy``), or, with
    ``hierarchical``, silence (action 0) where P(silent) >= ``silence_threshold`` and the most likely
    nonzero action elsewhere."""
    if decoding == "greedy":
        return logits.argmax(dim=-1)
    silent = torch.softmax(logits, dim=-1)[..., 0] >= silence_threshold
    return torch.where(silent, 0, logits[..., 1:].argmax(dim=-1) + 1)


class DecisionTransformerPolicy(LocalPolicy):
    """Return-conditioned rollout of a shared DT over E episodes x K agents.

    The target return starts at ``target_return`` (raw reward units, one value for every agent)
    and is decremented by each agent's realized reward (paper Sec. II-B). ``use_cache`` selects the
    incremental key/value path; False recomputes the whole context every slot (the reference).
    ``greedy`` picks actions by ``decide`` with ``decoding`` and ``silence_threshold``; False samples.
    ``cap_return`` keeps the target at or below the largest return-to-go of the model's training data
    (``FeatureScaler.return_ceiling``), where the paper's plain decrement would leave it.
    ``extrapolate_return`` conditions each agent on the lower of that target and its return so far
    extrapolated to the episode's end (its mean reward per slot times the slots left of the model's
    ``max_slots``): in an episode costlier than the data's best, the agent is conditioned on the
    cost it is meeting rather than on one the data reached only in lighter episodes.

    On a CPU the cached step splits the E K agents into ``agent_blocks`` over ``workers`` threads
    (None: ``rollout_workers``), each block with its own cache, and applies the action head to all
    rows at once. A block's rows give the same bits as the whole batch's (tests/test_scaling.py), so
    actions never depend on the number of workers.
    """

    def __init__(self, model: DecisionTransformer, target_return: float, greedy: bool = True,
                 use_cache: bool = True, generator: torch.Generator | None = None,
                 decoding: str = "greedy", silence_threshold: float = 0.5, workers: int | None = None,
                 cap_return: bool = False, extrapolate_return: bool = False, precision: str = "float32"):
        # read once: a per-slot read of a device buffer would synchronize with the device every slot
        self.ceiling = float(model.scaler.return_ceiling) if cap_return else None
        if self.ceiling == float("inf"):
            raise UserError("this model has no return ceiling (saved before hodt recorded one): pretrain it "
                            "again, or set model.cap_return_to_go=false")
        self.model = model.eval()
        self.network = _in_precision(self.model, precision)  # what computes the decisions
        self.extrapolate_return = extrapolate_return
        self.workers = workers
        self.target_return = float(target_return)
        self.greedy = greedy
        self.decoding, self.silence_threshold = decoding, silence_threshold
        self.use_cache = use_cache
        self.generator = generator
        self._reset()

    @classmethod
    def for_config(cls, model: DecisionTransformer, target_return: float, config: ModelConfig,
                   **kwargs) -> DecisionTransformerPolicy:
        """The policy decoding and conditioning as ``config`` (``Config.model``) says."""
        return cls(model, target_return, decoding=config.decoding, silence_threshold=config.silence_threshold,
                   cap_return=config.cap_return_to_go, extrapolate_return=config.extrapolate_return_to_go,
                   precision=config.inference_precision, **kwargs)

    def _reset(self):
        self.target = None  # (E, K) the target still to collect: the start minus the rewards received
        self.collected = None  # (E, K) the rewards received
        self.recorded_slots = 0
        self.remaining = None  # (E, K) the return-to-go the next decision is conditioned on
        self.cache = None  # one per block of agents
        self.blocks: list[slice] = [slice(None)]
        self.previous_action = None
        self.history: dict[str, list] = {"returns": [], "x": [], "actions": []}

    def act(self, observation) -> torch.Tensor:
        """The ``LocalPolicy`` interface: the actions (E, K) for a simulator's observation."""
        o = observation
        return self.act_on(o.own, o.neighbors, o.neighbor_mask, o.slot)

    def act_on(self, own: torch.Tensor, neighbors: torch.Tensor, neighbor_mask: torch.Tensor,
               slot: int) -> torch.Tensor:
        """The actions (E, K) for every agent's O_k (E, K, F), what its neighbors share (E, K, N, F_s)
        and which neighbor slots are real (E, K, N), at ``slot`` of the episode (0 starts one)."""
        # Inference mode skips autograd's bookkeeping (measured 9% per slot with the cache); the
        # action is cloned out of it so that callers may use it in training (e.g. embed it).
        with torch.inference_mode():
            action = self._decide(own, neighbors, neighbor_mask, slot)
        return action.clone()

    def _decide(self, own, neighbors, neighbor_mask, slot: int) -> torch.Tensor:
        E, K, _ = own.shape
        device = own.device
        if slot == 0:
            self._reset()
            check_memory(rollout_bytes(self.model.config, E * K, self.use_cache),
                         f"the decision transformer's rollout of {E} x {K} agents", "use fewer episodes")
            self.target = self._capped(torch.full((E, K), self.target_return, dtype=torch.float64,
                                                  device=device))
            self.collected = torch.zeros_like(self.target)
            self.remaining = self.target
            if device.type == "cpu":
                self.blocks = agent_blocks(E * K, self.workers or rollout_workers())
        model = self.network
        dtype = model.embed_return.weight.dtype
        x = self.model.scaler(own, neighbors, neighbor_mask).reshape(E * K, -1).to(dtype)
        returns = self.model.scaler.returns(self.remaining).reshape(E * K).to(dtype)
        restart = slot == context_start(slot, model.config.context)
        if self.use_cache:
            if restart:
                self.cache = [model.new_cache() for _ in self.blocks]
            previous = None if restart else self.previous_action
            logits = self._step(returns, x, slot, previous)
        else:
            if restart:
                self.history = {"returns": [], "x": [], "actions": []}
            self.history["returns"].append(returns)
            self.history["x"].append(x)
            self.history["actions"].append(torch.zeros(E * K, dtype=torch.long, device=device))
            start = slot - len(self.history["x"]) + 1
            slots = torch.arange(start, slot + 1, device=device).expand(E * K, -1)
            logits = model(torch.stack(self.history["returns"], 1), torch.stack(self.history["x"], 1),
                           torch.stack(self.history["actions"], 1), slots)[:, -1]
        logits = logits.float()
        if self.greedy:
            action = decide(logits, self.decoding, self.silence_threshold)
        else:
            probabilities = torch.softmax(logits.double(), dim=-1)
            action = torch.multinomial(probabilities, 1, generator=self.generator).squeeze(-1)
        self.previous_action = action
        if not self.use_cache:
            self.history["actions"][-1] = action
        return action.reshape(E, K)

    def _step(self, returns, x, slot: int, previous) -> torch.Tensor:
        """The cached step of every block of agents, then the head over all rows (whose narrow
        matmul may round differently for fewer rows)."""
        def block(cache, rows):
            with torch.inference_mode():  # a per-thread mode: the worker needs its own
                return self.network.step_hidden(cache, returns[rows], x[rows], slot,
                                              None if previous is None else previous[rows])

        if len(self.blocks) == 1:
            hidden = block(self.cache[0], self.blocks[0])
        else:
            pool = _block_pool(len(self.blocks), os.getpid())
            hidden = torch.cat(list(pool.map(block, self.cache, self.blocks)))
        return self.network.step_head(hidden)

    def played(self, actions: torch.Tensor) -> None:
        """The actions (E, K) actually played this slot, when a wrapper (exploration) replaced some:
        the history the transformer conditions on holds what was played, not what it proposed."""
        self.previous_action = actions.reshape(-1)
        if not self.use_cache:
            self.history["actions"][-1] = self.previous_action

    def record(self, reward: torch.Tensor) -> None:
        """Decrement each agent's target by the reward it just received (and, extrapolating, condition
        the next decision on the lower of the target and the pace of the rewards so far)."""
        reward = reward.to(self.target.dtype)
        self.target = self._capped(self.target - reward)
        self.remaining = self.target
        if self.extrapolate_return:
            self.collected = self.collected + reward
            self.recorded_slots += 1
            slots_left = max(self.model.config.max_slots - self.recorded_slots, 0)
            pace = self.collected / self.recorded_slots * slots_left
            self.remaining = self._capped(torch.minimum(self.target, pace))

    def _capped(self, remaining: torch.Tensor) -> torch.Tensor:
        return remaining if self.ceiling is None else remaining.clamp(max=self.ceiling)
