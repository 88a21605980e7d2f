"""``python -m lstc_jax.evaluate --checkpoint DIR``: evaluate a trained policy as the paper does.

Loads the run folder's ``config.json`` and ``checkpoint.msgpack``, runs ``--groups`` groups of
``--episodes`` episodes with the deterministic policy (``--policy expected``: the mean of the
clipped action that training executes; ``--policy sample``: actions sampled as in training; the
paper does not say which) (paper section V-C: 10 groups of 20; 30 by default) on the
unseen test maps (default), the training maps, or the maps of a seed range, prints success rate,
episode cost and episode reward (mean and std over groups) and writes them as Markdown
(``eval-<maps>[-expected|-sampled].md``, plus ``.json``) into ``--out`` (default: the run folder).

Options: ``--gif PATH`` renders one episode (ego view), ``--plot PATH`` draws the trajectories of
``--plot-episodes`` episodes on one map with their crashes (the paper's trajectory figure), and
``--export-policy PATH`` writes the portable numpy policy (``lstc_jax.portable_policy``).

Exit status: 0 done, 2 bad flag, checkpoint or configuration.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Sequence

import jax

from lstc_jax import checkpoint as ckpt
from lstc_jax import compile_cache
from lstc_jax.evaluation import METRICS, group_statistics
from lstc_jax.networks import EVAL_POLICIES


def eval_file_stem(maps_name: str, policy: str) -> str:
    """Name stem of the table files an evaluation writes, e.g. ``eval-test-maps-sampled``."""
    suffix = {"mean": "", "expected": "-expected", "sample": "-sampled"}[policy]
    return "eval-" + maps_name.replace(" ", "-") + suffix


def _seed_range(text: str) -> range:
    try:
        start, stop = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP (integers), got {text!r}") from None
    if not 0 <= start < stop:
        raise argparse.ArgumentTypeError(f"need 0 <= START < STOP, got {text!r}")
    return range(start, stop)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lstc_jax.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True, metavar="DIR", help="a run folder")
    maps = p.add_mutually_exclusive_group()
    maps.add_argument("--maps", choices=("test", "train"), default="test",
                      help="the env's unseen test maps (default) or its training maps")
    maps.add_argument("--seeds", type=_seed_range, metavar="START:STOP",
                      help="SafeDrive only: the maps of these seeds instead")
    maps.add_argument("--scenario", metavar="NAME",
                      help="SafeDrive only: a named scenario family (in_ramp, sharp_left, "
                           "roundabout, intersection) on the test seeds")
    p.add_argument("--groups", type=_positive, default=30,
                   help="groups of episodes (30: the paper's 10, three times over)")
    p.add_argument("--episodes", type=_positive, default=20, help="episodes per group (20)")
    p.add_argument("--max-steps", type=_positive, default=1000, help="steps before an episode is cut")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the evaluation episodes")
    p.add_argument("--policy", choices=EVAL_POLICIES, default="mean",
                   help="act with the policy's clipped mean action (default), the mean of the "
                        "clipped action that training executes (expected), or sample as in "
                        "training")
    p.add_argument("--out", type=Path, help="folder for the Markdown/JSON table (default: DIR)")
    p.add_argument("--gif", type=Path, help="render one episode to this GIF")
    p.add_argument("--plot", type=Path, help="trajectory figure (PNG) of episodes on one map")
    p.add_argument("--plot-episodes", type=_positive, default=10)
    p.add_argument("--export-policy", type=Path, metavar="PATH", help="write the portable policy")
    p.add_argument("--skip-evaluation", action="store_true",
                   help="write no table: only the GIF, plot or export asked for (so an export "
                        "leaves the run's evaluation files as they are)")
    return p


def load_run(directory: Path):
    """(plan pieces, trainer, env spec, restored train state) of a run folder; ValueError if bad."""
    from lstc_jax.train import ENTRIES_ADDED_OVER_RELEASES, get_trainer, read_config
    from lstc_jax.trainer import run_keys

    if not ckpt.has_checkpoint(directory):
        raise ValueError(f"--checkpoint {directory}: no {ckpt.CHECKPOINT_NAME} there")
    static, hparams, run = read_config(directory)
    trainer, spec = get_trainer(static, run.env, run.train_maps)
    template = trainer.init(run_keys(run.seed)[0], hparams)
    state, _ = ckpt.load_checkpoint(directory, template,
                                    entries_from_template=ENTRIES_ADDED_OVER_RELEASES)
    return static, run, trainer, spec, state


def markdown_table(stats, title: str, groups: int, episodes: int) -> str:
    lines = [f"### {title}", "", f"{groups} groups x {episodes} episodes; "
             "mean ± std over groups.", "", "| metric | mean | std |", "|---|---|---|"]
    for key, label in METRICS:
        lines.append(f"| {label} | {stats[key]['mean']:.3f} | {stats[key]['std']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable()
    try:
        static, run, trainer, spec, state = load_run(args.checkpoint)
        if args.seeds is not None or args.scenario is not None:
            if not hasattr(spec.env, "make_params"):
                flag = "--seeds" if args.seeds is not None else "--scenario"
                raise ValueError(f"{flag} needs a SafeDrive env, the run used {run.env}")
            if args.scenario is not None:
                # The scenario's own env: its maps' row count and junction traffic.
                config = dataclasses.replace(spec.env.config, scenario=args.scenario,
                                             block_vocabulary="straight_curve", max_segments=None)
                spec = dataclasses.replace(spec, env=type(spec.env)(config))
            env_params = (spec.env.make_params(seeds=args.seeds) if args.seeds is not None
                          else spec.env.test_params)
            maps_name = (f"scenario {args.scenario}" if args.scenario is not None
                         else f"seeds {args.seeds.start}-{args.seeds.stop - 1}")
        else:
            env_params = spec.test_params if args.maps == "test" else spec.train_params
            maps_name = f"{args.maps} maps"
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    key = jax.random.key(args.seed)
    title = f"{static.algo} on {spec.name}, {maps_name}, {args.policy} policy"
    if not args.skip_evaluation:
        out = args.out or args.checkpoint
        out.mkdir(parents=True, exist_ok=True)
        results = trainer.evaluate(state.params, key, env_params, args.groups * args.episodes,
                                   args.max_steps, args.policy)
        stats = group_statistics(results, args.groups)
        table = markdown_table(stats, title, args.groups, args.episodes)
        print(table)
        stem = eval_file_stem(maps_name, args.policy)
        (out / f"{stem}.md").write_text(table)
        (out / f"{stem}.json").write_text(json.dumps({"title": title, "statistics": stats},
                                                     indent=2))
        print(f"wrote {out / (stem + '.md')}")

    shown = trainer.policy("mean" if args.policy == "sample" else args.policy)  # no key here

    def policy(_state, obs):
        return shown(state.params, obs[None])[0]

    if args.gif is not None or args.plot is not None:
        from envs.safedrive import media, trajectory_plot, viewer

        if args.gif is not None:
            frames = viewer.rollout_frames(spec.env, env_params, key, policy, steps=args.max_steps)
            print(f"wrote {media.save_gif(frames, args.gif)} ({len(frames)} frames)")
        if args.plot is not None:
            one_map = env_params.replace(
                maps=jax.tree_util.tree_map(lambda x: x[:1], env_params.maps))
            trajectories, crashes = [], []
            for k in jax.random.split(key, args.plot_episodes):
                states, tss = viewer.rollout(spec.env, one_map, k, policy, steps=args.max_steps)
                xy, crash = trajectory_plot.episode_points(states, tss)
                trajectories.append(xy)
                crashes.append(crash)
            road = viewer.pull_env(one_map.maps, 0)
            path = trajectory_plot.plot_trajectories(road, trajectories, crashes, args.plot, title=title)
            print(f"wrote {path}")
    if args.export_policy is not None:
        path = trainer.export_policy(args.export_policy, state.params,
                                     metadata={"algo": static.algo, "env": spec.name})
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
