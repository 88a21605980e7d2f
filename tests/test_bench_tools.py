"""The benchmark scripts' command lines (no benchmark runs here: speed is claimed from
``experiments/``, never from tests)."""
import pytest

from experiments import bench_metadrive


@pytest.mark.parametrize("argv, flag", [(["--processes", "0"], "--processes"),
                                        (["--processes", "1", "-2"], "--processes"),
                                        (["--steps", "0"], "--steps"),
                                        (["--warmup", "-1"], "--warmup")])
def test_bench_metadrive_names_the_bad_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as exit_info:
        bench_metadrive.parse_args(argv)
    assert exit_info.value.code == 2
    assert f"{flag} must" in capsys.readouterr().err


def test_bench_metadrive_defaults_measure_one_and_two_processes():
    args = bench_metadrive.parse_args([])
    assert args.processes == [1, 2] and args.steps == 5000 and args.warmup == 200


@pytest.mark.parametrize("argv, flag", [(["--num-envs", "0"], "--num-envs"),
                                        (["--repeats", "0"], "--repeats"),
                                        (["--chunks", "-1"], "--chunks"),
                                        (["--num-envs", "8", "--slots", "4", "9"], "--slots")])
def test_bench_refresh_names_the_bad_flag_before_building_an_env(argv, flag, capsys):
    from experiments import bench_refresh

    with pytest.raises(SystemExit) as exit_info:
        bench_refresh.main(argv)
    assert exit_info.value.code == 2
    assert flag in capsys.readouterr().err
