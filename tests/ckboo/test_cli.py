"""The one command line: subcommands, their help with the ranges they accept, bad usage."""

import subprocess
import sys

import pytest

from ckboo.cli import COMMANDS, compare, generate, main, train
from ckboo.core.instance import load_instance
from ckboo.data.generator import instance_set


def test_help_lists_every_subcommand(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("command", [c for c in COMMANDS if c != "train"])
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: ckboo {command}")


def test_help_states_the_ranges(capsys):
    for argv in (["compare", "--help"], ["generate", "--help"]):
        with pytest.raises(SystemExit):
            main(argv)
    out = capsys.readouterr().out
    assert "0 <= seed < 2^31" in out and "N >= 1" in out  # compare
    assert "2-1999" in out and "1-100000" in out  # generate


def test_train_names_its_trainers(capsys):
    assert train(["--help"]) == 0
    assert "dqn" in capsys.readouterr().out
    assert train(["nope"]) == 2
    assert "no trainer for 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["train", "dqn", "--help"])
    assert exc.value.code == 0
    assert "usage: ckboo train dqn" in capsys.readouterr().out


def test_unknown_command_and_bad_values_exit_2(capsys, tmp_path):
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err
    assert main([]) == 2
    assert compare(["--seed", "-1", "--out", str(tmp_path)]) == 2
    assert "--seed must be" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        generate(["--set", "validation", "--out", str(tmp_path), "--nodes", "1"])
    assert exc.value.code == 2
    assert "outside [2, 1999]" in capsys.readouterr().err


def test_generate_writes_the_shipped_set_bit_for_bit(tmp_path):
    assert generate(["--set", "validation", "--out", str(tmp_path), "--size", "2"]) == 0
    shipped = instance_set("validation", size=2)
    for inst in shipped:
        assert load_instance(tmp_path / f"{inst.name}.json").to_dict() == inst.to_dict()


def test_python_dash_m_ckboo_is_the_same_command():
    done = subprocess.run([sys.executable, "-m", "ckboo", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and "commands:" in done.stdout
