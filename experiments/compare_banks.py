"""One policy on several map banks: is the unseen test bank harder than unseen maps in general?

    python -m experiments.compare_banks --runs runs/paper-b15 runs/maps100 --tag banks_lstc

For every ``RUNS/lstc-seedS`` folder, evaluates the deterministic policy (30 groups x 20
episodes each, ``lstc_jax.evaluate``; evaluations already in the run folder are reused) on:
the env's test bank with evaluation seeds 0 and 1 (two independent 600-episode sets; seed 0 is
``experiments.reproduce_paper``'s protocol evaluation), 100 other unseen maps (seeds 1200-1299)
and the run's own training maps. Writes ``OUT/TAG_table.md`` with the command and the commit.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.reproduce_paper import PROTOCOL_FOLDER, PROTOCOL_GROUPS, _commit

#: column -> (folder in the run, lstc_jax.evaluate flags, file stem)
BANKS = {
    "test bank, eval seed 0": (PROTOCOL_FOLDER, [], "eval-test-maps"),
    "test bank, eval seed 1": ("protocol-seed1", ["--seed", "1"], "eval-test-maps"),
    "unseen maps 1200-1299": ("maps-1200-1300", ["--seeds", "1200:1300"], "eval-seeds-1200-1299"),
    "training maps": ("train-maps", ["--maps", "train"], "eval-train-maps"),
}


def bank_statistics(run_dir: Path, bank: str) -> dict:
    """The evaluation statistics of ``run_dir`` on ``bank`` (evaluated once, then reused)."""
    from lstc_jax.evaluate import main as evaluate_main

    folder, flags, stem = BANKS[bank]
    path = run_dir / folder / f"{stem}.json"
    if not path.is_file():
        argv = ["--checkpoint", str(run_dir), "--groups", str(PROTOCOL_GROUPS), *flags,
                "--out", str(run_dir / folder)]
        if evaluate_main(argv) != 0:
            raise SystemExit(f"evaluating {run_dir} on {bank} failed")
    return json.loads(path.read_text())["statistics"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.compare_banks",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=Path, nargs="+", required=True,
                        help="folders holding lstc-seed0, lstc-seed1, ... run folders")
    parser.add_argument("--algo", default="lstc")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=Path("experiments/results"))
    parser.add_argument("--tag", default="banks")
    args = parser.parse_args(argv)
    command = "python -m experiments.compare_banks " + " ".join(
        argv if argv is not None else sys.argv[1:])
    lines = [f"# {args.algo} on several map banks", "",
             f"`{command.strip()}` at commit `{_commit()}`; the deterministic policy, "
             f"{PROTOCOL_GROUPS} groups x 20 episodes per cell; success / episode cost, mean "
             "over groups (per run) and mean ± std over seeds (rows *all seeds*).", "",
             "| runs | training maps | seed | " + " | ".join(BANKS) + " |",
             "|---|---|---|" + "---|" * len(BANKS)]
    for runs in args.runs:
        cells = {bank: [] for bank in BANKS}
        for seed in args.seeds:
            run_dir = runs / f"{args.algo}-seed{seed}"
            train_maps = json.loads((run_dir / "config.json").read_text())["run"].get(
                "train_maps", 20)
            row = []
            for bank in BANKS:
                stats = bank_statistics(run_dir, bank)
                pair = (stats["success_rate"]["mean"], stats["episode_cost"]["mean"])
                cells[bank].append(pair)
                row.append(f"{pair[0]:.3f} / {pair[1]:.2f}")
            lines.append(f"| {runs.name} | {train_maps} | {seed} | " + " | ".join(row) + " |")
        summary = []
        for bank in BANKS:
            success, cost = np.asarray(cells[bank]).T
            summary.append(f"{success.mean():.3f} ± {success.std():.3f} / "
                           f"{cost.mean():.2f} ± {cost.std():.2f}")
        lines.append(f"| {runs.name} | {train_maps} | all seeds | " + " | ".join(summary) + " |")
    args.out.mkdir(parents=True, exist_ok=True)
    table = args.out / f"{args.tag}_table.md"
    table.write_text("\n".join(lines) + "\n")
    print(table.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
