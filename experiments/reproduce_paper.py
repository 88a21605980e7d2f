"""The paper's main comparison (Table III, Fig. 5) on SafeDrive: algorithms x training seeds.

    python -m experiments.reproduce_paper                       # ppo, ppo_lag, lstc x seeds 0 1 2
    python -m experiments.reproduce_paper --algos lstc --seeds 0 --total-steps 2e6 --tag short
    python -m experiments.reproduce_paper --algo-seeds ppo=0     # ppo with seed 0 only

Each run is ``python -m lstc_jax.train --algo A --seed S --total-steps N`` (every other setting
at its default) into ``RUNS/A-seedS``; a finished run (``eval.json`` there) is reused and an
interrupted one resumed, so rerunning the script continues where it stopped. Every run is then
evaluated with the paper's protocol three times over (30 groups x 20 episodes of the
deterministic policy on the unseen test maps: one set of 200 episodes proved too noisy, see
``PROTOCOL_GROUPS``), and again with actions sampled as in training (``lstc_jax.evaluate
--policy sample``: the paper does not say which it used), into ``RUNS/A-seedS/protocol/``.
The script writes, under ``OUT`` (default ``experiments/results``):

* ``TAG_table.md``: per algorithm the mean and standard deviation over seeds of the success
  rate, episode cost and episode reward (each seed's value being its mean over the 30 groups),
  the cumulative training cost, the training feasible-state rate, the compute, next to the
  paper's numbers; then one row per run; with the command, the seeds and the commit;
* ``TAG_results.json``: the same numbers;
* ``TAG_curves.png``: episode reward, success rate, episode cost, feasible-state rate, lambda_l
  and lambda_s against env steps, mean and standard deviation over seeds.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

PAPER = {  # Table III of the paper, after 1e7 steps on unseen maps: (success, episode cost)
    "ppo": ("0.71 ± 0.19", "15.25 ± 6.11"),
    "ppo_lag": ("0.63 ± 0.12", "2.56 ± 0.89"),
    "lstc": ("0.91 ± 0.11", "1.31 ± 1.02"),
}
CURVE_KEYS = ("episode_reward", "success_rate", "episode_cost", "feasible_rate", "lambda_l",
              "lambda_s")


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "metrics.jsonl") as f:
        return [json.loads(line) for line in f if line.strip()]


def train_one(algo: str, seed: int, total_steps: int, run_dir: Path, extra: list[str]) -> None:
    """Train (or resume, or reuse) one run folder."""
    from lstc_jax.train import main as train_main

    if (run_dir / "eval.json").is_file():
        return
    if (run_dir / "checkpoint.msgpack").is_file():
        argv = ["--resume", str(run_dir), "--total-steps", str(total_steps)]
    else:
        argv = ["--algo", algo, "--seed", str(seed), "--total-steps", str(total_steps),
                "--out", str(run_dir), *extra]
    status = train_main([*argv, "--no-progress"])
    if status != 0:
        raise SystemExit(f"training {run_dir} ended with status {status}")


#: the evaluations beside the headline (the mean action): policy -> key prefix in the summaries.
#: ``expected`` (the mean executed action) is left out: on the three lstc seeds of the last
#: release it moved cost and success by less than the groups' noise.
EXTRA_POLICIES = {"sample": "sampled"}
#: Groups of 20 episodes per evaluation: the paper's 10, three times over. One set of 200
#: episodes is not enough here: the same policy scored 0.725, 0.570 and 0.595 success on the
#: 200-episode sets of evaluation seeds 0, 1 and 2 (and 0.6175 on 400 other episodes).
PROTOCOL_GROUPS = 30  # also the default of lstc_jax.train's and lstc_jax.evaluate's evaluation
PROTOCOL_FOLDER = "protocol"


def _eval_file(run_dir: Path, policy: str) -> Path:
    from lstc_jax.evaluate import eval_file_stem

    return run_dir / PROTOCOL_FOLDER / (eval_file_stem("test maps", policy) + ".json")


def evaluate_protocol(run_dir: Path) -> None:
    """``PROTOCOL_GROUPS`` x 20 test episodes with the mean action and with each of
    ``EXTRA_POLICIES``, into ``RUN/protocol/``, once per run folder."""
    from lstc_jax.evaluate import main as evaluate_main

    for policy in ("mean", *EXTRA_POLICIES):
        if not _eval_file(run_dir, policy).is_file():
            argv = ["--checkpoint", str(run_dir), "--policy", policy, "--groups",
                    str(PROTOCOL_GROUPS), "--out", str(run_dir / PROTOCOL_FOLDER)]
            if evaluate_main(argv) != 0:
                raise SystemExit(f"evaluating {run_dir} with the {policy} policy failed")


def protocol_statistics(run_dir: Path, policy: str = "mean") -> dict:
    """The statistics of ``evaluate_protocol``'s evaluation with ``policy``."""
    return json.loads(_eval_file(run_dir, policy).read_text())["statistics"]


