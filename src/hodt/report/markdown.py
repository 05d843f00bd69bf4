"""report.md and results.json of a reproduction, and the multi-seed sweep report."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from hodt import config as configuration
from hodt.figures import changes_over_seeds, delay_distribution
from hodt.files import write_json, write_text
from hodt.report.claims import percent
from hodt.scenarios import SCENARIOS, label


def _ms(value) -> str:
    return "n/a" if value is None else f"{value:.1f}"


INFORMATION_NOTE = (
    "Information: what a method decides on — *genie*, the current slot's global state; *delayed*, "
    "the previous slot's global state; *local*, its own and its neighbors' measurements. Mean, p90 "
    "and p99 count every packet, an undelivered one at its age when the episode ends (a lower "
    "bound on its delay); the delivered-only mean is the paper's statistic, for comparison with "
    "its tables.")


def _table(results: dict) -> list[str]:
    """Every method on the common episode, beside the paper's numbers where it has a table."""
    paper = SCENARIOS[results["scenario"]].paper_table
    header = ("| method | information | mean (ms) | p90 (ms) | p99 (ms) | delivered-only mean | undelivered |"
              + (" paper mean | paper p90 | paper p99 |" if paper else ""))
    lines = [header, "|---|---|---:|---:|---:|---:|---:|" + ("---:|---:|---:|" if paper else "")]
    for name, stats in results["methods"].items():
        row = paper.get(name)
        theirs = ([f"{v:.1f}" for v in row] if row else ["—"] * 3) if paper else []
        lines.append(
            f"| {label(name)} | {stats.get('information', '—')} | {_ms(stats['mean_ms'])} | "
            f"{_ms(stats['p90_ms'])} | {_ms(stats['p99_ms'])} | {_ms(stats.get('delivered_mean_ms'))} | "
            f"{stats.get('undelivered', '—')} |" + "".join(f" {cell} |" for cell in theirs)
        )
    return lines + ["", INFORMATION_NOTE]


def _kept(policies: dict) -> list[str]:
    lines = []
    for quality, kept in policies.items():
        if kept["model"] == "selected":
            lines.append(
                f"- Fine-tuned {quality}: the policy with the best validation score, after "
                f"{kept['policy_iteration']} of {kept['iterations']} iterations (0: the pretrained policy); "
                f"the last policy scores {_ms(kept['last_mean_ms'])} ms on the evaluation episode."
            )
        else:
            lines.append(f"- Fine-tuned {quality}: the last policy, after {kept['iterations']} iterations.")
    return lines + [""] if lines else []


def _yes(holds) -> str:
    return "yes" if holds else "no"


def _primary(claim: dict) -> str:
    """The claim-table cell that marks the paper's headline claims."""
    return "**primary**" if claim.get("primary") else "secondary"


def _claims(results: dict) -> list[str]:
    """The scenario's claims on the common episode (and on the held-out episodes, where scored)."""
    claims = results["claims"]
    if not claims:
        return ["The scenario declares no claims (`Scenario.claims`): the tables are the comparison."]
    lines = ["Relative changes of mean delay, ours beside the paper's"
             + (" (ours on the common episode, then pooled over the held-out episodes below)."
                if results.get("held_out") else "."), ""]
    if "held_out" in claims[0]:
        lines += ["| claim | primary | ours | holds | ours, held-out episodes | holds there | paper |",
                  "|---|:---:|---:|:---:|---:|:---:|---:|"]
        for claim in claims:
            lines.append(
                f"| {claim['text']} | {_primary(claim)} | {percent(claim['ours'])} | "
                f"{_yes(claim['holds'])} | {percent(claim['held_out'])} | {_yes(claim['held_out_holds'])} | "
                f"{percent(claim['paper'])} |"
            )
        return lines
    lines += ["| claim | primary | ours | paper | holds |", "|---|:---:|---:|---:|:---:|"]
    for claim in claims:
        lines.append(
            f"| {claim['text']} | {_primary(claim)} | {percent(claim['ours'])} | {percent(claim['paper'])} | "
            f"{_yes(claim['holds'])} |"
        )
    return lines


def _ci95(ci) -> str:
    return "—" if ci is None else f"{percent(ci[0])} to {percent(ci[1])}"


