"""Tables I–IV of the experiment as the paper prints them, each cell beside the paper's own figure."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from mmtrack.eval.results import Condition
from mmtrack.sim.record import MOCAP_CLOCK_OFFSET

PAPER_TABLES = Path(__file__).resolve().parents[1] / "data" / "paper_tables.csv"


def read_paper_tables(path: Path = PAPER_TABLES) -> list[dict]:
    with path.open(encoding="utf-8") as handle:
        lines = [line for line in handle if not line.startswith("#")]
    return list(csv.DictReader(lines))


def _paper_row(paper: list[dict], table: str, system: str, key: dict) -> dict | None:
    for row in paper:
        if row["table"] != table or row["system"] != system:
            continue
        if table in ("I", "II"):
            # the paper rounds the distances to one decimal (1.34 -> 1.3)
            if abs(float(row["d_m"]) - key["d_m"]) < 0.06 and abs(float(row["a_rad"]) - key["a_rad"]) < 1e-6:
                return row
        elif float(row["vel"]) == float(key["vel"]):
            return row
    return None


def _cell(value: float | None, paper: str | None, digits: int = 2, spread: float | None = None,
          paper_spread: str | None = None) -> str:
    if value is None or not np.isfinite(value):
        ours = "n/a"
    else:
        ours = f"{value:.{digits}f}" + (f" ± {spread:.{digits}f}" if spread is not None else "")
    theirs = "—" if not paper else paper + (f" ± {paper_spread}" if paper_spread else "")
    return f"{ours} ({theirs})"


def _detected(row: dict) -> bool:
    return "p_rmse_cm" in row


def write_tables(rows: list[Condition], out: Path) -> None:
    paper = read_paper_tables()
    markdown = ["# Tables I–IV regenerated in simulation",
                "",
                "Each cell: **ours** (the paper's figure). Positions in cm, angles in rad; x, y, z are the mean error",
                "± its standard deviation; q_err is the paper's mean arccos|q1·q2| (half the rotation angle).",
                "Where a system detected nothing the cell says so with its detection rate.", ""]
    csv_rows = []
    specs = [("I", "static", "apriltag", "Table I — AprilTag, static trials"),
             ("II", "static", "mmtrack", "Table II — Mobile MoCap (mmtrack), static trials"),
             ("II-p", "static", "paper", "Table II-p — the paper's own pipeline re-implemented, static trials")]
    for label, kind, system, title in specs:
        paper_system = "apriltag" if system == "apriltag" else "mobile_mocap"
        paper_table = "I" if system == "apriltag" else "II"
        markdown += [f"## {title}", "", "| d (m) | a (rad) | p_rmse (cm) | x (cm) | y (cm) | z (cm) | q_err (rad) |"
                     " detected |", "|---|---|---|---|---|---|---|---|"]
        for condition in (c for c in rows if c.table == kind):
            row = condition.row(system)
            ref = _paper_row(paper, paper_table, paper_system, condition.key) or {}
            csv_rows.append({"table": label, **row, **{f"paper_{k}": v for k, v in ref.items()
                                                       if k not in ("table", "system", "d_m", "a_rad", "vel")}})
            rate = f"{100 * row['detection_rate']:.0f} %"
            if not _detected(row):
                markdown.append(f"| {condition.key['d_m']} | {condition.key['a_rad']} | not detected "
                                f"({ref.get('p_rmse_cm', '—')}) | | | | | {rate} |")
                continue
            axes = [_cell(row[f"{a}_cm"], ref.get(f"{a}_cm"), spread=row[f"{a}_sd"], paper_spread=ref.get(f"{a}_sd"))
                    for a in "xyz"]
            markdown.append(f"| {condition.key['d_m']} | {condition.key['a_rad']} | "
                            f"{_cell(row['p_rmse_cm'], ref.get('p_rmse_cm'))} | {' | '.join(axes)} | "
                            f"{_cell(row['q_err'], ref.get('q_err'), digits=3)} | {rate} |")
        markdown.append("")
    for label, kind, unit in (("III", "angular", "a_vel (rad/s)"), ("IV", "linear", "l_vel (cm/s)")):
        title = "Dynamic angular velocity trials" if kind == "angular" else "Dynamic linear velocity trials"
        header = (f"| {unit} | AprilTag p_rmse (cm) | AprilTag q_err (rad) | mmtrack p_rmse (cm) | mmtrack q_err (rad) "
                  "| paper pipeline p_rmse (cm) | paper pipeline q_err (rad) | detected (AprilTag / mmtrack / paper) "
                  "| clock offset found (ms) |")
        markdown += [f"## Table {label} — {title}", "", header, "|---|---|---|---|---|---|---|---|---|"]
        for condition in (c for c in rows if c.table == kind):
            cells, rates = [], []
            for system in ("apriltag", "mmtrack", "paper"):
                row = condition.row(system)
                paper_system = "apriltag" if system == "apriltag" else "mobile_mocap"
                ref = _paper_row(paper, label, paper_system, condition.key) or {}
                if system == "paper":
                    ref = {}  # the paper's figures are its own system's: compared under mmtrack
                csv_rows.append({"table": label, **row, **{f"paper_{k}": v for k, v in ref.items()
                                                           if k not in ("table", "system", "d_m", "a_rad", "vel")}})
                rates.append(f"{100 * row['detection_rate']:.0f} %")
                if not _detected(row):
                    cells += [f"not detected ({ref.get('p_rmse_cm', '—')})", f"— ({ref.get('q_err', '—')})"]
                    continue
                cells += [_cell(row["p_rmse_cm"], ref.get("p_rmse_cm")),
                          _cell(row["q_err"], ref.get("q_err"), digits=3, spread=row["q_err_sd"],
                                paper_spread=ref.get("q_err_sd"))]
            offsets = 1e3 * np.array(condition.clock_offsets)
            markdown.append(f"| {condition.key['vel']} | " + " | ".join(cells) + f" | {' / '.join(rates)} | "
                            f"{offsets.mean():.1f} (true {1e3 * MOCAP_CLOCK_OFFSET:.0f}) |")
        markdown.append("")
    (out / "tables.md").write_text("\n".join(markdown), encoding="utf-8")
    columns = sorted({k for r in csv_rows for k in r}, key=lambda k: (k != "table", k != "system", k))
    with (out / "tables.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(csv_rows)