def summarise_run(run_dir: Path) -> dict:
    rows = _rows(run_dir)
    evaluation = protocol_statistics(run_dir)
    summary = {
        "run": run_dir.name,
        "success": evaluation["success_rate"]["mean"],
        "episode_cost": evaluation["episode_cost"]["mean"],
        "episode_reward": evaluation["episode_reward"]["mean"],
    }
    for policy, prefix in EXTRA_POLICIES.items():
        stats = protocol_statistics(run_dir, policy)
        summary[f"{prefix}_success"] = stats["success_rate"]["mean"]
        summary[f"{prefix}_episode_cost"] = stats["episode_cost"]["mean"]
    return summary | {
        "cumulative_training_cost": rows[-1]["cumulative_cost"],
        "training_feasible_state_rate": float(np.mean([r["feasible_state_rate"] for r in rows])),
        "final_lambda_l": rows[-1]["lambda_l"],
        "final_lambda_s": rows[-1]["lambda_s"],
        "env_steps": rows[-1]["env_steps"],
        "train_minutes": sum(r["iteration_s"] for r in rows) / 60.0,
    }


def _mean_std(values) -> str:
    values = np.asarray(values, float)
    return f"{values.mean():.2f} ± {values.std():.2f}"


def _extra_headers() -> str:
    return "".join(f"success, {p} | episode cost, {p} | " for p in EXTRA_POLICIES.values())


