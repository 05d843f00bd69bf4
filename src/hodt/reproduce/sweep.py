"""``hodt sweep``: independent reproductions as Ray tasks, aggregated over seeds.

Each seed is one ``reproduce`` in ``OUT/seed_<s>/`` (cached and resumable like any reproduction; a
seed whose ``results.json`` is there is read, not run again, so its test set is scored once),
run as a Ray task on a local Ray (started here) or an existing cluster (``address``; every node
needs hodt installed and OUT on a shared file system). The driver aggregates the returned
results: every table entry as mean ± the 95% Student-t half-width over seeds, and every claim's
relative change on the common episode likewise (``OUT/results.json``, ``OUT/sweep.md``). On the
sealed test set every seed's policies play
the same episodes, so the seeds are not independent there: each claim is judged on the per-episode
log-ratio over every seed and episode (geometric-mean change), with a two-stage bootstrap interval
that resamples seeds and, shared by the seeds, episodes (``hodt.report.claims.paired_change_seeds``;
each claim's ``over_seeds``).
A claim holds when its estimate satisfies it and is robust when the whole interval does.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from scipy import stats as scipy_stats

from hodt import config as configuration
from hodt.errors import UserError
from hodt.evaluate.ledger import default_ledger
from hodt.report.claims import (
    check_claims,
    claims_for,
    paired_change,
    paired_change_seeds,
    paired_interval,
    paired_interval_seeds,
)
from hodt.report.markdown import write_sweep_report
from hodt.reproduce.chains import last_line
from hodt.reproduce.pipeline import seeded
from hodt.scenarios import SCENARIOS, load_config

# a fine-tuned policy is worse than its start when a one-sided paired t-test on the test episodes'
# log delay ratios says so at this level; an episode runs away above this multiple of its teacher's
WORSE_ALPHA = 0.05
RUNAWAY_RATIO = 2.0


def interval(values: list[float | None]) -> dict:
    """Mean and 95% half-width (Student t, n - 1 degrees of freedom) of the non-missing values."""
    present = np.array([v for v in values if v is not None], dtype=np.float64)
    if present.size == 0:
        return {"mean": None, "half_width": None, "n": 0}
    if present.size == 1:
        return {"mean": float(present[0]), "half_width": math.inf, "n": 1}
    half = scipy_stats.t.ppf(0.975, present.size - 1) * present.std(ddof=1) / math.sqrt(present.size)
    return {"mean": float(present.mean()), "half_width": float(half), "n": int(present.size)}


def _same_test_episodes(results: list[dict]) -> None:
    """Every seed's test set must be the same episodes: the two-stage interval pairs them."""
    played = {(r["test"].get("seed"), r["test"].get("episodes"), r["test"].get("slots")) for r in results}
    if len(played) > 1:
        raise ValueError(f"the seeds' test sets differ (seed, episodes, slots): {sorted(played)}")


def _on_test(claim, results: list[dict]) -> dict:
    """A claim on the sealed test set over training seeds, every seed's policies scored on the same
    episodes: the log-ratio statistic over every seed and episode with its two-stage (seeds ×
    episodes) bootstrap interval; each seed's own paired change beside it."""
    if any("test" not in r for r in results):
        return {}
    per_seed = [{name: row["episodes"] for name, row in r["test"]["methods"].items()} for r in results]
    if not all(claim.applies(episodes) for episodes in per_seed):
        return {}
    _same_test_episodes(results)
    seeds = [paired_change(claim, episodes) for episodes in per_seed]
    per_seed_summary = [{key: one[key] for key in ("geometric", "ci95", "robust")} for one in seeds]
    changes = [one["geometric"] for one in seeds]
    return {"over_seeds": {**paired_change_seeds(claim, per_seed), "per_seed": per_seed_summary,
                           "seed_spread": float(max(changes) - min(changes))}}


def _worse_p(ours: np.ndarray, start: np.ndarray) -> float | None:
    """One-sided paired t-test that ``ours`` delays more than ``start``; None when every episode's
    ratio is the same (a run that kept its start)."""
    log_ratio = np.log(ours / start)
    if np.ptp(log_ratio) == 0.0:
        return None
    return float(scipy_stats.ttest_1samp(log_ratio, 0.0, alternative="greater").pvalue)


