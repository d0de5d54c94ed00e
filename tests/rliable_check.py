#!/usr/bin/env python3
"""Optional cross-check of `grasplab experiment report` against rliable.

    python3 tests/rliable_check.py EXPERIMENT_DIR

Reads the cells under EXPERIMENT_DIR (its plan.json and each cell's summary.json), computes
the IQM of the final GSR per (variant, dataset) and per variant over datasets with rliable's
stratified bootstrap, and compares them with EXPERIMENT_DIR/report.json: the IQMs must agree
exactly (same definition: scipy.stats.trim_mean(x, 0.25)), the 95% CI ends within 0.05 (the
two bootstraps draw different resamples). Exits 0 with a message when rliable is not
installed (pip install rliable "pandas<3": rliable's `arch` dependency breaks on pandas 3),
1 on a mismatch. Besides each (variant, dataset) cell it checks each variant over all
datasets with rliable's stratified bootstrap. Run on configs/experiments/statcheck.toml
(docs/explorations.md, "rliable cross-check").
"""
import json
import os
import sys


def main():
    try:
        import numpy as np
        from rliable import library as rly
        from rliable import metrics
    except ImportError as e:
        print(f"skipped: rliable is not installed ({e}); pip install rliable")
        return 0
    d = sys.argv[1]
    plan = json.load(open(os.path.join(d, "plan.json")))
    rep = json.load(open(os.path.join(d, "report.json")))
    bad = 0
    for v in plan["variants"]:
        per_task = {}
        for ds in sorted(plan["datasets"]):
            scores = []
            for s in plan["seeds"]:
                p = os.path.join(d, v["name"], ds, f"seed{s}", "summary.json")
                if os.path.exists(p):
                    sm = json.load(open(p))
                    if sm["iterations"] >= plan["iterations"] and sm["train"]["final_gsr"] is not None:
                        scores.append(sm["train"]["final_gsr"])
            per_task[ds] = scores
            if not scores:
                continue
            x = np.array(scores)[:, None]  # [runs, 1 task]
            point, ci = rly.get_interval_estimates(
                {"v": x}, lambda m: np.array([metrics.aggregate_iqm(m)]), reps=2000
            )
            row = next(r for r in rep["rows"] if r["variant"] == v["name"] and r["dataset"] == ds)
            ok = abs(point["v"][0] - row["final_gsr_iqm"]) < 1e-9 and all(
                abs(a - b) < 0.05 for a, b in zip(ci["v"][:, 0], row["final_gsr_ci95"])
            )
            print(f"{v['name']}/{ds}: rliable IQM {point['v'][0]:.4f} CI {ci['v'][:, 0]}, "
                  f"grasplab {row['final_gsr_iqm']:.4f} CI {row['final_gsr_ci95']}: {'ok' if ok else 'MISMATCH'}")
            bad += not ok
        # per variant: IQM over all (seed, dataset) scores, rliable's stratified bootstrap
        # (runs resampled within each task); needs the same number of runs per task
        counts = {len(x) for x in per_task.values()}
        row = next((r for r in rep["variants"] if r["variant"] == v["name"]), None)
        if row is None or len(counts) != 1 or 0 in counts:
            continue
        m = np.array([per_task[ds] for ds in sorted(per_task)]).T  # [runs, tasks]
        point, ci = rly.get_interval_estimates(
            {"v": m}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=2000
        )
        ok = abs(point["v"][0] - row["final_gsr_iqm"]) < 1e-9 and all(
            abs(a - b) < 0.05 for a, b in zip(ci["v"][:, 0], row["final_gsr_ci95"])
        )
        print(f"{v['name']} (all datasets, stratified): rliable IQM {point['v'][0]:.4f} "
              f"CI {ci['v'][:, 0]}, grasplab {row['final_gsr_iqm']:.4f} CI {row['final_gsr_ci95']}: "
              f"{'ok' if ok else 'MISMATCH'}")
        bad += not ok
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
