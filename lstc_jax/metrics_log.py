"""Per-iteration metrics written as they come: ``metrics.csv`` and ``metrics.jsonl``.

Both files get one row per iteration, flushed at once. Non-finite values are written as ``nan``
in the CSV and ``null`` in the JSONL (strict JSON has no NaN). When a run resumes from a
checkpoint, rows past the checkpoint's iteration (written after it, before the interruption) are
dropped first, so the files end up as an uninterrupted run's.
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from lstc_jax.checkpoint import atomic_write_bytes



def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The rows of a metrics JSONL file (``null`` read back as NaN)."""
    rows = []
    path = Path(path)
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            rows.append({k: (math.nan if v is None else v) for k, v in row.items()})
    return rows


class MetricsLog:
    """Append-only CSV + JSONL metrics of one run, in ``directory``.

    Args:
      directory: the run folder.
      keep_through_iteration: on resume, the checkpoint's iteration count: rows with
        ``iteration`` above it are removed. ``None`` starts fresh files.
      stem: file name without extension (``metrics`` gives metrics.csv and metrics.jsonl).
    """

    def __init__(self, directory: Path, keep_through_iteration: int | None = None,
                 stem: str = "metrics"):
        self.directory = Path(directory)
        self.csv_path = self.directory / f"{stem}.csv"
        self.jsonl_path = self.directory / f"{stem}.jsonl"
        rows = []
        if keep_through_iteration is not None:
            rows = [r for r in read_jsonl(self.jsonl_path)
                    if r.get("iteration", 0) <= keep_through_iteration]
        self.columns: list[str] | None = list(rows[0]) if rows else None
        self._rewrite(rows)
        self._csv = open(self.csv_path, "a", newline="")
        self._jsonl = open(self.jsonl_path, "a")
        self._writer = csv.writer(self._csv)

    def _rewrite(self, rows: list[dict[str, Any]]) -> None:
        text = io.StringIO()
        if rows:
            writer = csv.writer(text)
            writer.writerow(self.columns)
            for row in rows:
                writer.writerow([row.get(c, math.nan) for c in self.columns])
        atomic_write_bytes(self.csv_path, text.getvalue().encode())
        lines = "".join(json.dumps({k: _json_value(v) for k, v in r.items()}) + "\n" for r in rows)
        atomic_write_bytes(self.jsonl_path, lines.encode())

    def write(self, row: dict[str, Any]) -> None:
        """Append one iteration's row (a flat dict of numbers) to both files and flush them."""
        if self.columns is None:
            self.columns = list(row)
            self._writer.writerow(self.columns)
        self._writer.writerow([row.get(c, math.nan) for c in self.columns])
        self._jsonl.write(json.dumps({k: _json_value(v) for k, v in row.items()}) + "\n")
        self._csv.flush()
        self._jsonl.flush()

    def close(self) -> None:
        self._csv.close()
        self._jsonl.close()


class NoLog:
    """``MetricsLog``'s interface, writing nothing: the log of a process that is not process 0."""

    def write(self, row: dict[str, Any]) -> None:
        del row

    def close(self) -> None:
        pass
