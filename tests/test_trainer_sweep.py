"""``lstc_jax.sweep``: one jit(vmap) over seeds x values; a member equals the single run."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from lstc_jax.config import Hyperparams, RunConfig, StaticConfig
from lstc_jax.metrics_log import read_jsonl
from lstc_jax.sweep import main, run_sweep, sweep_members
from lstc_jax.train import get_trainer
from lstc_jax.trainer import iteration_key, run_keys

REPO = Path(__file__).resolve().parents[1]
STATIC = StaticConfig(algo="lstc", num_envs=16, rollout_length=16, num_epochs=2, num_minibatches=2)
RUN = RunConfig(env="probe:costly-shortcut", total_steps=4 * 256, eval_groups=2,
                eval_episodes_per_group=3, eval_max_steps=60)


def test_members_are_the_product_of_seeds_and_values():
    members = sweep_members([0, 1], {"cost_limit": [0.5, 1.0], "alpha_l": [0.01]})
    assert members == [
        {"seed": 0, "cost_limit": 0.5, "alpha_l": 0.01}, {"seed": 0, "cost_limit": 1.0, "alpha_l": 0.01},
        {"seed": 1, "cost_limit": 0.5, "alpha_l": 0.01}, {"seed": 1, "cost_limit": 1.0, "alpha_l": 0.01},
    ]


#: Four members, so that they split over 1, 2 or 4 devices.
MEMBERS = {"cost_limit": [0.5, 2.0], "learning_rate": [1e-3, 3e-4]}


@pytest.fixture(scope="module")
def one_device_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    summary = run_sweep(STATIC, RUN, sweep_members([3], MEMBERS), out, progress=False)
    return out, summary


def test_a_member_equals_the_single_run_with_its_seed_and_values(one_device_sweep):
    tmp_path, summary = one_device_sweep
    assert [row["member"] for row in summary] == [0, 1, 2, 3]
    for name in ("member_000.csv", "member_002.jsonl", "summary.csv", "summary.txt", "sweep.json"):
        assert (tmp_path / name).is_file()
    with open(tmp_path / "summary.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {"eval_success_rate_mean", "eval_episode_cost_mean", "final_episode_cost"} <= set(rows[0])

    trainer, _ = get_trainer(STATIC, RUN.env)
    init_key, loop_key = run_keys(3)
    state = trainer.init(init_key, Hyperparams(cost_limit=2.0, learning_rate=1e-3))
    single = []
    for i in range(4):
        state, metrics = trainer.iteration(state, iteration_key(loop_key, i))
        single.append(jax.device_get(metrics))
    swept = read_jsonl(tmp_path / "member_002.jsonl")  # cost limit 2.0, learning rate 1e-3
    other = read_jsonl(tmp_path / "member_000.jsonl")  # cost limit 0.5
    assert len(swept) == 4
    for key in ("policy_loss", "value_loss", "validation_loss", "lambda_l", "lambda_s",
                "cumulative_cost", "feasible_state_rate"):
        got = [row[key] for row in swept]
        want = [float(m[key]) for m in single]
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6, err_msg=key)
    # The other member really differs (its cost limit moves lambda_l differently).
    assert other[-1]["lambda_l"] != swept[-1]["lambda_l"]


@pytest.mark.slow  # a second compile of the vmapped trainer, in a process with 2 or 4 CPU devices
@pytest.mark.parametrize("devices", [2, 4])
def test_members_placed_across_devices_train_as_on_one(one_device_sweep, devices, tmp_path):
    one, _ = one_device_sweep
    flags = ["--env", RUN.env, "--algo", STATIC.algo, "--num-envs", str(STATIC.num_envs),
             "--rollout-length", str(STATIC.rollout_length), "--num-epochs",
             str(STATIC.num_epochs), "--num-minibatches", str(STATIC.num_minibatches),
             "--total-steps", str(RUN.total_steps), "--eval-groups", str(RUN.eval_groups),
             "--eval-episodes-per-group", str(RUN.eval_episodes_per_group), "--eval-max-steps",
             str(RUN.eval_max_steps), "--seeds", "3", "--cost-limit", "0.5", "2.0",
             "--learning-rate", "1e-3", "3e-4", "--devices", str(devices), "--out", str(tmp_path),
             "--no-progress"]
    result = subprocess.run([sys.executable, "-m", "lstc_jax.sweep", *flags], cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    # The CLI orders the members by the trainer's hyperparameter fields, so pair them by value.
    def files_by_member(out):
        members = json.loads((out / "sweep.json").read_text())["members"]
        return {tuple(sorted(m.items())): out / f"member_{i:03d}.jsonl" for i, m in enumerate(members)}

    on_one, on_many = files_by_member(one), files_by_member(tmp_path)
    assert sorted(on_one) == sorted(on_many) and len(on_one) == len(sweep_members([3], MEMBERS))
    for member, path in on_one.items():
        for a, b in zip(read_jsonl(path), read_jsonl(on_many[member]), strict=True):
            for key in ("policy_loss", "lambda_l", "cumulative_cost", "episode_cost"):
                np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-6, err_msg=key)


def test_bad_sweep_values_are_refused_before_compiling(tmp_path, capsys):
    args = ["--env", "probe:costly-shortcut", "--seeds", "0", "--learning-rate", "3e-4", "-1",
            "--out", str(tmp_path / "s"), "--no-progress"]
    assert main(args) == 2
    assert "learning_rate" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
