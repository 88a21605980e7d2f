"""Markdown tables of the benchmarks' JSON lines (``bench_env.py --json``, ``bench_train.py --json``).

    python -m experiments.speed_tables experiments/results/bench_env_*.jsonl experiments/results/bench_train.jsonl

Lines of ``bench_env.py`` (they have ``step_ms``) go into one table, lines of ``bench_train.py``
(they have ``rollout_s``) into another.
"""
from __future__ import annotations

import json
import sys


#: (header, how to print the row's value) per column.
ENV_COLUMNS = (
    ("env", lambda r: r["env"]), ("churn", lambda r: r.get("churn", "low")),
    ("envs", lambda r: r["num_envs"]), ("devices", lambda r: r["devices"]),
    ("steps/s", lambda r: f"{r['steps_per_s']:,.0f}"), ("ms per step", lambda r: f"{r['step_ms']:.2f}"),
    ("episode ends per step", lambda r: r["episode_ends_per_step"]),
    ("compile (s)", lambda r: f"{r['compile_s']:.0f}"),
    ("peak RSS (MB)", lambda r: f"{r['peak_rss_mb']:,.0f}"),
)
TRAIN_COLUMNS = (
    ("algo", lambda r: r["algo"]), ("churn", lambda r: r.get("churn", "low")),
    ("episode ends per step", lambda r: r.get("episode_ends_per_step", "-")),
    ("env steps/s", lambda r: f"{r['steps_per_s']:,.0f}"),
    ("iteration (s)", lambda r: f"{r['iteration_s']:.3f}"),
    ("rollout (s)", lambda r: f"{r['rollout_s']:.3f}"), ("update (s)", lambda r: f"{r['update_s']:.3f}"),
    ("compile (s)", lambda r: f"{r['compile_s']:.0f}"),
    ("10^7 steps (min)", lambda r: f"{r['minutes_per_1e7_steps']:.1f}"),
)


def table(rows: list[dict], columns) -> str:
    """A Markdown table of ``rows`` with ``columns``."""
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(f(r)) for _, f in columns) + " |" for r in rows]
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
        print(table(env_rows, ENV_COLUMNS) + "\n")
    if train_rows:
        print(table(train_rows, TRAIN_COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