def _test_claims(results: dict) -> list[str]:
    """The claims on the sealed test set, judged episode by episode with a bootstrap interval."""
    test = results.get("test")
    if not test:
        return []
    played = (f"{test['episodes']} episodes of their own seed purpose (`test`, seed {test['seed']}, "
              f"{test['slots']} slots each), played by every method once every policy was final; no "
              "default and no model was chosen on them.")
    if not results["claims"]:
        return ["## The sealed test set", "", played, ""]
    lines = [
        "## Claims on the sealed test set",
        "",
        played + " Each claim is judged episode by episode on the log-ratio of "
        "its two sides' mean delays on the same episode: the geometric-mean change exp(mean log-ratio) "
        "− 1, with a 95% bootstrap interval over episodes; the mean of the ratios − 1 and their "
        "median − 1 beside it. It holds on the geometric change and is robust when the whole "
        "interval agrees. Primary claims are the paper's headline ones. Episodes played "
        "online by each fine-tuning run (exploration and validation): "
        + ", ".join(f"{q} {n}" for q, n in results.get("online_episodes", {}).items()) + ".",
        "",
        "| claim | primary | geometric change | 95% interval | mean of ratios | median ratio | holds "
        "| robust | common episode |",
        "|---|:---:|---:|---:|---:|---:|:---:|:---:|---:|",
    ]
    for claim in results["claims"]:
        t = claim["test"]
        lines.append(f"| {claim['text']} | {_primary(t)} | {percent(t['geometric'])} | {_ci95(t['ci95'])} | "
                     f"{percent(t['mean_ratio'])} | {percent(t['median'])} | {_yes(t['holds'])} | "
                     f"{_yes(t['robust'])} | {percent(claim['ours'])} |")
    return lines + [""]


