"""Seeds for the independent random streams of every episode.

Every episode draws its layout, fading, arrivals and mobility from its own generator, derived from
``(purpose, seed, episode, stream)`` with NumPy's ``SeedSequence``. The purpose is part of the
derivation key, so evaluation, dataset and exploration episodes can never share a realization,
whatever integer seeds the user picks: disjointness holds by construction, not by convention.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import torch

from hodt.errors import UserError

# appended, never reordered: a purpose's index is part of every derived seed
PURPOSES = ("evaluation", "dataset", "exploration", "policy", "validation", "test")

# Test seeds whose episodes have been scored for many candidates: development episodes now, open
# to every command (docs/model.md, "Seed roles"). Every other test seed is sealed.
RETIRED_TEST_SEEDS = frozenset({0})

_sealed_scoring = 0  # >0 inside ``sealed_test_scoring``


def is_sealed(purpose: str, seed: int) -> bool:
    """Whether (purpose, seed) names sealed test episodes."""
    return purpose == "test" and seed not in RETIRED_TEST_SEEDS


@contextmanager
def sealed_test_scoring() -> Iterator[None]:
    """Opens the sealed test episodes to the code inside: only the commands that write a line in
    the test ledger first (``hodt.evaluate.ledger.scoring_test``) enter it."""
    global _sealed_scoring
    _sealed_scoring += 1
    try:
        yield
    finally:
        _sealed_scoring -= 1


def check_not_sealed(purpose: str, seed: int) -> None:
    """A one-line ``UserError`` for sealed test episodes asked for outside ``sealed_test_scoring``."""
    if is_sealed(purpose, seed) and not _sealed_scoring:
        retired = ", ".join(map(str, sorted(RETIRED_TEST_SEEDS)))
        raise UserError(
            f"the test episodes of seed {seed} are sealed: only hodt reproduce, sweep, study and rescore "
            f"score them, each after a line in the test ledger; look at development episodes instead "
            f"(the evaluation purpose, or the retired test seed {retired})"
        )
STREAMS = ("layout", "fading", "arrivals", "mobility", "actions", "action-noise")


def stream_seed(purpose: str, seed: int, episode: int, stream: str) -> int:
    """A 63-bit seed for one random stream of one episode."""
    if purpose not in PURPOSES:
        raise UserError(f"unknown seed purpose {purpose!r}; expected one of {', '.join(PURPOSES)}")
    if stream not in STREAMS:
        raise UserError(f"unknown random stream {stream!r}; expected one of {', '.join(STREAMS)}")
    if seed < 0 or episode < 0:
        raise UserError(f"seeds and episode indices must be >= 0, got seed={seed}, episode={episode}")
    sequence = np.random.SeedSequence(
        entropy=seed, spawn_key=(PURPOSES.index(purpose), episode, STREAMS.index(stream))
    )
    return int(sequence.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def generators(purpose: str, seed: int, episodes, stream: str) -> list:
    """One CPU ``torch.Generator`` per episode for ``stream``.

    An entry of ``episodes`` is an episode index under (``purpose``, ``seed``), or a full key
    ``(purpose, seed, index)``: one batch may then mix, say, an exploration episode with the
    evaluation episode, each drawing exactly what it would draw alone. Generators live on the CPU
    so that an episode's realization is bit-identical on every device.
    """
    out = []
    for episode in episodes:
        key = tuple(episode) if isinstance(episode, (tuple, list)) else (purpose, seed, episode)
        check_not_sealed(*key[:2])
        generator = torch.Generator(device="cpu")
        generator.manual_seed(stream_seed(*key, stream))
        out.append(generator)
    return out


class ChunkedDraws:
    """Per-episode random draws served slot by slot, generated a fixed chunk of slots at a time.

    Drawing each episode's slots in chunks (one generator call per episode per ``chunk`` slots)
    keeps the per-slot cost independent of the number of episodes, while every episode's sequence
    depends only on its own seed: the same episode gives the same numbers alone or in any batch.
    """

    # Episodes' generators are independent, so their chunks can be drawn concurrently: PyTorch
    # releases the GIL inside each draw, and a CPU generator's draw is single-threaded.
    _pool: ThreadPoolExecutor | None = None

    @classmethod
    def _draw_pool(cls) -> ThreadPoolExecutor:
        if cls._pool is None:
            cls._pool = ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)))
        return cls._pool

    def __init__(self, gens: list, draw, chunk: int, device: torch.device, transform=None,
                 limit: int | None = None):
        self._gens = gens
        self._draw = draw  # draw(generator, chunk) -> tensor (chunk, ...)
        self._chunk = chunk
        self._device = device
        # applied to each whole chunk (chunk, E, ...) in the background, chunks strictly in order,
        # so it may carry state from one chunk to the next (a recursion over slots)
        self._transform = transform
        self._buffer: torch.Tensor | None = None
        self._position = chunk
        # The next chunk is drawn in the background while this one is served: the simulator's
        # per-slot work is small tensors on one core, so the draws overlap it on another. Draws
        # stay in order (one chunk in flight), so every sequence is the one drawn synchronously.
        # ``limit`` (draws that will be served at most) keeps it from drawing a chunk nobody needs.
        self._ahead = None if limit is None else -(-limit // chunk)  # chunks left to draw ahead
        self._pending = self._submit()

    def _submit(self):
        if self._ahead is not None:
            if self._ahead == 0:
                return None
            self._ahead -= 1
        return self._draw_pool().submit(self._draw_chunk, torch.get_num_threads())

    def _draw_chunk(self, threads: int) -> torch.Tensor:
        # OpenMP's thread count is per thread: match the caller's, so that a chunk transform splits
        # its work exactly as the same operations on the caller's thread would. A precaution: where
        # a split falls decides which entries take a kernel's scalar tail instead of its vector loop.
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        draws = [self._draw(g, self._chunk) for g in self._gens]
        chunk = torch.stack(draws, dim=1).to(self._device)  # (chunk, E, ...)
        return chunk if self._transform is None else self._transform(chunk)

    def next(self) -> torch.Tensor:
        """The next slot's draw, stacked over episodes: (E, ...)."""
        if self._position == self._chunk:
            if self._pending is None:  # served past ``limit``: draw on demand
                self._buffer = self._draw_chunk(torch.get_num_threads())
            else:
                self._buffer = self._pending.result()
                self._pending = self._submit()
            self._position = 0
        value = self._buffer[self._position]
        self._position += 1
        return value
