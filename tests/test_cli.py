from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mmtrack.cli import main

COMMANDS = ["track", "markers", "calibrate", "demo"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mmtrack.cli", *args], capture_output=True, text=True)


def test_help_lists_the_contract_commands() -> None:
    proc = run("--help")
    assert proc.returncode == 0
    for command in COMMANDS:
        assert command in proc.stdout


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_has_help(command: str) -> None:
    proc = run(command, "--help")
    assert proc.returncode == 0 and "usage" in proc.stdout


def test_missing_arguments_one_line_exit_2() -> None:
    proc = run("calibrate", "--left", "x")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_bad_input_file_one_line_exit_2(tmp_path: Path, capsys) -> None:
    status = main(["calibrate", "--left", str(tmp_path / "nothing"), "--right", str(tmp_path), "--board", "9x6",
                   "--square", "0.03", "--out", str(tmp_path / "rig.yaml")])
    err = capsys.readouterr().err
    assert status == 2
    assert str(tmp_path / "nothing") in err and "no such file" in err
    assert len(err.strip().splitlines()) == 1


def test_board_command_writes_png(tmp_path: Path) -> None:
    out = tmp_path / "board.png"
    proc = run("board", "--board", "9x6", "--square", "0.025", "--dpi", "200", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    import cv2

    image = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    # 10 x 7 squares of 25 mm plus 10 mm margins at 200 dpi
    assert abs(image.shape[1] - (10 * 0.025 + 0.02) * 200 / 0.0254) < 2
