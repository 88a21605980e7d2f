"""Ablation of the trainer's deviations from the paper: each one reverted alone, then all of them.

    python -m experiments.ablate_learning                     # lstc, seed 0, 3e6 steps per run
    python -m experiments.ablate_learning --total-steps 2e6 --variants default lambda_s_step \
        cost_limit_1 sgd_dual td0_targets paper
    python -m experiments.ablate_learning --algo ppo_lag --total-steps 1e7
    python -m experiments.ablate_learning --total-steps 1e7 --variants default lambda_max_2 \
        --tag options

Every variant is ``python -m lstc_jax.train`` with the defaults but the flags below, into
``RUNS/VARIANT``; finished runs are reused, interrupted ones resumed. Each is evaluated with the
paper's protocol (10 x 20 test episodes). Writes ``OUT/TAG_ALGO_table.md`` (with the
command, the seed and the commit; ``--tag`` defaults to ``ablation``) and
``OUT/TAG_ALGO_curves.png``.
Besides the reverts, the variants include options that are not defaults (``pid_dual``,
``batch_rate_jc``, ``cost_normalized``, ``lambda_max_2``, ``train_maps_100``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.reproduce_paper import (PROTOCOL_GROUPS, _commit, evaluate_protocol,
                                         protocol_statistics, summarise_run, train_one)

#: variant name -> (lstc_jax.train flags, what it reverts)
VARIANTS = {
    "default": ([], "this project's defaults"),
    "lambda_s_step": (["--alpha-s", "0.01"], "Table II's dual step on lambda_s (alpha_s 0.01)"),
    "cost_limit_1": (["--cost-limit", "1"], "the last release's b = 1"),
    "sgd_dual": (["--dual-optimizer", "sgd"], "Eq. 10's plain gradient step on both multipliers"),
    "no_penalty_scale": (["--penalty-scale", "none"], "Eq. 16 without the 1 + lambda divisor"),
    "td0_targets": (["--value-target-lambda", "0"], "Eqs. 17-18's one-step TD targets"),
    "no_margin": (["--validation-margin", "0"], "Eqs. 11-12's hinges at 0"),
    "constant_lr": (["--lr-anneal-steps", "0"],
                    "constant learning rates (the paper gives no schedule; the last release)"),
    "pid_dual": (["--dual-optimizer", "pid", "--alpha-l", "0.005"],
                 "an option, not a revert: the PID Lagrangian (K_i 0.005, K_p 0.1, K_d 0.01)"),
    "batch_rate_jc": (["--cost-estimate", "batch_rate"],
                      "an option, not a revert: J_c from the batch's cost per step"),
    "cost_normalized": (["--cost-normalization", "running_std"],
                        "an option, not a revert: costs divided by their running std"),
    "lambda_max_2": (["--lambda-max", "2"],
                     "an option, not a revert: both multipliers bounded by 2 (OmniSafe's CUP and "
                     "FOCOPS bound)"),
    "cost_limit_1_5": (["--cost-limit", "1.5"], "b = 1.5 (today's default)"),
    "cost_limit_3": (["--cost-limit", "3"], "the last release's b = 3"),
    "lambda_s_2": (["--lambda-s-init", "2"], "lambda_s held at 2 (today's default)"),
    "lambda_s_1": (["--lambda-s-init", "1"], "lambda_s held at 1"),
    "lambda_s_0_5": (["--lambda-s-init", "0.5"], "Table II's initial lambda_s of 0.5, held"),
    "centred_validation": (["--validation-baseline", "batch_mean"],
                           "an option, not a revert: B centred over the minibatch's windows"),
    "train_maps_100": (["--train-maps", "100"],
                       "an option, not a revert: 100 training maps instead of the paper's 20"),
    "exit_cost_1": (["--exit-cost-scale", "1"], "the env's exit cost of 1 for the cost critic "
                    "(the paper)"),
    "exit_cost_5": (["--exit-cost-scale", "5", "--lambda-s-init", "0.5"],
                    "a road exit costs the cost critic 5, lambda_s held at 0.5"),
    "exit_cost_10": (["--exit-cost-scale", "10", "--lambda-s-init", "0.5"],
                     "a road exit costs the cost critic 10, lambda_s held at 0.5"),
    "exit_levers_off": (["--exit-cost-scale", "1", "--lambda-s-init", "0.5"],
                        "exit cost 1 and lambda_s 0.5: the last release's defaults"),
    "paper": (["--alpha-s", "0.01", "--cost-limit", "1", "--dual-optimizer", "sgd",
               "--penalty-scale", "none", "--value-target-lambda", "0", "--validation-margin",
               "0", "--exit-cost-scale", "1", "--lambda-s-init", "0.5"],
              "all of them: the paper as printed, with the last release's b = 1"),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.ablate_learning",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--algo", default="lstc")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-steps", type=float, default=3e6)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--runs", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--out", type=Path, default=Path("experiments/results"))
    parser.add_argument("--tag", default="ablation",
                        help="name stem of the table and curves (<tag>_<algo>_table.md)")
    args = parser.parse_args(argv)
    total = int(args.total_steps)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name in args.variants:
        flags, _ = VARIANTS[name]
        run_dir = args.runs / f"{args.algo}-{name}-seed{args.seed}-{total}"
        train_one(args.algo, args.seed, total, run_dir, flags)
        evaluate_protocol(run_dir)
        rows[name] = summarise_run(run_dir)
    command = "python -m experiments.ablate_learning " + " ".join(
        argv if argv is not None else sys.argv[1:])
    lines = [f"# Ablation of {args.algo}'s deviations from the paper (SafeDrive-v1)", "",
             f"`{command.strip()}` at commit `{_commit()}`; seed {args.seed}, {total:g} env steps "
             f"per run; evaluation on the unseen test maps, {PROTOCOL_GROUPS} groups x 20 "
             "episodes of the deterministic policy, mean ± std over groups (*sampled*: actions "
             "sampled as in training, means only).", "",
             "| variant | reverts | success | episode cost | episode reward | success, sampled | "
             "episode cost, sampled | cumulative training cost | final lambda_l | final lambda_s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        stats = protocol_statistics(args.runs / f"{args.algo}-{name}-seed{args.seed}-{total}")
        pm = lambda k: f"{stats[k]['mean']:.2f} ± {stats[k]['std']:.2f}"  # noqa: E731
        lines.append(f"| {name} | {VARIANTS[name][1]} | {pm('success_rate')} | "
                     f"{pm('episode_cost')} | {pm('episode_reward')} | "
                     f"{r['sampled_success']:.2f} | {r['sampled_episode_cost']:.2f} | "
                     f"{r['cumulative_training_cost']:,.0f} | {r['final_lambda_l']:.3f} | "
                     f"{r['final_lambda_s']:.3f} |")
    table = args.out / f"{args.tag}_{args.algo}_table.md"
    table.write_text("\n".join(lines) + "\n")
    from lstc_jax import curves

    curves.plot_training_curves(
        {name: [args.runs / f"{args.algo}-{name}-seed{args.seed}-{total}" / "metrics.csv"]
         for name in rows}, args.out / f"{args.tag}_{args.algo}_curves.png",
        keys=("episode_reward", "success_rate", "episode_cost", "lambda_l"), smooth=5,
        title=f"{args.algo} ablation, seed {args.seed}")
    print(table.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
