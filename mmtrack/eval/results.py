"""The experiment's records: one system's estimates of one trial beside the truth, and a table row's trials."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmtrack.eval.metrics import quaternion_angles

SYSTEMS = ("apriltag", "paper", "mmtrack")


@dataclass
class TrialResult:
    """One trial, one system: its estimates beside the interpolated truth."""

    system: str
    frames: int
    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    truth_position: np.ndarray
    truth_quaternion: np.ndarray

    @property
    def detection_rate(self) -> float:
        return len(self.t) / max(self.frames, 1)

    @property
    def p_rmse(self) -> float:
        if len(self.t) == 0:
            return float("nan")
        return float(np.sqrt(np.mean(np.sum((self.position - self.truth_position) ** 2, axis=1))))


@dataclass
class Condition:
    """One row of a table: a scenario and its repetitions."""

    table: str
    key: dict
    scenario: str
    results: dict[str, list[TrialResult]] = field(default_factory=dict)
    clock_offsets: list[float] = field(default_factory=list)

    def row(self, system: str) -> dict:
        trials = self.results.get(system, [])
        frames = sum(r.frames for r in trials)
        detected = [r for r in trials if len(r.t)]
        out = {"system": system, **self.key, "detection_rate": sum(len(r.t) for r in trials) / max(frames, 1),
               "samples": sum(len(r.t) for r in trials)}
        if not detected:
            return out
        error = np.vstack([r.position - r.truth_position for r in detected]) * 100.0
        angles = np.concatenate([quaternion_angles(r.truth_quaternion, r.quaternion) for r in detected])
        out.update({
            "p_rmse_cm": 100.0 * float(np.mean([r.p_rmse for r in detected])),
            "x_cm": float(error[:, 0].mean()), "x_sd": float(error[:, 0].std()),
            "y_cm": float(error[:, 1].mean()), "y_sd": float(error[:, 1].std()),
            "z_cm": float(error[:, 2].mean()), "z_sd": float(error[:, 2].std()),
            "q_err": float(angles.mean()), "q_err_sd": float(angles.std()),
            "geodesic": float(2 * angles.mean()),
        })
        return out