def _held_out(held_out: dict | None) -> list[str]:
    if not held_out:
        return []
    n = held_out["episodes"]
    lines = [
        "## Held-out episodes",
        "",
        f"Every method again, on {n} further episodes (evaluation seed {held_out['seed']}, "
        f"{held_out['slots']} slots each; none of them the common episode). Mean, p90 and p99 pool "
        "every packet of the episodes (an undelivered one at its age when its episode ends). The "
        "last two columns compare each episode's mean "
        "delay with the reference's on the same episode: a fine-tuned DT with its pretrained start, "
        "a pretrained DT with the baseline that generated its dataset. \"Transmits\" is the share "
        "of the agent-slots with packets queued on which the method did not stay silent.",
        "",
        "| method | information | mean (ms) | p90 (ms) | p99 (ms) | delivered-only mean | undelivered "
        "| transmits | reference | median change per episode | episodes lower |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    for name, row in held_out["methods"].items():
        reference = row.get("reference")
        if reference is None:
            versus = ["—", "—", "—"]
        else:
            versus = [label(reference), percent(row["median_change"]),
                      f"{row['episodes_better']}/{row['episodes_compared']}"]
        transmits = row.get("transmit_fraction")
        lines.append(
            f"| {label(name)} | {row.get('information', '—')} | {_ms(row['mean_ms'])} | "
            f"{_ms(row['p90_ms'])} | {_ms(row['p99_ms'])} | {_ms(row.get('delivered_mean_ms'))} | "
            f"{row.get('undelivered', '—')} | "
            f"{'—' if transmits is None else f'{100 * transmits:.0f}%'} | " + " | ".join(versus) + " |"
        )
    return lines + [""]


def _test_methods(results: dict) -> list[str]:
    """Every method on the sealed test set, the ledger line that registered the scoring, and the
    policies the report ships."""
    test = results.get("test")
    if not test:
        return []
    lines = ["| method | information | mean (ms) | p90 (ms) | p99 (ms) | delivered-only mean | undelivered |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for name, row in test["methods"].items():
        lines.append(f"| {label(name)} | {row.get('information', '—')} | {_ms(row['mean_ms'])} | "
                     f"{_ms(row['p90_ms'])} | {_ms(row['p99_ms'])} | {_ms(row.get('delivered_mean_ms'))} | "
                     f"{row.get('undelivered', '—')} |")
    line = test.get("ledger")
    if line:
        lines += ["", f"Registered before it ran: the test ledger's line of {line['date']} "
                  f"(key `{line['key']}`, commit `{line.get('commit') or 'unknown'}`)."]
    policies = results.get("policies")
    if policies:
        lines += ["", "The scored policies ship with this report: "
                  + ", ".join(f"`{entry['folder']}/`" for entry in policies.values())
                  + ". `hodt rescore <this folder>` plays them and every baseline again on the current "
                  "protocol's episodes without training and compares each number with this report's."]
    return lines + [""]


def _imitation(imitation: dict | None) -> list[str]:
    if not imitation or not any(imitation.values()):
        return []
    lines = [
        "## Offline imitation",
        "",
        "Each pretrained DT's greedy actions against its teacher's on the states of the dataset's "
        "first `pretrain.metric_episodes` episodes (the teacher's own play, or with "
        "`reproduce.dataset_action_noise` the perturbed play, against the teacher's labels), after "
        "the last epoch. Agent-slots with "
        "an empty queue are silent whatever the policy chooses, so every share below counts the "
        "queued ones only; the three error shares add up to 100% minus the accuracy.",
        "",
        "| pretrained DT | teacher | queued slots | accuracy | silent, teacher transmits "
        "| transmits, teacher silent | other action | its mean distance (actions) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for quality, m in imitation.items():
        if not m:
            continue
        shares = [m[key] for key in ("queued_accuracy", "silent_when_teacher_transmits",
                                     "transmit_when_teacher_silent", "level_errors")]
        distance = m["level_error_distance"]
        cells = ["—" if v is None else f"{100 * v:.1f}%" for v in shares]
        cells.append("—" if distance is None else f"{distance:.2f}")
        teacher = label(m["teacher"])
        lines.append(f"| {quality} | {teacher} | {m['queued_slots']} | " + " | ".join(cells) + " |")
    return lines + [""]


def _command(results: dict, config, stages: dict) -> list[str]:
    """The command that regenerates the report, and the thread count its training ran with."""
    from hodt.config import PRESETS
    from hodt.scenarios import load_config

    scenario, algorithm = results["scenario"], results.get("algorithm", "hodt")
    ran = ", ".join(f"{_threads(stages[f'finetune-{q}'].folder)} in the {q} chain" for q in results["chains"])
    if results["preset"] not in PRESETS:  # a config built in Python: no command line rebuilds it
        return [f"Produced from Python with a config labelled `{results['preset']}` (every stage's "
                f"resolved config is in its config.json); training ran with {ran}.", ""]
    plain = load_config(results["preset"], {}, scenario, algorithm)
    sets = [f"--set {path}={value}" for path, value in _changed(configuration.to_dict(plain),
                                                                configuration.to_dict(config))]
    command = " ".join([f"hodt reproduce {scenario}", f"--preset {results['preset']}",
                        f"--train-seed {results['seed']}",
                        *([f"--algorithm {algorithm}"] if algorithm != "hodt" else []), *sets])
    return [f"Produced by `{command}`; training ran with {ran}.", ""]


def _changed(plain: dict, actual: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for key, value in actual.items():
        if isinstance(value, dict):
            out += _changed(plain.get(key, {}), value, f"{prefix}{key}.")
        elif plain.get(key) != value and f"{prefix}{key}" not in ("pretrain.seed", "finetune.seed"):
            out.append((f"{prefix}{key}", value))  # the training seeds are --train-seed's
    return out


def _threads(run_dir: Path) -> str:
    """How a training run computed: its torch thread count and, where recorded, its CPU kernels."""
    saved = json.loads((Path(run_dir) / "config.json").read_text())
    threads = f"{saved.get('torch_threads', 'an unrecorded number of')} torch thread(s)"
    kernels = saved.get("cpu_capability")
    return threads if kernels is None else f"{threads} on {kernels} CPU kernels"


def _preset_note(results: dict) -> list[str]:
    """What a reduced-scale report is, said at its top, so that its failing claims are read as such."""
    if results["preset"] != "quick":
        return [f"Fine-tuning algorithm: `{results.get('algorithm', 'hodt')}`.", ""]
    scenario = results["scenario"]
    episodes = SCENARIOS[scenario].layer("quick")["reproduce.dataset_episodes"]
    return [
        "> **This is the `quick` preset: a check that the whole pipeline runs, not a reproduction.** "
        "It shortens episodes to 200 slots, shrinks the transformer (width 64, 2 blocks), pretrains "
        f"4 × 40 steps on {episodes} episodes and fine-tunes 20 iterations. At that scale "
        "the pretrained DTs stay well above their teachers, they need not beat full power, and the "
        "fine-tuned medium policy need not pass its teacher; with 20 iterations even fine-tuning's "
        "claims on its own starts can go either way. The paper-preset report is "
        f"`docs/results/reproduce-{scenario}-paper/report.md` in the repository "
        f"(`hodt reproduce {scenario} --preset paper`).",
        "",
    ]


def write_report(results: dict, config, stages: dict, delays: dict[str, np.ndarray], out: Path) -> None:
    scenario = SCENARIOS[results["scenario"]]
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    kind = "ccdf" if scenario.complementary_delay_plot else "cdf"
    named = {label(name): delays[name] for name in results["methods"] if name in delays}
    delay_distribution(
        named,
        figures / f"delay_{kind}.png",
        complementary=scenario.complementary_delay_plot,
        title=f"{scenario.name}: packet delay {kind.upper()}, common evaluation episode",
    )
    curves = []
    for quality in results["chains"]:
        for step, phase in (("pretrain", "offline"), ("finetune", "online")):
            source = stages[f"{step}-{quality}"].folder / "learning_curve.png"
            target = figures / f"{phase}_{quality}.png"
            shutil.copyfile(source, target)
            curves.append((phase, quality, target.name))
    wall = results["wall_seconds"]
    lines = [
        f"# hodt reproduction: {scenario.name}",
        "",
        f"Preset `{results['preset']}`, training seed {results['seed']}, evaluation seed "
        f"{config.evaluation.seed} ({config.evaluation.episodes} episode(s) of "
        f"{getattr(config, scenario.section).traffic.slots} slots). Every method is scored on the same "
        "held-out evaluation episode"
        + (f"; the paper's numbers (its {scenario.paper_table_name}) come from its own preset and episode."
           if scenario.paper_table else "; the paper has no table of this scenario."),
        "",
        *_command(results, config, stages),
        *_preset_note(results),
        "## Packet delay",
        "",
        *_table(results),
        "",
        *_kept(results.get("finetuned_policies", {})),
        f"![delay {kind}](figures/delay_{kind}.png)",
        "",
        "## Claims",
        "",
        *_claims(results),
        "",
        *_test_claims(results),
        *_test_methods(results),
        *_held_out(results.get("held_out")),
        *_imitation(results.get("imitation")),
        "## Learning curves",
        "",
        "Offline pretraining (per epoch) and online fine-tuning (per iteration); return on the left axis, "
        "mean delay on the inverted right axis, the dataset's average return dashed.",
        "",
        *[f"![{phase} {quality}](figures/{name})" for phase, quality, name in curves],
        "",
        "## Wall time",
        "",
        "A resumed training stage is timed by its run's own clock, summed over every invocation up to "
        "the checkpoint it resumed from.",
        "",
        "| stage | seconds | |",
        "|---|---:|---|",
        *[f"| {stage} | {seconds:.0f} | {_stage_note(stage, results)} |" for stage, seconds in wall.items()],
        "",
    ]
    write_text("\n".join(lines), out / "report.md")
    write_json(results, out / "results.json")


def _stage_note(stage: str, results: dict) -> str:
    notes = [note for note, names in (("cached", results["cached_stages"]),
                                      ("resumed", results.get("resumed_stages", []))) if stage in names]
    return ", ".join(notes)


def write_sweep_report(summary: dict, out: Path) -> None:
    scenario = summary["scenario"]
    paper = SCENARIOS[scenario].paper_table
    lines = [
        f"# hodt sweep: {scenario}",
        "",
        f"{summary['seeds']} independent reproductions (training seeds {summary['seed_list']}), preset "
        f"`{summary['preset']}`; mean ± 95% confidence interval (Student t) over seeds, but for the "
        "claims on the sealed test set (a two-stage bootstrap, below).",
        *_sweep_budget(summary),
        "",
        "## The common evaluation episode (the paper's table)",
        "",
        "| method | mean (ms) | p90 (ms) | p99 (ms) | paper mean |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, stats in summary["methods"].items():
        cells = [_interval(stats[key]) for key in ("mean_ms", "p90_ms", "p99_ms")]
        theirs = f"{paper[name][0]:.1f}" if name in paper else "—"
        lines.append(f"| {label(name)} | {' | '.join(cells)} | {theirs} |")
    lines += _sweep_test_methods(summary)
    lines += [
        "",
        "## Claims on the common episode (judged on the mean; 'robust' when the whole interval agrees)",
        "",
        "| claim | primary | ours | paper | holds | robust |",
        "|---|:---:|---:|---:|:---:|:---:|",
    ]
    for claim in summary["claims"]:
        ours = claim["ours"]
        text = (
            "n/a"
            if ours["mean"] is None
            else (f"{100 * ours['mean']:+.1f}% ± {100 * ours['half_width']:.1f}%")
        )
        lines.append(
            f"| {claim['text']} | {_primary(claim)} | {text} | {percent(claim['paper'])} | "
            f"{'yes' if claim['holds'] else 'no'} | {'yes' if claim['robust'] else 'no'} |"
        )
    lines += _sweep_test_claims(summary)
    lines += _sweep_against_start(summary)
    lines += _sweep_figure(summary, out)
    lines += _sweep_provenance(summary)
    write_text("\n".join(lines) + "\n", out / "sweep.md")
    write_json(summary, out / "results.json")


def _sweep_test_claims(summary: dict) -> list[str]:
    """Each claim on the sealed test set: every seed's geometric change, then the log-ratio statistic
    over every seed and episode with its two-stage bootstrap interval."""
    claims = [c for c in summary["claims"] if "over_seeds" in c]
    if not claims:
        return []
    seeds = summary["seed_list"]
    lines = ["", "## Claims on the sealed test set (every seed on the same episodes)", "",
             "Per seed: the geometric-mean change over the test episodes (exp of the mean per-episode "
             "log-ratio of mean delays, minus 1) and its 95% bootstrap interval over episodes. Over "
             "seeds: the geometric change over every seed and episode, its 95% interval from a "
             "two-stage bootstrap (seeds resampled, and episodes resampled once per draw for every "
             "seed, since all seeds play the same episodes), the mean of the ratios − 1 and their "
             "median − 1; the spread is the largest seed's change minus the smallest's. A claim holds "
             "on the geometric change and is robust when that whole interval agrees with it. Primary "
             "claims are the paper's headline ones.", "",
             f"| claim | primary | {' | '.join(f'seed {s}' for s in seeds)} | geometric change | "
             "95% interval | mean of ratios | median ratio | spread | holds | robust |",
             f"|---|:---:|{'---:|' * len(seeds)}---:|---:|---:|---:|---:|:---:|:---:|"]
    for claim in claims:
        t = claim["over_seeds"]
        per_seed = [_seed_change(one) for one in t.get("per_seed", [{}] * len(seeds))]
        lines.append(f"| {claim['text']} | {_primary(t)} | {' | '.join(per_seed)} | "
                     f"{percent(t['geometric'])} | {_ci95(t['ci95'])} | {percent(t['mean_ratio'])} | "
                     f"{percent(t['median'])} | {_points(t.get('seed_spread'))} | {_yes(t['holds'])} | "
                     f"{_yes(t['robust'])} |")
    return lines


def _sweep_figure(summary: dict, out: Path) -> list[str]:
    """Every comparison judged on the test set over seeds, as one figure."""
    def row(label_text, over, bound):
        seeds = [(one["geometric"], one["ci95"] or [one["geometric"]] * 2) for one in over["per_seed"]]
        return {"label": label_text, "per_seed": seeds, "over": (over["geometric"], over["ci95"]),
                "bound": bound}

    # each chain's fine-tuned DT against its start is a claim of its own there
    rows = [row(claim["text"], claim["over_seeds"], claim.get("bound"))
            for claim in summary["claims"] if "over_seeds" in claim]
    if not rows:
        return []
    name = "changes_over_seeds.png"
    (out / "figures").mkdir(parents=True, exist_ok=True)
    changes_over_seeds(rows, out / "figures" / name,
                       title=f"{summary['scenario']}: {summary['seeds']} seeds on the sealed test set")
    return ["", f"![every change on the test set, seed by seed and over seeds](figures/{name})"]


def _points(spread: float | None) -> str:
    return "n/a" if spread is None else f"{100 * spread:.1f} pts"


def _sweep_against_start(summary: dict) -> list[str]:
    """Each chain's fine-tuned DT against its own pretrained start on the sealed test set."""
    chains = summary.get("against_start") or {}
    if not chains:
        return []
    lines = ["", "## Fine-tuning against its start (sealed test set)", "",
             "Per seed: the fine-tuned DT's geometric-mean change against the pretrained DT it started "
             "from, with its 95% interval over episodes; p: a one-sided paired t-test on the episodes' "
             "log delay ratios that it delays more (worse when p < 0.05; none when the run kept its "
             "start, every ratio 1); its worst episode as a multiple of the chain's teacher on that "
             "episode (a runaway above 2×). Over seeds: the two-stage change.", "",
             "| chain | seed | change vs start | 95% interval | p (worse) | worst episode vs teacher |",
             "|---|---:|---:|---:|---:|---:|"]
    for quality, chain in chains.items():
        for seed, one in zip(summary["seed_list"], chain["per_seed"], strict=True):
            p = "none" if one["p_worse"] is None else f"{one['p_worse']:.3f}"
            lines.append(f"| {quality} | {seed} | {percent(one['geometric'])} | {_ci95(one['ci95'])} | {p} | "
                         f"{one['worst_vs_teacher']:.2f}× {label(chain['teacher'])} |")
    for quality, chain in chains.items():
        over = chain["over_seeds"]
        lines += ["", f"{quality.capitalize()} over seeds: {percent(over['geometric'])} "
                      f"{_ci95(over['ci95'])} against its start; never worse than its start: "
                      f"{_yes(chain['never_worse'])}; no runaway episode: {_yes(chain['no_runaway'])}."]
    return lines


def _sweep_provenance(summary: dict) -> list[str]:
    """Where each seed's test scoring is registered and where its scored policies are."""
    lines = []
    registered = [(s, line) for s, line in zip(summary["seed_list"], summary.get("ledger", []), strict=False)
                  if line]
    if registered:
        entries = "; ".join(f"seed {s}, {line['date']} (key `{line['key']}`)" for s, line in registered)
        lines += ["", f"Each seed's test scoring was registered in the test ledger before it ran: {entries}."]
    if summary.get("policies"):
        lines += ["", "Each seed's report (`seed_<s>/report.md`, `results.json`) ships the DTs it scored in "
                  "`seed_<s>/policies/`; `hodt rescore seed_<s>` scores one again without training."]
    return lines


def _seed_change(one: dict) -> str:
    if one.get("geometric") is None:
        return "n/a"
    ci = one.get("ci95")
    return f"{100 * one['geometric']:+.1f}%" + (f" ({100 * ci[0]:+.1f}, {100 * ci[1]:+.1f})" if ci else "")


def _sweep_budget(summary: dict) -> list[str]:
    """The online episodes each fine-tuning run played (training and selection together)."""
    budgets = summary.get("online_episodes") or []
    counts = sorted({f"{chain} {count}" for seed in budgets for chain, count in seed.items()})
    if not counts:
        return []
    return ["", f"Online episodes per fine-tuning run (every episode that fed training or selection), "
                f"by chain: {', '.join(counts)}."]


def _sweep_test_methods(summary: dict) -> list[str]:
    methods = summary.get("test_methods") or {}
    if not methods:
        return []
    lines = ["", f"## The sealed test set ({summary.get('test_episodes')} episodes, scored once at the end)",
             "", "| method | mean (ms) |", "|---|---:|"]
    lines += [f"| {label(name)} | {_interval(stats['mean_ms'])} |"
              for name, stats in methods.items()]
    return lines


def _interval(stat: dict) -> str:
    if stat["mean"] is None:
        return "n/a"
    return f"{stat['mean']:.1f} ± {stat['half_width']:.1f}"
