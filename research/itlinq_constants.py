"""ITLinQ's constants (M, eta) on the development episodes: mean delay and the share of queued
links it lets transmit, over a grid, beside full power (docs/model.md, "ITLinQ's constants"). The
grid's best is its lowest mean delay (``mean_ms``: every packet, an undelivered one at its age).

``--form`` picks the form: ``itlinq`` (each test against its victim's SNR), ``itlinq_own_snr``
(both tests against the candidate's own SNR, the original paper's) or ``delayed_itlinq`` (the
``itlinq`` rule on the previous slot's gains). Each form has its own config fields
``baselines.<form>_m_db`` and ``baselines.<form>_eta``."""

from __future__ import annotations

import argparse
import json
import sys
import time

from hodt.errors import run_script
from hodt.evaluate.scoring import score_baseline
from hodt.scenarios import SCENARIOS, load_config

FORMS = ("itlinq", "itlinq_own_snr", "delayed_itlinq")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--form", choices=FORMS, default="itlinq")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seed", type=int, default=100, help="development seed (evaluation purpose)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--m-db", type=float, nargs="+", default=[-5, -2.5, 0, 2.5, 5, 7.5, 10])
    parser.add_argument("--eta", type=float, nargs="+", default=[0.25, 0.5, 0.75, 1.0])
    parser.add_argument("--no-full-power", action="store_true", help="skip the full-power reference row")
    args = parser.parse_args()
    scenario = SCENARIOS["power"]
    rows = []

    def score(name, m_db=None, eta=None):
        overrides = {} if m_db is None else {f"baselines.{name}_m_db": m_db, f"baselines.{name}_eta": eta}
        config = load_config(args.preset, overrides, "power")
        started = time.perf_counter()
        s = score_baseline(config, scenario, name, args.seed, args.episodes, "cpu")
        row = {"method": name, "m_db": m_db, "eta": eta,
               "mean_ms": s["mean_ms"], "delivered_mean_ms": s.get("delivered_mean_ms"),
               "p99_ms": s["p99_ms"], "undelivered": s["undelivered"],
               "transmit_fraction": s["transmit_fraction"], "seconds": time.perf_counter() - started}
        rows.append(row)
        print(json.dumps(row), flush=True)

    if not args.no_full_power:
        score("full_power")
    for eta in args.eta:
        for m_db in args.m_db:
            score(args.form, m_db, eta)
    best = min((r for r in rows if r["method"] == args.form), key=lambda r: r["mean_ms"])
    full = next((r["mean_ms"] for r in rows if r["method"] == "full_power"), None)
    print(json.dumps({"form": args.form, "full_power_ms": full, "best": best}))


if __name__ == "__main__":
    sys.exit(run_script(main))
