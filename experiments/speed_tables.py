"""Markdown tables of the benchmarks' JSON lines (``bench_env.py --json``, ``bench_train.py --json``).

    python -m experiments.speed_tables experiments/results/bench_env_*.jsonl experiments/results/bench_train.jsonl

Lines of ``bench_env.py`` (they have ``step_ms``) go into one table, lines of ``bench_train.py``
(they have ``rollout_s``) into another.
"""
from __future__ import annotations

import json
import sys


def env_table(rows: list[dict]) -> str:
    lines = ["| env | churn | envs | devices | steps/s | ms per step | episode ends per step | "
             "compile (s) | peak RSS (MB) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['env']} | {r.get('churn', 'low')} | {r['num_envs']} | {r['devices']} "
                     f"| {r['steps_per_s']:,.0f} | {r['step_ms']:.2f} "
                     f"| {r['episode_ends_per_step']} | {r['compile_s']:.0f} "
                     f"| {r['peak_rss_mb']:,.0f} |")
    return "\n".join(lines)


def train_table(rows: list[dict]) -> str:
    lines = ["| algo | churn | episode ends per step | env steps/s | iteration (s) | rollout (s) | "
             "update (s) | compile (s) | 10^7 steps (min) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['algo']} | {r.get('churn', 'low')} | {r.get('episode_ends_per_step', '-')} "
                     f"| {r['steps_per_s']:,.0f} | {r['iteration_s']:.3f} | {r['rollout_s']:.3f} "
                     f"| {r['update_s']:.3f} | {r['compile_s']:.0f} "
                     f"| {r['minutes_per_1e7_steps']:.1f} |")
    return "\n".join(lines)


def main(paths: list[str]) -> int:
    env_rows, train_rows = [], []
    for path in paths:
        with open(path) as f:
            for line in f:
                if line.strip().startswith("{"):
                    row = json.loads(line)
                    (train_rows if "rollout_s" in row else env_rows).append(row)
    if env_rows:
        print(env_table(env_rows) + "\n")
    if train_rows:
        print(train_table(train_rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
