"""``python -m lstc_jax.train`` end to end: files written, resume == uninterrupted, Ctrl-C, NaN.

The probe env keeps these fast; the same run on SafeDrive-v0 is the slow test at the bottom (it
skips until the simulator is importable).
"""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from lstc_jax import checkpoint as ckpt
from lstc_jax.metrics_log import read_jsonl
from lstc_jax.train import main

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--env", "probe:costly-shortcut", "--algo", "lstc", "--num-envs", "16",
         "--rollout-length", "16", "--num-epochs", "2", "--num-minibatches", "2",
         "--eval-groups", "2", "--eval-episodes-per-group", "3", "--eval-max-steps", "60",
         "--no-progress"]
BATCH = 16 * 16
TIMING = {"iteration_s", "steps_per_s", "wall_s"}


def training_rows(directory):
    return [{k: v for k, v in row.items() if k not in TIMING}
            for row in read_jsonl(directory / "metrics.jsonl")]


def same_rows(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key in x:
            assert (x[key] == y[key]) or (np.isnan(x[key]) and np.isnan(y[key])), (x["iteration"], key)


def checkpoint_payload(directory):
    from flax import serialization

    return serialization.msgpack_restore((directory / ckpt.CHECKPOINT_NAME).read_bytes())


def checkpoint_arrays(directory):
    payload = checkpoint_payload(directory)
    return jax.tree_util.tree_leaves(payload["state"]), payload["meta"]


def checkpoint_state(directory):
    return checkpoint_payload(directory)["state"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "full"
    assert main(SMALL + ["--total-steps", str(12 * BATCH), "--out", str(out)]) == 0
    return out


def test_run_writes_metrics_checkpoint_and_evaluation(uninterrupted):
    out = uninterrupted
    rows = read_jsonl(out / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == list(range(1, 13))
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for column in ("episode_reward", "success_rate", "episode_cost", "feasible_state_rate",
                   "cumulative_cost", "lambda_s", "lambda_l", "steps_per_s"):
        assert column in header
    assert len((out / "metrics.csv").read_text().splitlines()) == 13
    _, meta = checkpoint_arrays(out)
    assert meta["iteration"] == 12
    stats = json.loads((out / "eval.json").read_text())["statistics"]
    assert set(stats) >= {"success_rate", "episode_cost", "episode_reward"}
    table = (out / "eval.txt").read_text()
    assert "2 groups x 3 episodes" in table and "success rate" in table
    config = json.loads((out / "config.json").read_text())
    assert config["static"]["algo"] == "lstc" and config["run"]["total_steps"] == 12 * BATCH


def test_resume_reproduces_the_uninterrupted_run(uninterrupted, tmp_path):
    out = tmp_path / "resumed"
    common = SMALL + ["--checkpoint-every", "3"]
    assert main(common + ["--total-steps", str(5 * BATCH), "--out", str(out)]) == 0
    # The run stopped at iteration 5 with its last checkpoint at 3: rows 4-5 must be dropped
    # and recomputed on resume.
    (out / ckpt.CHECKPOINT_NAME).unlink()
    assert main(common + ["--total-steps", str(3 * BATCH), "--out", str(tmp_path / "scratch")]) == 0
    (tmp_path / "scratch" / ckpt.CHECKPOINT_NAME).rename(out / ckpt.CHECKPOINT_NAME)
    assert len(read_jsonl(out / "metrics.jsonl")) == 5
    assert main(["--resume", str(out), "--total-steps", str(12 * BATCH), "--no-progress"]) == 0
    same_rows(training_rows(out), training_rows(uninterrupted))
    leaves_a, _ = checkpoint_arrays(out)
    leaves_b, _ = checkpoint_arrays(uninterrupted)
    for a, b in zip(leaves_a, leaves_b):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (out / "eval.json").read_text() == (uninterrupted / "eval.json").read_text()


def test_resume_refuses_another_configuration(uninterrupted, capsys):
    assert main(["--resume", str(uninterrupted), "--learning-rate", "0.001", "--no-progress"]) == 2
    assert "--learning-rate" in capsys.readouterr().err


def test_a_run_folder_from_before_a_new_hyperparameter_keeps_the_value_it_was_trained_with(
        uninterrupted, tmp_path):
    """A config.json written before ``exit_cost_scale`` existed reads back with the exit cost
    its run used (1), not today's default (10), so it resumes and evaluates as trained."""
    import shutil

    from lstc_jax.config import Hyperparams
    from lstc_jax.train import read_config

    old = tmp_path / "old-run"
    shutil.copytree(uninterrupted, old)
    data = json.loads((old / "config.json").read_text())
    del data["hparams"]["exit_cost_scale"]
    (old / "config.json").write_text(json.dumps(data))
    assert Hyperparams().exit_cost_scale == 10.0
    assert float(read_config(old)[1].exit_cost_scale) == 1.0
    assert float(read_config(uninterrupted)[1].exit_cost_scale) == 10.0


def test_bad_flags_stop_before_compiling(tmp_path, capsys):
    cases = [
        (["--learning-rate", "-1"], "learning_rate"),
        (["--num-minibatches", "7"], "num_minibatches"),
        (["--window-length", "0"], "window_length"),
        (["--gamma", "1.5"], "gamma"),
        (["--env", "probe:nope"], "probe"),
        (["--train-maps", "101"], "train_maps"),
        (["--train-maps", "5"], "SafeDrive envs only"),
    ]
    for flags, name in cases:
        args = SMALL + ["--total-steps", "256", "--out", str(tmp_path / "x")] + flags
        assert main(args) == 2
        assert name in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--algo", "sac"])
    assert not (tmp_path / "x").exists()


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    out = tmp_path / "nan"
    # probe:nan-reward pays NaN from an episode's 20th step on: iteration 3 of 8-step rollouts.
    args = ["--env", "probe:nan-reward", "--algo", "ppo", "--num-envs", "4", "--rollout-length",
            "8", "--num-epochs", "1", "--num-minibatches", "1", "--total-steps", "400",
            "--checkpoint-every", "1", "--eval-groups", "0", "--no-progress", "--out", str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "non-finite" in err and "iteration 3" in err
    _, meta = checkpoint_arrays(out)
    assert meta["iteration"] == 2
    state = checkpoint_state(out)
    # Hyperparams may hold +inf on purpose (lambda_max's default); everything learned must be finite.
    learned = {k: v for k, v in state.items() if k != "hparams"}
    floats = [np.asarray(x) for x in jax.tree_util.tree_leaves(learned) if np.asarray(x).dtype.kind == "f"]
    assert floats and all(np.all(np.isfinite(x)) for x in floats)
    assert not any(np.any(np.isnan(np.asarray(x))) for x in jax.tree_util.tree_leaves(state["hparams"]))
    assert [r["iteration"] for r in read_jsonl(out / "metrics.jsonl")] == [1, 2]


def test_ctrl_c_saves_a_checkpoint_that_resumes_exactly(tmp_path):
    out = tmp_path / "interrupted"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # A shell without job control starts background jobs with SIGINT ignored, and a child
    # inherits that (Python then installs no KeyboardInterrupt handler): the child installs it.
    child = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             "sys.argv[0] = 'lstc_jax.train'; runpy.run_module('lstc_jax.train', run_name='__main__')")
    process = subprocess.Popen(
        [sys.executable, "-c", child, *SMALL, "--total-steps", str(10**7),
         "--checkpoint-every", "1000000", "--out", str(out)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and process.poll() is None:
        if len(read_jsonl(out / "metrics.jsonl")) >= 2:
            break
        time.sleep(0.1)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    assert "interrupted after iteration" in err
    _, meta = checkpoint_arrays(out)
    done = meta["iteration"]
    assert done >= 2
    # Continue two more iterations; compare with an uninterrupted run of the same length.
    total = str((done + 2) * BATCH)
    assert main(["--resume", str(out), "--total-steps", total, "--no-progress"]) == 0
    reference = tmp_path / "reference"
    assert main(SMALL + ["--total-steps", total, "--out", str(reference)]) == 0
    same_rows(training_rows(out), training_rows(reference))
    for a, b in zip(checkpoint_arrays(out)[0], checkpoint_arrays(reference)[0]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


#: A child that runs ``lstc_jax.train`` and SIGKILLs itself at one chosen moment: ``row K``
#: right after iteration K's metrics row, ``writing K`` halfway through writing the K-th
#: checkpoint's temporary file, ``rotated K`` right after the K-th save moved the newest
#: checkpoint aside and before it wrote the new one.
KILL_CHILD = """
import os, signal, sys, runpy
from lstc_jax import checkpoint as ckpt, metrics_log
moment, k = sys.argv[1], int(sys.argv[2])
saves = [0]
die = lambda: os.kill(os.getpid(), signal.SIGKILL)
if moment == "row":
    write = metrics_log.MetricsLog.write
    def patched(self, row):
        write(self, row)
        if row["iteration"] == k:
            die()
    metrics_log.MetricsLog.write = patched
else:
    atomic = ckpt.atomic_write_bytes
    def patched(path, data):
        saves[0] += path.name == ckpt.CHECKPOINT_NAME
        if path.name == ckpt.CHECKPOINT_NAME and saves[0] == k:
            if moment == "rotated":
                die()
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            tmp.write_bytes(data[: len(data) // 2])
            die()
        atomic(path, data)
    ckpt.atomic_write_bytes = patched
sys.argv = ["lstc_jax.train", *sys.argv[3:]]
runpy.run_module("lstc_jax.train", run_name="__main__")
"""


def test_kill_9_never_leaves_a_checkpoint_that_fails_to_load(uninterrupted, tmp_path):
    """SIGKILL at three chosen moments of an 8-iteration run that checkpoints every 2 (during a
    checkpoint write among them): the run folder always holds a loadable checkpoint, and
    ``--resume`` finishes the run with the uninterrupted run's numbers."""
    moments = {("row", 3): 2, ("writing", 2): 2, ("rotated", 3): 4}  # -> iteration resumed from
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    children = {}
    for (moment, k) in moments:
        out = tmp_path / f"{moment}-{k}"
        children[moment, k] = (out, subprocess.Popen(
            [sys.executable, "-c", KILL_CHILD, moment, str(k), *SMALL, "--checkpoint-every", "2",
             "--total-steps", str(8 * BATCH), "--out", str(out)],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    for (moment, k), (out, child) in children.items():
        _, err = child.communicate(timeout=600)
        assert child.returncode == -signal.SIGKILL, (moment, k, err[-2000:])
        assert ckpt.read_payload(out, quiet=True)["meta"]["iteration"] == moments[moment, k]
        assert main(["--resume", str(out), "--no-progress"]) == 0
        same_rows(training_rows(out), training_rows(uninterrupted)[:8])


def close_rows(a, b, rtol):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key in x:
            np.testing.assert_allclose(x[key], y[key], rtol=rtol, atol=1e-5,
                                       err_msg=f"iteration {x['iteration']}, {key}")


def test_a_run_on_two_devices_equals_one_device_and_resumes_on_one(uninterrupted, tmp_path):
    """The env batch split over 2 XLA host devices computes the one-device run's numbers (up to
    the order of the cross-device sums), and its checkpoint continues on one device."""
    out = tmp_path / "two-devices"
    result = subprocess.run(
        [sys.executable, "-m", "lstc_jax.train", *SMALL, "--devices", "2",
         "--total-steps", str(6 * BATCH), "--out", str(out)],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
        timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    close_rows(training_rows(out), training_rows(uninterrupted)[:6], rtol=1e-4)
    assert main(["--resume", str(out), "--total-steps", str(12 * BATCH), "--no-progress"]) == 0
    close_rows(training_rows(out), training_rows(uninterrupted), rtol=1e-3)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_processes_train_as_one_and_the_run_resumes_in_one(uninterrupted, tmp_path):
    """Two processes on localhost joined by ``jax.distributed`` (gloo collectives on the CPU),
    8 envs each, compute the one-process 16-env run's numbers; only process 0 writes; the
    checkpoint continues in one process."""
    out = tmp_path / "two-processes"
    command = [sys.executable, "-m", "lstc_jax.train", *SMALL, "--total-steps", str(4 * BATCH),
               "--out", str(out), "--coordinator-address", f"127.0.0.1:{_free_port()}",
               "--num-processes", "2", "--process-id"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    processes = [subprocess.Popen(command + [str(i)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for i in range(2)]
    outputs = [p.communicate(timeout=600) for p in processes]
    for process, (_, err) in zip(processes, outputs):
        assert process.returncode == 0, err[-2000:]
    assert "Evaluation of lstc" in outputs[0][0] and "Evaluation" not in outputs[1][0]
    assert sorted(p.name for p in out.iterdir()) == [
        "checkpoint.msgpack", "config.json", "eval.json", "eval.txt", "metrics.csv",
        "metrics.jsonl"]
    close_rows(training_rows(out), training_rows(uninterrupted)[:4], rtol=1e-4)
    assert main(["--resume", str(out), "--total-steps", str(6 * BATCH), "--no-progress"]) == 0
    close_rows(training_rows(out), training_rows(uninterrupted)[:6], rtol=1e-3)


def test_process_flags_are_checked_before_compiling(capsys):
    for flags, message in (
            (["--num-processes", "2", "--process-id", "0", "--out", "x"], "--coordinator-address"),
            (["--num-processes", "2", "--coordinator-address", "127.0.0.1:1", "--process-id", "2",
              "--out", "x"], r"--process-id must be in \[0, 1\]"),
            (["--num-processes", "2", "--coordinator-address", "127.0.0.1:1", "--process-id", "1"],
             "--out is required")):
        assert main(SMALL + flags) == 2
        assert re.search(message, capsys.readouterr().err), flags


def test_process_settings_fall_back_on_jax_environment_variables(monkeypatch):
    from lstc_jax.train import process_settings

    assert process_settings({}) is None
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    with pytest.raises(ValueError, match="JAX_COORDINATOR_ADDRESS"):
        process_settings({"out": "x"})
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "hostA:12355")
    assert process_settings({"out": "x"}) == ("hostA:12355", 2, 1)
    assert process_settings({"out": "x", "process_id": 0}) == ("hostA:12355", 2, 0)
    monkeypatch.setenv("JAX_PROCESS_ID", "one")
    with pytest.raises(ValueError, match="JAX_PROCESS_ID must be an integer"):
        process_settings({"out": "x"})


def test_devices_must_split_the_envs_evenly():
    result = subprocess.run(
        [sys.executable, "-m", "lstc_jax.train", *SMALL, "--devices", "3", "--out", "unused"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
        timeout=120)
    assert result.returncode == 2
    assert "--num-envs 16 must be a multiple of --devices 3" in result.stderr
    assert not (REPO / "unused").exists()


def test_importing_the_tools_leaves_jax_unstarted():
    """``--devices`` sets up CPU devices after the imports: no module may start JAX's backend at
    import (a jnp array made at module level does)."""
    code = ("import lstc_jax.train, lstc_jax.sweep, lstc_jax.evaluate, envs.adapters.gymnasium; "
            "from jax._src import xla_bridge; assert not xla_bridge.backends_are_initialized()")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


def test_help_lists_every_flag():
    result = subprocess.run([sys.executable, "-m", "lstc_jax.train", "--help"], cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0
    for flag in ("--algo", "--total-steps", "--num-envs", "--seed", "--cost-limit", "--out",
                 "--resume", "--devices", "--learning-rate", "--lambda-s-init", "--alpha-l", "--window-length"):
        assert flag in result.stdout


def test_train_maps_sizes_the_training_bank_only():
    from lstc_jax.env_factory import make_env

    default, three = make_env("SafeDrive-v0"), make_env("SafeDrive-v0", 3)
    assert default.train_params.maps.length.shape[0] == 20
    assert three.train_params.maps.length.shape[0] == 3
    assert three.env.config.num_train_maps == 3
    # the same seeds give the same maps, and the unseen test bank does not move
    for a, b in zip(jax.tree_util.tree_leaves(three.train_params.maps),
                    jax.tree_util.tree_leaves(default.train_params.maps)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:3])
    for a, b in zip(jax.tree_util.tree_leaves(three.test_params),
                    jax.tree_util.tree_leaves(default.test_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_safedrive_short_run_end_to_end(tmp_path):
    from lstc_jax.env_factory import make_env

    try:
        make_env("SafeDrive-v0")
    except Exception as error:  # the simulator is being written in parallel
        pytest.skip(f"SafeDrive-v0 not available yet: {error}")
    out = tmp_path / "safedrive"
    args = ["--num-envs", "64", "--rollout-length", "20", "--num-minibatches", "4",
            "--num-epochs", "2", "--total-steps", str(3 * 64 * 20), "--eval-groups", "2",
            "--eval-episodes-per-group", "2", "--eval-max-steps", "50", "--no-progress",
            "--out", str(out)]
    assert main(args) == 0
    assert len(read_jsonl(out / "metrics.jsonl")) == 3
    assert (out / "eval.txt").is_file() and ckpt.has_checkpoint(out)
