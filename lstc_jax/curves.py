"""The paper's training-curve figure from the trainer's ``metrics.csv`` files: each metric
against env steps, the mean over seeds with a band, one colour per algorithm."""
from __future__ import annotations

import csv
import json
import math
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from envs.safedrive.media import save_figure


#: Paper names -> the columns they may appear under in a metrics file (trainer names first).
METRIC_ALIASES = {
    "episode_reward": ("episode_reward", "episode_return"),
    "feasible_rate": ("feasible_rate", "feasible_state_rate"),
}
METRIC_TITLES = {
    "episode_reward": "Episode reward", "episode_return": "Episode reward",
    "success_rate": "Success rate", "episode_cost": "Episode cost",
    "feasible_rate": "Feasible-state rate", "feasible_state_rate": "Feasible-state rate",
}


def read_metrics(path) -> dict[str, np.ndarray]:
    """Columns of a metrics file (CSV with a header row, or JSONL) as float arrays (NaN where a
    value is empty or not a number). A directory reads its ``metrics.csv``."""
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.csv"
    rows: list[dict[str, Any]]
    if path.suffix == ".jsonl":
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    else:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    columns: dict[str, list[float]] = {}
    names = list(dict.fromkeys(k for row in rows for k in row if k is not None))
    for name in names:
        values = []
        for row in rows:
            try:
                values.append(float(row.get(name)))
            except (TypeError, ValueError):
                values.append(math.nan)
        columns[name] = values
    return {k: np.asarray(v, np.float64) for k, v in columns.items()}


def _moving_mean(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1:
        return y
    ok = np.isfinite(y)
    vals = np.concatenate([[0.0], np.cumsum(np.where(ok, y, 0.0))])
    cnt = np.concatenate([[0], np.cumsum(ok)])
    lo = np.maximum(np.arange(len(y)) + 1 - window, 0)
    hi = np.arange(len(y)) + 1
    n = cnt[hi] - cnt[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (vals[hi] - vals[lo]) / np.maximum(n, 1), np.nan)


def _aggregate(runs: list[tuple[np.ndarray, np.ndarray]], band: str):
    """Mean and band over seeds on a common x grid (the seeds' overlap)."""
    n = min(len(x) for x, _ in runs)
    x0 = runs[0][0]
    if all(np.array_equal(x[:n], x0[:n]) for x, _ in runs):
        x = x0[:n]
        ys = np.stack([y[:n] for _, y in runs])
    else:
        lo = max(np.nanmin(x) for x, _ in runs)
        hi = min(np.nanmax(x) for x, _ in runs)
        x = x0[(x0 >= lo) & (x0 <= hi)]
        ys = np.stack([np.interp(x, xr[np.isfinite(yr)], yr[np.isfinite(yr)])
                       if np.isfinite(yr).any() else np.full(x.shape, np.nan) for xr, yr in runs])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(ys, axis=0)
        if band == "std":
            std = np.nanstd(ys, axis=0)
            low, high = mean - std, mean + std
        else:
            low, high = np.nanmin(ys, axis=0), np.nanmax(ys, axis=0)
    return {"x": x, "mean": mean, "low": low, "high": high, "seeds": ys}


def plot_training_curves(metrics_files, path, x: str = "env_steps",
                         keys: Sequence[str] = ("episode_reward", "success_rate", "episode_cost",
                                                "feasible_rate"),
                         band: str = "minmax", smooth: int = 1, title: str | None = None,
                         dpi: int = 130) -> dict:
    """The paper's training-curve figure: each metric against ``x``, mean over seeds with a band.

    Args:
      metrics_files: one run's metrics files, one per seed (CSV/JSONL paths or run folders), or
        a mapping ``{label: [files]}`` to compare several algorithms (one colour each).
      path: PNG to write.
      x: the x column (``env_steps``; falls back to ``iteration`` with a warning).
      keys: metrics, one panel each (2 columns). Paper names are looked up under the trainer's
        column names too (``episode_reward`` -> ``episode_return``, ``feasible_rate`` ->
        ``feasible_state_rate``). A key no file has is skipped with a warning.
      band: "minmax" (min-max over seeds) or "std" (mean +- one standard deviation).
      smooth: trailing moving-average window in rows, applied per seed before aggregating.

    Returns:
      ``{key: {label: {"x", "mean", "low", "high", "seeds"}}}`` of the curves drawn.
    """
    if band not in ("minmax", "std"):
        raise ValueError(f"band must be 'minmax' or 'std', got {band!r}")
    groups = (dict(metrics_files) if isinstance(metrics_files, Mapping)
              else {"": list(metrics_files) if not isinstance(metrics_files, (str, Path))
                    else [metrics_files]})
    tables: dict[str, list[dict[str, np.ndarray]]] = {}
    for label, files in groups.items():
        files = [files] if isinstance(files, (str, Path)) else list(files)
        loaded = []
        for f in files:
            try:
                table = read_metrics(f)
            except OSError as err:
                warnings.warn(f"skipping metrics file {f}: {err}", stacklevel=2)
                continue
            if not table:
                warnings.warn(f"skipping metrics file {f}: no rows", stacklevel=2)
                continue
            loaded.append(table)
        if loaded:
            tables[label] = loaded
    if not tables:
        raise ValueError(f"no readable metrics file among {metrics_files!r}")

    results: dict = {}
    keys = list(keys)
    ncols = 2 if len(keys) > 1 else 1
    nrows = max(1, math.ceil(len(keys) / ncols))
    fig = Figure(figsize=(5.0 * ncols, 3.4 * nrows), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).reshape(-1)
    cmap = matplotlib.colormaps["tab10"]
    warned_x = False
    for k, key in enumerate(keys):
        ax = axes[k]
        names = METRIC_ALIASES.get(key, (key,))
        ax.set_title(METRIC_TITLES.get(key, key))
        drawn = False
        for g, (label, runs) in enumerate(tables.items()):
            series = []
            for table in runs:
                col = next((n for n in names if n in table), None)
                xcol = x if x in table else ("iteration" if "iteration" in table else None)
                if xcol != x and not warned_x:
                    warnings.warn(f"x column {x!r} missing; using {xcol!r}", stacklevel=2)
                    warned_x = True
                if col is None or xcol is None:
                    continue
                series.append((table[xcol], _moving_mean(table[col], int(smooth))))
            if not series:
                continue
            curve = _aggregate(series, band)
            results.setdefault(key, {})[label] = curve
            colour = cmap(g % 10)
            spread = "min-max" if band == "minmax" else "+-1 std"
            name = f"mean, {spread} of {len(series)} seeds"
            name = f"{label} ({name})" if label else name
            ax.plot(curve["x"], curve["mean"], color=colour, lw=1.6, label=name)
            if len(series) > 1:
                ax.fill_between(curve["x"], curve["low"], curve["high"], color=colour, alpha=0.22,
                                linewidth=0)
            drawn = True
        if not drawn:
            warnings.warn(f"metric {key!r} (columns {names}) is in no metrics file; skipped",
                          stacklevel=2)
            ax.text(0.5, 0.5, f"{key}: not in the metrics", ha="center", va="center",
                    transform=ax.transAxes, color="0.4")
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        ax.set_xlabel(x.replace("_", " "))
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for ax in axes[len(keys):]:
        ax.set_visible(False)
    save_figure(fig, path, title)
    return results
