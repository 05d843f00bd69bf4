"""A fine-tuning run's folder, beyond what every run has (``hodt.train.run``):

- config.json: the resolved config, the run's source (``Source.identity``) and scenario; a resume
  may extend the run (more ``finetune.iterations``), never shorten it;
- checkpoint.pt: networks, target networks, optimizers, return target, RNG, selection; every
  ``checkpoint_every`` iterations and at the end;
- replay/: the online episodes of the buffer, one file per iteration, from which a resume rebuilds
  the buffer its checkpoint had;
- model.pt: the kept actor, loadable by ``hodt evaluate``; rewritten at every checkpoint with the
  policy kept so far, so that an unfinished run has one;
- last/model.pt: the last actor, when validation kept an earlier one;
- snapshots/iteration_NNNN/model.pt: with ``snapshots``, the actor after each checkpoint's
  iteration, loadable by ``hodt evaluate --run``: a selection rule can be replayed on them
  without retraining;
- metrics.jsonl, learning_curve.png, summary.json.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

from rich.console import Console

from hodt import checkpoint
from hodt import config as configuration
from hodt.errors import UserError
from hodt.models.decision_transformer import DecisionTransformer
from hodt.models.io import save_policy
from hodt.train.run import computation, open_run, plot_learning_curve, write_summary
from hodt.train.source import Source


def open_finetune_run(
    run_dir: Path, source: Source, resume: bool, console: Console, allow_thread_change: bool
) -> dict | None:
    """The checkpoint a resume continues from (None for a new run), after ``open_run``'s refusals
    and that of a resume that would shorten the run."""
    identity = {
        "config": configuration.to_dict(source.config),
        "source": source.identity,
        "scenario": source.scenario_name,
        **computation(),
    }

    def refuse_shortening(state: dict) -> None:
        done, wanted = state["iteration"], source.config.finetune.iterations
        if wanted < done:
            raise UserError(
                f"--resume: {run_dir} has run {done} iterations; finetune.iterations = "
                f"{wanted} cannot shorten it"
            )

    return open_run(
        run_dir,
        identity,
        resume,
        console,
        resumable=_resumable,
        differs="config or source",
        counter="iteration",
        allow_thread_change=allow_thread_change,
        refuse_checkpoint=refuse_shortening,
        rewrite_identity=True,  # so that an extended run records its new iterations
    )


def _resumable(identity: dict) -> dict:
    """What a resumed run must share with the run it continues. The reproduction's dataset list is
    not an input of fine-tuning, and a run may be extended: resumed with more iterations, it
    continues exactly as a run started with that many. The thread count has its own check
    (``checkpoint.refuse_thread_change``); the pretrained run's is part of its weights."""
    kept = json.loads(json.dumps(identity))
    kept.pop("torch_threads", None)
    kept.pop("cpu_capability", None)
    kept["config"].pop("reproduce", None)
    kept["config"]["finetune"].pop("iterations", None)
    kept["config"]["finetune"].pop("threads", None)
    kept["config"].get("pretrain", {}).pop("threads", None)
    return kept


class FinetuneFolder:
    """The files of one fine-tuning run (the module's list), written for ``source``."""

    def __init__(self, path: Path, source: Source):
        self.path, self.source, self.f = path, source, source.config.finetune

    def save_policy(self, name: str, model: DecisionTransformer, target_return: float) -> None:
        """The actor ``model`` at ``name`` in the folder, for ``hodt evaluate``."""
        source = self.source
        save_policy(
            model,
            self.path / name,
            target_return,
            source.scenario_name,
            source.identity["dataset_policy"],
            source.config,
            stage=source.stage,
            dataset_average_return=source.dataset_return,
        )

    def save_episode(self, index: int, arrays: dict) -> None:
        checkpoint.save(arrays, self.path / "replay" / f"episode_{index:04d}.pt")

    def buffered_episodes(self, iteration: int) -> Iterator[dict]:
        """The arrays of the online episodes the buffer held after ``iteration``, oldest first."""
        keep = self.f.replay_episodes
        stored = [0] if self.source.first_episode is not None else []
        stored += list(range(max(1, iteration + 1 - keep), iteration + 1))
        for index in stored[-keep:]:
            yield checkpoint.load(self.path / "replay" / f"episode_{index:04d}.pt")

    def save_checkpoint(
        self,
        iteration: int,
        state: dict,
        kept: tuple[DecisionTransformer, float],
        actor: tuple[DecisionTransformer, float],
    ) -> None:
        """checkpoint.pt (``state``), model.pt (the ``kept`` policy and its target return), the
        ``actor``'s snapshot with ``snapshots``, and the replay files no checkpoint needs any more."""
        checkpoint.save(state, self.path / "checkpoint.pt")
        self.save_policy("model.pt", *kept)
        if self.f.snapshots:
            self.save_policy(f"snapshots/iteration_{iteration:04d}/model.pt", *actor)
        # a resume restarts from the last checkpoint and reloads the buffer it had, so an online
        # episode is deleted only once that checkpoint no longer needs it
        for stale in (self.path / "replay").glob("episode_*.pt"):
            if 1 <= int(stale.stem.removeprefix("episode_")) <= iteration - self.f.replay_episodes:
                stale.unlink()

    def plot_learning_curve(self, metrics: list[dict], last: dict, selected_iteration: int | None) -> None:
        # row i was played by the policy after i - 1 iterations; the final policy gets its own point
        curve = [{**row, "iteration": row["policy_iteration"]} for row in metrics]
        curve.append(
            {
                "iteration": self.f.iterations,
                "exploratory_return": float("nan"),
                "eval_return": last["return"],
                "eval_mean_delay_ms": last["mean_ms"],
            }
        )
        source = self.source
        plot_learning_curve(
            self.path,
            curve,
            source.dataset_return,
            f"online {source.stage} on {source.scenario_name} / {source.identity['dataset_policy']}",
            "iteration",
            exploratory_key="exploratory_return",
            selected=selected_iteration,
        )

    def write_summary(
        self, final: dict, last: dict, selected: dict | None, target_return: float, started: float
    ) -> dict:
        """summary.json: the scores of the kept policy (``final``), of the ``last`` one, the
        validation's choice (``selected``) and every episode played in the network."""
        f, source = self.f, self.source
        episodes = configuration.online_episodes(f, from_scratch=source.first_episode is not None)
        summary = {
            "scenario": source.scenario_name,
            "stage": source.stage,
            "dataset_policy": source.identity["dataset_policy"],
            "iterations": f.iterations,
            "final": final,
            "last": last,
            "selected": selected,
            "model": "selected" if f.select_on_validation else "last",
            "target_return": target_return,
            "initial_target_return": source.initial_target,
            "dataset_average_return": source.dataset_return,
            "interaction_episodes": episodes["total"],
            "online_episodes": episodes,
            "wall_seconds": time.perf_counter() - started,
        }
        write_summary(self.path, summary)
        return summary
