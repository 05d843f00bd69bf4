"""The test ledger: one JSON line per scoring of sealed test episodes, written before the scoring.

Only ``hodt reproduce``, ``sweep``, ``study`` and ``rescore`` score sealed test episodes, and each
enters them through ``scoring_test``, which appends the line (date, commit, command, the key of
what is scored, scenario, seed, episodes, methods) and only then opens the episodes
(``hodt.envs.seeding.sealed_test_scoring``). What a scoring will compare is therefore on record
before its numbers exist, and every committed test number traces to a line (docs/model.md,
"The test ledger").
"""

from __future__ import annotations

import datetime
import fcntl
import functools
import json
import os
import shlex
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hodt.envs.seeding import sealed_test_scoring

LEDGER_NAME = "test-ledger.jsonl"
REPOSITORY_LEDGER = Path("docs") / "results" / LEDGER_NAME


def default_ledger(out: Path) -> Path:
    """The ledger a scoring into ``out`` appends to: the repository's (``docs/results/``, relative
    to the working directory) for an ``out`` inside that folder, else ``OUT/test-ledger.jsonl``;
    absolute, so that worker processes append to the same file."""
    out, results = Path(out).resolve(), REPOSITORY_LEDGER.parent.resolve()
    if out.is_relative_to(results):
        return results / LEDGER_NAME
    return out / LEDGER_NAME


def current_command() -> str:
    return shlex.join(["hodt", *sys.argv[1:]])


@functools.cache
def source_commit() -> str | None:
    """The git commit of the hodt source that runs, ``+dirty`` when it has uncommitted changes;
    None outside a git checkout. Read once per process (the commands that score the test set read
    it as they start): a commit made while a long run works is not the code that ran."""
    source = Path(__file__).resolve().parent
    try:
        run = {"cwd": source, "capture_output": True, "text": True, "timeout": 10, "check": True}
        commit = subprocess.run(["git", "rev-parse", "HEAD"], **run).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."],
                               **run).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}+dirty" if dirty else commit


def append(ledger: Path, entry: dict) -> dict:
    """Append ``entry`` (with its date and commit) as one line; safe across processes."""
    line = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "commit": source_commit(), **entry}
    ledger = Path(ledger)
    ledger.parent.mkdir(parents=True, exist_ok=True)
    with open(ledger, "a", encoding="utf-8") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        handle.write(json.dumps(line, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())
    return line


def read(ledger: Path) -> list[dict]:
    path = Path(ledger)
    if not path.is_file():
        return []
    return [json.loads(text) for text in path.read_text().splitlines() if text.strip()]


@contextmanager
def scoring_test(ledger: Path, *, scenario: str, key: str, seed: int, episodes: int, methods: list[str],
                 what: str, command: str | None = None) -> Iterator[dict]:
    """Record the scoring in ``ledger``, then open the sealed test episodes to the code inside;
    yields the ledger line."""
    line = append(ledger, {"command": command or current_command(), "key": key, "scenario": scenario,
                           "purpose": "test", "seed": seed, "episodes": episodes, "methods": list(methods),
                           "what": what})
    with sealed_test_scoring():
        yield line
