import subprocess
import sys

import pytest

from dscrl.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_unknown_command_exits_with_2():
    with pytest.raises(SystemExit) as info:
        main(["fly"])
    assert info.value.code == 2


@pytest.mark.parametrize("command", ["train", "eval", "plot"])
def test_each_command_explains_its_options(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    assert "usage: dscrl " + command in capsys.readouterr().out


def test_console_entry_point_exits_zero_on_success():
    # `python -m dscrl --help` goes through the same main() the console script calls
    done = subprocess.run([sys.executable, "-m", "dscrl", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "quickstart" in done.stdout


def test_quickstart_refuses_an_unknown_shipped_robot_before_training():
    with pytest.raises(SystemExit, match="unknown robot 'roomba'"):
        main(["quickstart", "--shipped-robots", "roomba"])


def test_plot_names_a_missing_run_and_the_scalars_a_run_logs(tmp_path):
    with pytest.raises(SystemExit, match="is not a run folder"):
        main(["plot", str(tmp_path / "absent")])
    train = tmp_path / "run" / "logs" / "scalars" / "train"
    train.mkdir(parents=True)
    (train / "reward_h.csv").write_text("0,1.0\n")
    with pytest.raises(SystemExit, match=r"no logged 'train/success_rate'.*it logs train/reward_h"):
        main(["plot", str(tmp_path / "run")])


def test_plot_draws_two_sweeps_runs_of_one_seed_as_two_curves(tmp_path, monkeypatch):
    drawn = {}
    monkeypatch.setattr("dscrl.plots.plot_training_curves",
                        lambda runs, scalar, out, title=None: drawn.update(runs) or out)
    runs = []
    for sweep in ("a", "b"):
        run = tmp_path / sweep / "rs" / "seed0"
        (run / "logs" / "scalars" / "train").mkdir(parents=True)
        (run / "logs" / "scalars" / "train" / "success_rate.csv").write_text("0,0.5\n")
        runs.append(str(run))
    main(["plot", *runs, "--out", str(tmp_path / "curves.png")])
    assert sorted(drawn) == ["a/rs/seed0", "b/rs/seed0"]
    with pytest.raises(SystemExit, match="given twice"):
        main(["plot", runs[0], runs[0]])
    with pytest.raises(SystemExit, match="given twice"):  # one folder by two spellings
        main(["plot", runs[0], runs[0] + "/../seed0"])
    main(["plot", *runs, "--labels", "A", "B", "--out", str(tmp_path / "curves.png")])
    assert "A" in drawn and "B" in drawn
    with pytest.raises(SystemExit, match="one distinct label per run"):
        main(["plot", *runs, "--labels", "A"])
