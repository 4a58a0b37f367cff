"""Claims against finished comparisons, the paper's or the discount
decision's: held, not held, or not resolved at their budget.

  python -m experiments.verdict experiments/results/paper-hopper-v4-gamma-60000 \\
      experiments/results/paper-hopper-v4-double_gaussian-60000 \\
      --out experiments/results/paper-hopper-v4-verdict.md
  python -m experiments.verdict experiments/results/paper-hopper-v4-gamma-60000-discount \
      --claims discount

Each FOLDER is one experiment of ``experiments.compare`` (one task, one
delay): a run directory per algorithm (``OUT/dadac/``, ...) or per variant
(``OUT/dadac-offset/``), which the claims name. A run counts when its last
evaluation is at its config's ``total_steps``. Each claim of the set
``--claims`` names is judged in each experiment from the runs' per-seed
scores (:mod:`experiments.statistics`, rliable, 95% stratified-bootstrap
intervals):

* **ends above** (``final``): ``P(X > Y)`` of the final returns. Held when
  its interval lies above 1/2, not held when it lies below, not resolved
  when it holds 1/2.
* **learns faster** (``auc``): the same on the areas under the curve.
* **spreads less** (``spread``): ``std(X) / std(Y)`` of the final returns
  over seeds. Held when its interval lies below 1, not held when above, not
  resolved when it holds 1.

A claim of several pairs (SAC lowest: each of the others above it) is held
when every pair is, not held when any pair is not, else not resolved; a
pair whose runs are missing or unfinished makes it "not run". The last
column counts the experiments of each verdict. Writes the markdown table to
stdout and, with ``--out``, to that file (atomically). The intervals are
this command's own bootstrap (seeded, per pair), so they can differ in the
last digit from a comparison's ``results.md``, whose bootstrap runs over
its whole table. Needs the ``results`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import NamedTuple

from experiments import statistics

__all__ = ["Claim", "CLAIMS", "DISCOUNT_CLAIMS", "CLAIM_SETS", "judge", "main"]


class Claim(NamedTuple):
    """A claim: ``pairs`` of run directories ``(x, y)``, each "x above y" by ``measure``."""

    text: str
    source: str
    measure: str  # "final", "auc" or "spread"
    pairs: tuple


MEASURES = {"final": "final return", "auc": "area under the curve", "spread": "spread of final returns"}

CLAIMS = (
    Claim("DADAC ends above State Augmentation-MLP", "Figs. 4, 5", "final",
          (("dadac", "state_aug_mlp"),)),
    Claim("DADAC ends above BPQL", "Figs. 4, 5", "final", (("dadac", "bpql"),)),
    Claim("DADAC converges faster than State Augmentation-MLP", "Figs. 4, 5", "auc",
          (("dadac", "state_aug_mlp"),)),
    Claim("DADAC converges faster than BPQL", "Figs. 4, 5", "auc", (("dadac", "bpql"),)),
    Claim("DADAC's seeds spread less than State Augmentation-MLP's", "Figs. 4, 5", "spread",
          (("dadac", "state_aug_mlp"),)),
    Claim("DADAC's seeds spread less than BPQL's", "Figs. 4, 5", "spread", (("dadac", "bpql"),)),
    Claim("SAC ends lowest of the ablation", "Figs. 6, 7", "final",
          (("sac_vc", "sac"), ("dsac", "sac"), ("dadac", "sac"))),
    Claim("SAC + VC ends above SAC", "Figs. 6, 7", "final", (("sac_vc", "sac"),)),
    Claim("DSAC ends above SAC", "Figs. 6, 7", "final", (("dsac", "sac"),)),
    Claim("DADAC ends above SAC + VC", "Figs. 6, 7", "final", (("dadac", "sac_vc"),)),
    Claim("DADAC ends above DSAC", "Figs. 6, 7", "final", (("dadac", "dsac"),)),
)

#: The discount decision: the ``one`` runs (the default's, linked or run as
#: ``--variant one=``) against ``--variant offset="--discount-mode offset"``.
DISCOUNT_CLAIMS = tuple(
    Claim(f"{name}: the `one` discount {what} `offset`", "the default", measure,
          ((f"{algo}-one", f"{algo}-offset"),))
    for algo, name in (("dadac", "DADAC"), ("sac_vc", "SAC + VC"))
    for measure, what in (("final", "ends above"), ("auc", "learns faster than")))

CLAIM_SETS = {"paper": CLAIMS, "discount": DISCOUNT_CLAIMS}

VERDICTS = ("held", "not held", "not resolved", "not run")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.verdict", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", metavar="FOLDER",
                   help="comparison folders of experiments.compare, one experiment each")
    p.add_argument("--claims", default="paper", choices=sorted(CLAIM_SETS),
                   help="the paper's claims, or the discount decision's [paper]")
    p.add_argument("--out", default=None, help="write the table to this file too")
    statistics.add_reps_argument(p)
    return p


def read_experiment(folder: Path) -> tuple[str, dict, dict]:
    """``(label, {run: (final [seeds], auc [seeds])}, {run: why not counted})``
    of one comparison folder, by run directory name."""
    from dadac_jax.runfiles.run_log import read_rows
    from experiments.summaries import curve, per_seed

    scores, unfinished, label = {}, {}, None
    for run_dir in sorted(p for p in folder.iterdir() if (p / "config.json").is_file()):
        config, name = json.loads((run_dir / "config.json").read_text()), run_dir.name
        label = label or f"{config['env']}, {config['obs_delay']['name']}"
        steps, returns = curve(read_rows(run_dir))
        if len(steps) == 0 or steps[-1] != config["total_steps"]:
            at = f"step {int(steps[-1])}" if len(steps) else "no evaluation"
            unfinished[name] = f"{name} unfinished ({at} of {config['total_steps']})"
            continue
        scores[name] = per_seed(steps, returns)
    if label is None:
        raise ValueError(f"{folder} holds no run of experiments.compare (no <algo>/config.json)")
    return label, scores, unfinished


def judge_pair(estimate, measure: str) -> str:
    """The verdict of one pair's estimate: its interval against 1/2 (a
    probability) or 1 (a spread ratio, where below is better)."""
    if measure == "spread":
        return "held" if estimate.high < 1 else "not held" if estimate.low > 1 else "not resolved"
    return "held" if estimate.low > 0.5 else "not held" if estimate.high < 0.5 else "not resolved"


def judge(claim: Claim, scores: dict, unfinished: dict, reps: int) -> tuple[str, str]:
    """``(verdict, figures)`` of ``claim`` in one experiment."""
    missing = [unfinished.get(a, f"no {a} run") for pair in claim.pairs for a in pair
               if a not in scores]
    if missing:
        return "not run", "; ".join(dict.fromkeys(missing))
    index = 1 if claim.measure == "auc" else 0
    verdicts, figures = [], []
    for x, y in claim.pairs:
        pair = {x: scores[x][index], y: scores[y][index]}
        if claim.measure == "spread":
            est = statistics.spread_ratio(pair, x, reps)[y]
            std = {a: float(s.std()) for a, s in pair.items()}
            figures.append(f"std ratio {est.format(2)} ({std[x]:.1f} against {std[y]:.1f})")
        else:
            est = statistics.probability_of_improvement(pair, x, reps)[y]
            iqm = statistics.iqm(pair, reps)
            figures.append(f"P({x} > {y}) = {est.format(2)} "
                           f"(IQM {iqm[x].point:.1f} against {iqm[y].point:.1f})")
        verdicts.append(judge_pair(est, claim.measure))
    verdict = ("not held" if "not held" in verdicts else
               "held" if all(v == "held" for v in verdicts) else "not resolved")
    return verdict, "; ".join(figures)


def table(claims, experiments: list, reps: int) -> str:
    """The markdown verdict table of ``claims`` in ``experiments`` ``[(label, scores, unfinished)]``."""
    head = ["claim (source)", "measure", *(label for label, *_ in experiments), "experiments"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for claim in claims:
        cells, counts = [], dict.fromkeys(VERDICTS, 0)
        for _, scores, unfinished in experiments:
            verdict, figures = judge(claim, scores, unfinished, reps)
            counts[verdict] += 1
            cells.append(f"**{verdict}**: {figures}")
        total = ", ".join(f"{v} in {n} of {len(experiments)}" for v, n in counts.items() if n)
        lines.append(f"| {claim.text} ({claim.source}) | {MEASURES[claim.measure]} | "
                     + " | ".join(cells) + f" | {total} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    reps = statistics.reps_from(args, parser)
    problem = statistics.unavailable()
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    experiments = []
    for folder in map(Path, args.folders):
        if not folder.is_dir():
            print(f"error: {folder} is not a folder", file=sys.stderr)
            return 2
        try:
            experiments.append(read_experiment(folder))
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    text = table(CLAIM_SETS[args.claims], experiments, reps)
    print(text, end="")
    if args.out:
        tmp = f"{args.out}.tmp"
        Path(tmp).write_text(text)
        os.replace(tmp, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
