"""Several comparisons in one figure, a panel each.

  python -m experiments.plot experiments/results/estimators-pendulum-gamma-20000 \\
      experiments/results/estimators-hopper-gamma-100000 --out estimators.png

Each DIR is a directory ``experiments.compare`` wrote (its ``results.csv``
names the runs, ``results.md`` the title); every run's evaluation curve is
read back from its own run directory, drawn as ``compare`` draws it
(mean over seeds, a band of one standard deviation). ``--metric NAME``
draws a metric of the train rows instead (e.g. ``delay_tv``, the estimated
delay's total-variation distance to the truth, logged as the mean over
seeds), for the runs that log it. Exit code 2: a directory that is not a
comparison, or one where no run logs the metric.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def metric_curve(rows, metric: str):
    """``(steps, values [T, 1])`` of a train-row metric (None where no row has it)."""
    import numpy as np

    pts = [(r["step"], r[metric]) for r in rows
           if r.get("kind") == "train" and r.get(metric) is not None]
    if not pts:
        return None
    steps, values = zip(*pts)
    return np.asarray(steps), np.asarray(values, float)[:, None]


def comparison_curves(directory: Path, metric: str = "") -> tuple[str, dict]:
    """``(title, {label: (steps, returns [T, seeds])})`` of one comparison (with
    ``metric``: ``{label: (steps, values [T, 1])}`` of the runs that log it)."""
    from experiments.summaries import curve
    from dadac_jax.runfiles.run_log import read_rows
    from experiments.compare import run_dir_name

    table, md = directory / "results.csv", directory / "results.md"
    if not table.is_file() or not md.is_file():
        raise ValueError(f"{directory} is not a comparison directory (no results.csv and "
                         "results.md: write one with python -m experiments.compare)")
    title = md.read_text().splitlines()[0].lstrip("# ").strip()
    curves = {}
    with open(table, newline="") as f:
        for row in csv.DictReader(f):
            algo, variant = row["algo"], row.get("variant", "")  # older tables: no variants
            run_dir = directory / run_dir_name(algo, variant)
            label = f"{algo} {variant}".strip()
            if metric:
                got = metric_curve(read_rows(run_dir), metric)
                if got is not None:
                    seeds = row.get("seeds", "")
                    curves[f"{label} (mean of {seeds} seeds)" if seeds else label] = got
                continue
            steps, returns = curve(read_rows(run_dir))
            if len(steps) == 0:
                raise ValueError(f"{run_dir} holds no evaluation")
            curves[label] = (steps, returns)
    if metric and not curves:
        raise ValueError(f"no run in {directory} logs {metric!r}")
    return title, curves


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", metavar="DIR", help="comparison directories")
    parser.add_argument("--out", required=True, help="the figure (.png)")
    parser.add_argument("--metric", default="",
                        help="a train-row metric to draw (e.g. delay_tv) [the evaluation return]")
    args = parser.parse_args(argv)
    from dadac_jax.runfiles.run_log import plot_panels

    try:
        panels = [comparison_curves(Path(d), args.metric) for d in args.dirs]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.metric:
        print(plot_panels(panels, args.out, ylabel=args.metric, seed_labels=False))
    else:
        print(plot_panels(panels, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
