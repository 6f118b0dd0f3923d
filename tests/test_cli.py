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


def _one_line_error(capsys, argv: list[str], expected: str) -> None:
    assert main(argv) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and expected in error[0], error


@pytest.mark.parametrize("mangle, expected", [
    (lambda text: text[: len(text) // 2], "malformed OpenCV matrix"),                       # cut off
    (lambda text: text.replace("data: [", "data: [ 1.2.3,", 1), "not a readable OpenCV FileStorage"),
    (lambda text: text.replace("rows: 3", "rows: 300000", 1), "malformed OpenCV matrix"),   # 51 GB, once
    (lambda text: text.replace("cols:", "cols", 1), "not a readable OpenCV FileStorage"),     # a typo
])
def test_a_malformed_opencv_rig_file_is_one_line(tmp_path: Path, capsys, mangle, expected) -> None:
    from mmtrack.io.rig_files import save_opencv_storage
    from mmtrack.sim.testbed import paper_rig

    save_opencv_storage(paper_rig(), tmp_path / "good.yml")
    bad = tmp_path / "rig.yml"
    bad.write_text(mangle((tmp_path / "good.yml").read_text()))
    _one_line_error(capsys, ["markers", "--rig", str(bad), "--left", str(tmp_path), "--right", str(tmp_path),
                             "--out", str(tmp_path / "m.csv")], f"{bad}: {expected}")


def test_other_hostile_input_is_one_line(tmp_path: Path, capsys) -> None:
    bodies = tmp_path / "bodies.yaml"
    bodies.write_text("bodies:\n  - {name: p, id: 1, marker_diameter: 0.03, normal: up,\n"
                      "     markers: [[0, 0, 0], [0.1, 0, 0], [0, 0.12, 0]]}\n")
    from mmtrack.bodies import load_bodies
    from mmtrack.errors import InputFileError

    with pytest.raises(InputFileError, match=r"bodies\[0\].normal must be a non-zero \[x, y, z\], got 'up'"):
        load_bodies(bodies)
    binary = tmp_path / "poses.csv"
    binary.write_bytes(bytes(range(256)) * 8)
    _one_line_error(capsys, ["eval", str(binary), "--truth", str(binary)], "not a text file")
    _one_line_error(capsys, ["board", "--board", "9x6", "--square", "nan", "--out", str(tmp_path / "b.png")],
                    "--square must be a positive finite number")
    existing = tmp_path / "exists.txt"
    existing.write_text("x")
    _one_line_error(capsys, ["sim", "demo", "--out", str(existing)], "exists and is not a folder")


def test_the_version_comes_from_the_installed_distribution(capsys) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"mmtrack {version('mmtrack')}"


def test_the_demo_the_readme_runs_tracks_every_frame_and_the_smoother_helps(capsys) -> None:
    """`mmtrack demo` (the README's main job): every frame tracked per frame, filtered and smoothed; on its smooth
    motion each filter in turn has less error than the last, and the covariances are of the right size."""
    import re

    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"(\d+)/(\d+) frames\s+position RMSE\s+([\d.]+) mm", out)
    assert len(rows) == 3 and all(done == total for done, total, _ in rows), out
    per_frame, filtered, smoothed = (float(rmse) for _, _, rmse in rows)
    assert smoothed < filtered < per_frame
    for nees in re.findall(r"mean NEES\s+([\d.]+)", out):  # 6 for an honest covariance (6 dof)
        assert 2.0 <= float(nees) <= 12.0


def test_a_missing_extra_is_named_in_one_line(monkeypatch, capsys) -> None:
    """Without the [eval] extra, the AprilTag baseline says what to install instead of an ImportError."""
    import sys

    monkeypatch.setitem(sys.modules, "pupil_apriltags", None)  # an import of it now fails
    monkeypatch.delitem(sys.modules, "mmtrack.eval.apriltag", raising=False)
    from mmtrack.errors import MmtrackError

    with pytest.raises(MmtrackError, match=r"the AprilTag baseline needs the 'pupil_apriltags' package: "
                                           r"pip install 'mmtrack\[eval\]'"):
        import mmtrack.eval.apriltag  # noqa: F401
    monkeypatch.delitem(sys.modules, "mmtrack.eval.apriltag", raising=False)
