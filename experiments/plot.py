"""Several comparisons in one figure, a panel each.

  python -m experiments.plot experiments/results/estimators-pendulum-gamma-20000 \\
      experiments/results/estimators-hopper-gamma-100000 --out estimators.png

Each DIR is a directory ``experiments.compare`` wrote (its ``results.csv``
names the runs, ``results.md`` the title); every run's evaluation curve is
read back from its own run directory, drawn as ``compare`` draws it
(mean over seeds, a band of one standard deviation). Exit code 2: a
directory that is not a comparison.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def comparison_curves(directory: Path) -> tuple[str, dict]:
    """``(title, {label: (steps, returns [T, seeds])})`` of one comparison."""
    from dadac_jax.results import curve
    from dadac_jax.run_log import read_rows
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
            steps, returns = curve(read_rows(run_dir))
            if len(steps) == 0:
                raise ValueError(f"{run_dir} holds no evaluation")
            curves[f"{algo} {variant}".strip()] = (steps, returns)
    return title, curves


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", metavar="DIR", help="comparison directories")
    parser.add_argument("--out", required=True, help="the figure (.png)")
    args = parser.parse_args(argv)
    from dadac_jax.run_log import plot_panels

    try:
        panels = [comparison_curves(Path(d)) for d in args.dirs]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(plot_panels(panels, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