def write_table(results: dict[str, list[dict]], path: Path, command: str,
                seeds: dict[str, list[int]], total_steps, commit: str) -> None:
    extra = [f"{p}_{k}" for p in EXTRA_POLICIES.values() for k in ("success", "episode_cost")]
    lines = ["# SafeDrive-v1: " + "; ".join(f"{a} seeds {' '.join(map(str, s))}"
                                           for a, s in seeds.items()), "",
             f"`{command}` at commit `{commit}`; {total_steps:g} env steps per run; each run "
             f"evaluated on the unseen test maps, {PROTOCOL_GROUPS} groups x 20 episodes (the "
             "paper's protocol three times over) of the deterministic policy (*sampled*: the "
             "same with actions sampled as in training); mean ± std over seeds (population "
             "std) of each seed's mean over groups.",
             "",
             "| algorithm | seeds | success | episode cost | episode reward | " + _extra_headers()
             + "cumulative training cost | training feasible-state rate | minutes per run | "
             "paper success | paper cost |",
             "|---|---|---|---|---|" + "---|" * len(extra) + "---|---|---|---|---|"]
    for algo, runs in results.items():
        paper = PAPER.get(algo, ("-", "-"))
        cells = [_mean_std([r[k] for r in runs])
                 for k in ("success", "episode_cost", "episode_reward", *extra)]
        lines.append(
            f"| {algo} | {len(runs)} | " + " | ".join(cells)
            + f" | {np.mean([r['cumulative_training_cost'] for r in runs]):,.0f} "
            f"| {np.mean([r['training_feasible_state_rate'] for r in runs]):.3f} "
            f"| {np.mean([r['train_minutes'] for r in runs]):.1f} | {paper[0]} | {paper[1]} |")
    lines += ["", "| run | success | episode cost | episode reward | " + _extra_headers()
              + "cumulative training cost | final lambda_l | final lambda_s | minutes |",
              "|---|---|---|---|" + "---|" * len(extra) + "---|---|---|---|"]
    for runs in results.values():
        for r in runs:
            cells = [f"{r[k]:.3f}" if k.endswith("success") else f"{r[k]:.2f}" for k in extra]
            lines.append(f"| {r['run']} | {r['success']:.3f} | {r['episode_cost']:.2f} "
                         f"| {r['episode_reward']:.1f} | " + " | ".join(cells)
                         + f" | {r['cumulative_training_cost']:,.0f} "
                         f"| {r['final_lambda_l']:.3f} | {r['final_lambda_s']:.3f} "
                         f"| {r['train_minutes']:.1f} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.reproduce_paper",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--algos", nargs="+", default=["ppo", "ppo_lag", "lstc"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--total-steps", type=float, default=1e7)
    parser.add_argument("--runs", type=Path, default=Path("runs/paper"))
    parser.add_argument("--out", type=Path, default=Path("experiments/results"))
    parser.add_argument("--tag", default="main", help="prefix of the output files")
    parser.add_argument("--algo-seeds", action="append", default=[], metavar="ALGO=S,S",
                        help="seeds of one algorithm instead of --seeds, e.g. ppo=0 (repeatable)")
    parser.add_argument("--train-flag", action="append", default=[], metavar="FLAG=VALUE",
                        help="extra lstc_jax.train flag for every run, e.g. --train-flag "
                             "--cost-limit=2 (repeatable)")
    args = parser.parse_args(argv)
    total_steps = int(args.total_steps)
    extra = [part for flag in args.train_flag for part in flag.split("=", 1)]
    seeds_of = {algo: list(args.seeds) for algo in args.algos}
    for item in args.algo_seeds:
        algo, _, seeds = item.partition("=")
        if algo not in seeds_of or not seeds:
            parser.error(f"--algo-seeds {item!r}: expected ALGO=S[,S...] with ALGO in --algos")
        seeds_of[algo] = [int(s) for s in seeds.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results: dict[str, list[dict]] = {}
    for algo in args.algos:
        for seed in seeds_of[algo]:
            run_dir = args.runs / f"{algo}-seed{seed}"
            train_one(algo, seed, total_steps, run_dir, extra)
            evaluate_protocol(run_dir)
            results.setdefault(algo, []).append(summarise_run(run_dir))
    command = "python -m experiments.reproduce_paper " + " ".join(argv if argv is not None
                                                                  else sys.argv[1:])
    commit = _commit()
    write_table(results, args.out / f"{args.tag}_table.md", command.strip(), seeds_of,
                total_steps, commit)
    (args.out / f"{args.tag}_results.json").write_text(json.dumps(
        {"command": command.strip(), "commit": commit, "seeds": seeds_of,
         "total_steps": total_steps, "results": results}, indent=1) + "\n")
    from lstc_jax import curves

    curves.plot_training_curves(
        {algo: [args.runs / f"{algo}-seed{s}" / "metrics.csv" for s in seeds_of[algo]]
         for algo in args.algos}, args.out / f"{args.tag}_curves.png", keys=CURVE_KEYS,
        band="std", smooth=5, title="SafeDrive-v1, mean ± std over seeds")
    print((args.out / f"{args.tag}_table.md").read_text())
    print(f"done in {(time.perf_counter() - started) / 60:.1f} min", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