def against_start(scenario: str, results: list[dict]) -> dict:
    """Per chain scored on the test set, whether fine-tuning lost its start: each seed's paired
    change of the fine-tuned DT against its pretrained start, the one-sided p that it is worse, and
    its worst episode against the chain's teacher; over seeds, the two-stage change."""
    summary = {}
    for quality, teacher in SCENARIOS[scenario].datasets.items():
        names = (f"dt_finetuned_{quality}", f"dt_pretrained_{quality}", teacher)
        if not all(name in r.get("test", {}).get("methods", {}) for r in results for name in names):
            continue
        ours, start, taught = (
            np.array([r["test"]["methods"][name]["episodes"] for r in results], dtype=float) for name in names
        )
        seeds = []
        for s in range(len(results)):
            p = _worse_p(ours[s], start[s])
            worst = float((ours[s] / taught[s]).max())
            seeds.append({**{key: value for key, value in paired_interval(ours[s], start[s]).items()
                             if key in ("geometric", "ci95")},
                          "p_worse": p, "worse": p is not None and p < WORSE_ALPHA,
                          "worst_vs_teacher": worst, "runaway": worst > RUNAWAY_RATIO})
        over = paired_interval_seeds(ours, start)
        summary[quality] = {
            "teacher": teacher,
            "per_seed": seeds,
            "over_seeds": {key: over[key] for key in ("geometric", "ci95", "seeds", "episodes")},
            "never_worse": not any(one["worse"] for one in seeds) and over["geometric"] <= 0.0,
            "no_runaway": not any(one["runaway"] for one in seeds),
        }
    return summary


def _test_methods(results: list[dict]) -> dict:
    """Every method's pooled mean delay on the sealed test set, mean ± Student t over seeds."""
    if any("test" not in r for r in results):
        return {}
    return {name: {"mean_ms": interval([r["test"]["methods"][name]["mean_ms"] for r in results])}
            for name in results[0]["test"]["methods"]}


def aggregate(scenario: str, preset: str, seeds: list[int], results: list[dict]) -> dict:
    methods = {}
    for name in results[0]["methods"]:
        methods[name] = {
            key: interval([r["methods"][name][key] for r in results])
            for key in ("mean_ms", "p90_ms", "p99_ms", "delivered")
        }
    means = {name: {"mean_ms": stat["mean_ms"]["mean"]} for name, stat in methods.items()}
    on_means = check_claims(scenario, means)
    claims = []
    for index, claim in enumerate(claims_for(scenario, results[0]["methods"])):
        ours = interval([r["claims"][index]["ours"] for r in results])
        robust = False
        if ours["mean"] is not None and math.isfinite(ours["half_width"]):
            robust = all(claim.holds(ours["mean"] + sign * ours["half_width"]) for sign in (-1, 1))
        claims.append(
            {
                "text": claim.text,
                "ours": ours,
                "ours_on_means": on_means[index]["ours"],
                "paper": on_means[index]["paper"],
                "holds": claim.holds(ours["mean"]),
                "robust": robust,
                "primary": claim.primary,
                "bound": claim.bound,
                **_on_test(claim, results),
            }
        )
    json_safe = _finite(methods), [_finite(c) for c in claims]
    return {
        "scenario": scenario,
        "preset": preset,
        "seeds": len(seeds),
        "seed_list": seeds,
        "methods": json_safe[0],
        "claims": json_safe[1],
        "test_methods": _finite(_test_methods(results)),
        "test_episodes": results[0].get("test", {}).get("episodes"),
        "against_start": _finite(against_start(scenario, results)),
        "online_episodes": [r.get("online_episodes", {}) for r in results],
        "ledger": [r.get("test", {}).get("ledger") for r in results],
        # each seed's report ships the DTs it scored (``OUT/seed_<s>/policies/``)
        "policies": {f"seed_{s}/{name}": {**entry, "folder": f"seed_{s}/{entry['folder']}"}
                     for s, r in zip(seeds, results, strict=True)
                     for name, entry in r.get("policies", {}).items()},
    }


def _finite(node):
    """JSON has no infinity: a one-seed interval's half-width becomes null."""
    if isinstance(node, dict):
        return {k: _finite(v) for k, v in node.items()}
    if isinstance(node, float) and not math.isfinite(node):
        return None
    return node


def _task(scenario: str, preset: str, overrides: dict, seed: int, out: str, device: str,
          algorithm: str = "hodt", ledger: str | None = None, command: str | None = None,
          reuse: str | None = None) -> dict:
    import torch
    from rich.console import Console

    from hodt.reproduce.pipeline import reproduce

    # one core per task (Ray schedules one task per CPU) for the baselines and the scoring; the
    # training stages compute with pretrain.threads and finetune.threads
    torch.set_num_threads(1)
    config = load_config(preset, overrides, scenario, algorithm)
    log = progress_log(Path(out))
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a", encoding="utf-8") as handle:
        console = Console(file=handle, width=160, force_terminal=False)
        return reproduce(scenario, config, seed, Path(out), device, preset=preset, console=console,
                         algorithm=algorithm, ledger=Path(ledger) if ledger else None, command=command,
                         reuse=Path(reuse) if reuse else None)


