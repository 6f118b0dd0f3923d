"""Frame-to-frame identity of individual markers: one 3-D constant-velocity Kalman filter each.

State ``x = [p, v]`` (6,), ``F = [[I, dt I], [0, I]]``, measurement ``H = [I 0]``
of the triangulated position with its noise ``R``; white acceleration of
spectral density q gives ``Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]``.
Each frame, points are assigned to predictions by the Mahalanobis distance
(``linear_sum_assignment``); a point with no prediction within the gate starts
a new marker, a marker unseen for ``max_missed`` frames ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment


@dataclass
class _Track:
    id: int
    filter: KalmanFilter
    missed: int = 0


class MarkerTracker:
    """Give triangulated points persistent marker ids across frames."""

    def __init__(self, process_noise: float = 5.0, measurement_sigma: float = 0.002, gate_m: float = 0.05,
                 max_missed: int = 5) -> None:
        self.q = process_noise**2
        self.r = measurement_sigma**2
        self.gate = gate_m
        self.max_missed = max_missed
        self.tracks: list[_Track] = []
        self.next_id = 0
        self.t: float | None = None

    def _new(self, point: np.ndarray) -> _Track:
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = np.concatenate([point, np.zeros(3)])
        kf.P = np.diag([self.r] * 3 + [1.0] * 3)
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        kf.R = np.eye(3) * self.r
        track = _Track(self.next_id, kf)
        self.next_id += 1
        return track

    def update(self, points: np.ndarray, t: float) -> np.ndarray:
        """Assign ids to (N, 3) points at time t; returns (N,) ids."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dt = 0.0 if self.t is None else max(t - self.t, 1e-6)
        self.t = t
        for track in self.tracks:
            kf = track.filter
            kf.F = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
            kf.Q = self.q * np.block([[dt**3 / 3 * np.eye(3), dt**2 / 2 * np.eye(3)],
                                      [dt**2 / 2 * np.eye(3), dt * np.eye(3)]])
            kf.predict()
        ids = np.full(len(points), -1, dtype=int)
        if self.tracks and len(points):
            cost = np.full((len(self.tracks), len(points)), 1e6)
            for i, track in enumerate(self.tracks):
                kf = track.filter
                S = kf.H @ kf.P @ kf.H.T + kf.R
                innovation = points - kf.x[:3]
                distance = np.linalg.norm(innovation, axis=1)
                mahalanobis = np.einsum("ni,ij,nj->n", innovation, np.linalg.inv(S), innovation)
                cost[i] = np.where(distance <= self.gate, mahalanobis, 1e6)
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] < 1e6:
                    self.tracks[i].filter.update(points[j])
                    self.tracks[i].missed = -1
                    ids[j] = self.tracks[i].id
        for track in self.tracks:
            track.missed += 1
        self.tracks = [tr for tr in self.tracks if tr.missed <= self.max_missed]
        for j in np.flatnonzero(ids < 0):
            track = self._new(points[j])
            self.tracks.append(track)
            ids[j] = track.id
        return ids