def progress_log(seed_folder: Path) -> Path:
    """Where a sweep's seed writes its progress lines (the driver reports each seed's last)."""
    return seed_folder / "progress.log"


def _status(out: Path, unfinished: list[int]) -> str:
    def one(seed: int) -> str:
        log = progress_log(out / f"seed_{seed}")
        return last_line(log) if log.is_file() else "queued"

    return "; ".join(f"seed {s}: {one(s)}" for s in unfinished)


def finished_seed(folder: Path, scenario: str, preset: str, overrides: dict, seed: int,
                  algorithm: str) -> dict | None:
    """The results of a finished reproduction in ``folder`` (its ``results.json``), so that a sweep
    spanning sessions neither trains a seed again nor scores its test set twice; None when there
    is none. A folder holding another configuration's reproduction is refused in one line."""
    path = folder / "results.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    wanted = seeded(load_config(preset, overrides, scenario, algorithm), seed)
    same = (saved.get("scenario"), saved.get("algorithm")) == (scenario, algorithm)
    if not (same and configuration.computed_under(saved.get("config"), wanted)):
        raise UserError(f"{folder} holds a finished reproduction of another configuration than this "
                        "sweep's seed; choose another --out or remove the folder")
    return saved


def task_options(device: str) -> dict:
    """Ray resources of one seed's task: one CPU, and one GPU when it trains on CUDA."""
    return {"num_cpus": 1, "num_gpus": 1 if device.startswith("cuda") else 0}


def _client_missing(address: str | None) -> bool:
    """A ``ray://`` address needs Ray's client, which the minimal Ray lacks."""
    if not (address or "").startswith("ray://"):
        return False
    from ray._private.utils import get_ray_client_dependency_error

    return get_ray_client_dependency_error() is not None


def _start_ray(address: str | None) -> None:
    import ray

    if _client_missing(address):
        raise UserError(f"--address {address} needs Ray's client; install it with `uv sync --extra cluster`")
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        message = f"cannot start or reach Ray ({address or 'local'}): {error}".splitlines()[0]
        raise UserError(message) from None


def sweep(
    scenario: str,
    seeds: int,
    preset: str,
    overrides: dict,
    out: Path,
    device: str = "cpu",
    address: str | None = None,
    on_result=None,
    algorithm: str = "hodt",
    ledger: Path | None = None,
    command: str | None = None,
    on_progress=None,
    poll_seconds: float = 60.0,
    reuse: Path | None = None,
) -> dict:
    """``seeds`` reproductions as Ray tasks, each scoring the test set after a line in ``ledger``
    (default: the sweep folder's, ``hodt.evaluate.ledger.default_ledger``). Every ``poll_seconds``
    while seeds run, ``on_progress`` gets one line: each unfinished seed's last progress line.
    ``reuse`` (another sweep's OUT) lends each seed the finished stages of its ``seed_<s>``."""
    import ray

    if seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {seeds}")
    load_config(preset, overrides, scenario, algorithm)  # fail here, not inside a worker
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    seed_list = list(range(seeds))
    results = {s: saved for s in seed_list
               if (saved := finished_seed(out / f"seed_{s}", scenario, preset, overrides, s, algorithm))}
    started_here = len(results) < seeds and not ray.is_initialized()
    if started_here:
        _start_ray(address)
    try:
        task = ray.remote(**task_options(device))(_task)
        pending = {
            task.remote(scenario, preset, overrides, s, str(out / f"seed_{s}"), device, algorithm,
                        str(ledger or default_ledger(out)), command,
                        None if reuse is None else str(Path(reuse).resolve() / f"seed_{s}")): s
            for s in seed_list if s not in results
        }
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=poll_seconds)
            if not done:
                if on_progress is not None:
                    on_progress(_status(out, sorted(pending.values())))
                continue
            seed = pending.pop(done[0])
            results[seed] = ray.get(done[0])
            if on_result is not None:
                on_result(seed, len(results), seeds)
    finally:
        if started_here:
            ray.shutdown()
    summary = aggregate(scenario, preset, seed_list, [results[s] for s in seed_list])
    write_sweep_report(summary, out)
    return summary
