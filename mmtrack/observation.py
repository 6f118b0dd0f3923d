"""One body's markers as seen in one frame: what identification and association hand the pose solvers.

A detection measures where a marker's *image* lies, which differs from where
the rig model projects the marker's *centre* in two ways the solvers must not
see: the centroid of an oblique disc (or an off-axis sphere) is not its
projected centre (``mmtrack/marker_image.py``), and a real calibration leaves
the right camera's rows off by a residual the matcher learns. A
:class:`BodyObservation` keeps the raw detections with both corrections, and
:meth:`BodyObservation.centres` gives the measurements of projected centres
that the per-frame pose and the factor graph fit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from mmtrack import camera_kernels
from mmtrack.bodies import BodyModel
from mmtrack.marker_image import OUTLINE_POINTS, image_centroid_shift
from mmtrack.match import LinearRowOffset
from mmtrack.pose import PoseFit, StereoObservations, fit_pose, gauss_newton
from mmtrack.records import fast_init
from mmtrack.rig import StereoRig

#: where the detector should see each of a body's markers in one camera: pixels (M, 2), their Jacobian in the
#: pose (M, 2, 6), and whether each is in view (M,)
PredictedImage = tuple[np.ndarray, np.ndarray, np.ndarray]
#: the matcher's learned residual rectified-row offset: (rectified left pixels (N, 2), disparity (N,)) -> (N,)
RowOffsetModel = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@fast_init
@dataclass(frozen=True)
class BodyObservation:
    """The detections of one body's markers in one frame.

    Attributes:
        body: the body model.
        marker_index: (K,) which markers were seen.
        observations: their raw detections (NaN in a camera that missed one) and sigmas.
        blob_left, blob_right: (K,) indices of the detections in the frame's blobs, -1 where missed.
        shift_left, shift_right: (K, 2) image-centroid minus projected-centre, pixels, at the pose
            they were evaluated at.
        row_offset: (K,) the right camera's learned rectified-row offset at each marker, pixels.
        fit: the per-frame pose fitted to these detections, when one was.
        source: ``"identified"`` (found by identification) or ``"predicted"`` (associated to a track).
    """

    body: BodyModel
    marker_index: np.ndarray
    observations: StereoObservations
    blob_left: np.ndarray
    blob_right: np.ndarray
    shift_left: np.ndarray
    shift_right: np.ndarray
    row_offset: np.ndarray
    fit: PoseFit | None = None
    source: str = "identified"

    def __len__(self) -> int:
        return len(self.marker_index)

    # Kept once computed, read-only: a followed frame asks for them a dozen times (the claims, the factors, the
    # gate), and each comparison was a numpy call (~1.5% of the frame on the bench's stream)
    @cached_property
    def seen_left(self) -> np.ndarray:
        return _read_only(self.blob_left >= 0)

    @cached_property
    def seen_right(self) -> np.ndarray:
        return _read_only(self.blob_right >= 0)

    @property
    def stereo_count(self) -> int:
        return int(np.sum(self.seen_left & self.seen_right))

    @property
    def fitted(self) -> PoseFit:
        """The per-frame pose, for an observation that carries one (identified, or fitted by its caller)."""
        if self.fit is None:
            raise ValueError(f"this observation of '{self.body.name}' has no fitted pose")
        return self.fit

    def centres(self, rig: StereoRig) -> StereoObservations:
        """Measurements of the markers' projected centres: shifts removed, right rows corrected.

        Kept once computed (the gate, the robust start and the factors all ask for them).
        """
        cached = self.__dict__.get("_cached_centres")
        if cached is not None and cached[0] is rig:
            return cached[1]
        centres = self._centres(rig)
        object.__setattr__(self, "_cached_centres", (rig, centres))  # a cache, not state: the dataclass stays frozen
        return centres

    def _centres(self, rig: StereoRig) -> StereoObservations:
        # the inverse of the prediction (detection = the projected centre plus its shift, then moved off its
        # rectified row by the offset): the row first, then the shift
        obs = self.observations
        kernel_rig = rig.kernel_stereo
        if kernel_rig is not None:
            uv_left, uv_right = _observed_centres(kernel_rig[2], kernel_rig[3], kernel_rig[7], kernel_rig[8],
                                                  obs.uv_left, obs.uv_right, self.shift_left, self.shift_right,
                                                  np.ascontiguousarray(self.row_offset, dtype=np.float64),
                                                  self.seen_right)
            return StereoObservations(obs.model, uv_left, uv_right, obs.sigma_left, obs.sigma_right)
        uv_right = obs.uv_right
        seen = self.seen_right
        if seen.any() and np.abs(self.row_offset[seen]).max() > 1e-6:
            uv_right = uv_right.copy()
            uv_right[seen] = rig.shift_rectified_rows(uv_right[seen], self.row_offset[seen], "right")
        return StereoObservations(obs.model, obs.uv_left - self.shift_left, uv_right - self.shift_right,
                                  obs.sigma_left, obs.sigma_right)


@numba.njit(cache=True, nogil=True)
def _observed_centres(K_right: np.ndarray, D_right: np.ndarray, M_right: np.ndarray, M_right_inverse: np.ndarray,
                      uv_left: np.ndarray, uv_right: np.ndarray, shift_left: np.ndarray, shift_right: np.ndarray,
                      row_offset: np.ndarray, seen_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`BodyObservation.centres`' pixels, compiled (its numpy steps, in their order: the same bits): every
    identification hypothesis and new track asks for them, and as a dozen numpy calls they cost ~30 us."""
    left = uv_left - shift_left
    right = uv_right.copy()
    seen = np.flatnonzero(seen_right)
    moved = False
    for i in seen:
        moved = moved or abs(row_offset[i]) > 1e-6
    if moved:
        shifted = camera_kernels.shift_rectified_rows(K_right, D_right, M_right, M_right_inverse,
                                                      np.ascontiguousarray(right[seen]), row_offset[seen])
        for k in range(seen.shape[0]):
            right[seen[k], 0], right[seen[k], 1] = shifted[k, 0], shifted[k, 1]
    return left, right - shift_right


def predicted_row_offset(rig: StereoRig, row_offset: RowOffsetModel | None, points_left: np.ndarray) -> np.ndarray:
    """The learned right-row offset at left-frame points (zero without a model)."""
    if row_offset is None or len(points_left) == 0:
        return np.zeros(len(points_left))
    left, right = rig.project(points_left)
    rect_left = rig.rectify_points(left, "left")
    disparity = rect_left[:, 0] - rig.rectify_points(right, "right")[:, 0]
    return np.asarray(row_offset(rect_left, disparity), dtype=np.float64)


@fast_init
@dataclass(frozen=True)
class MarkerCorrections:
    """Each of a body's markers at one pose: image-centroid shifts (M, 2) per camera, right-row offsets (M,),
    and, where the body file gives marker sigmas, what they are in pixels there (M,)."""

    shift_left: np.ndarray
    shift_right: np.ndarray
    row_offset: np.ndarray
    model_sigma_px: np.ndarray | None = None


def model_sigma_px(rig: StereoRig, body: BodyModel, points_left: np.ndarray) -> np.ndarray | None:
    """Where the body file gives marker sigmas: what they are in pixels at these left-frame points."""
    if body.marker_sigma is None:
        return None
    # a marker known to sigma (RMS over the axes) moves its image by about f sigma / Z: for the tests and
    # fits that hold the markers fixed (identification, association, the per-frame pose) it is noise too
    return float(rig.left.K[0, 0]) * np.sqrt(np.mean(body.marker_sigma**2, axis=1)) / np.maximum(
        points_left[:, 2], 1e-3)


def compiled_marker_images(rig: StereoRig, body: BodyModel, R: np.ndarray, t: np.ndarray,
                           row_offset: RowOffsetModel | None,
                           ) -> tuple[MarkerCorrections, tuple[PredictedImage, PredictedImage]] | None:
    """Every marker's corrections at (R, t), and the per-camera ``(uv, J, in_view)`` of where the detector
    should see it, in one compiled call (:func:`mmtrack.camera_kernels.predicted_marker_images`).

    None where the kernels do not apply: a lens model they lack, or a row-offset model that is not the
    matcher's linear one.
    """
    kernel_rig = rig.kernel_stereo
    if kernel_rig is None or not (row_offset is None or isinstance(row_offset, LinearRowOffset)):
        return None
    width, height = rig.image_size
    coefficients = NO_ROW_OFFSET if row_offset is None else np.asarray(row_offset.coefficients, dtype=np.float64)
    (shift_left, shift_right, offsets, uv_left, J_left, in_view_left, uv_right, J_right,
     in_view_right) = camera_kernels.predicted_marker_images(
        *kernel_rig, body.kernel_markers, body.kernel_normal, np.ascontiguousarray(R, dtype=np.float64),
        np.ascontiguousarray(t, dtype=np.float64).reshape(3), float(body.marker_diameter / 2),
        body.marker_type == "sphere", body.marker_type == "disc", OUTLINE_POINTS, coefficients, float(width),
        float(height))
    sigma_px = None if body.marker_sigma is None else model_sigma_px(rig, body, body.markers @ R.T + t)
    return (MarkerCorrections(shift_left, shift_right, offsets, sigma_px),
            ((uv_left, J_left, in_view_left), (uv_right, J_right, in_view_right)))


NO_ROW_OFFSET = np.zeros(4)


def marker_corrections(rig: StereoRig, body: BodyModel, R: np.ndarray, t: np.ndarray,
                       row_offset: RowOffsetModel | None) -> MarkerCorrections:
    """The corrections of every marker of ``body`` at the pose (R, t)."""
    compiled = compiled_marker_images(rig, body, R, t, row_offset)
    if compiled is not None:
        return compiled[0]
    shift_left, shift_right = image_centroid_shift(rig, body.markers, np.asarray(body.normal),
                                                   body.marker_diameter / 2, body.marker_type, R, t)
    points = body.markers @ R.T + t
    return MarkerCorrections(shift_left, shift_right, predicted_row_offset(rig, row_offset, points),
                             model_sigma_px(rig, body, points))


@numba.njit(cache=True, nogil=True)
def gather_detections(blob: np.ndarray, uv: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) pixels and (K,) sigmas of detections ``blob`` (NaN where -1). Compiled: as numpy's masked
    copies it was a third of assembling an observation, which every followed frame and hypothesis does."""
    pixels = np.full((blob.shape[0], 2), np.nan)
    sigmas = np.full(blob.shape[0], np.nan)
    for i in range(blob.shape[0]):
        if blob[i] >= 0:
            pixels[i, 0], pixels[i, 1] = uv[blob[i], 0], uv[blob[i], 1]
            sigmas[i] = sigma[blob[i]]
    return pixels, sigmas


def observe(rig: StereoRig, body: BodyModel, marker_index: np.ndarray, blobs_left, blobs_right,
            blob_left: np.ndarray, blob_right: np.ndarray, corrections: MarkerCorrections,
            pixel_sigma: Callable[[np.ndarray], np.ndarray], source: str,
            fit: PoseFit | None = None) -> BodyObservation:
    """Assemble the observation of markers ``marker_index`` detected as blobs ``blob_left/right`` (-1: missed).

    ``corrections`` are every marker's at the pose the detections were found
    at; ``pixel_sigma`` maps each blob's own sigma to the measurement's (a floor
    for what the calibration leaves, say).
    """
    marker_index = np.asarray(marker_index, dtype=int)
    blob_left, blob_right = np.asarray(blob_left, dtype=np.int64), np.asarray(blob_right, dtype=np.int64)
    uv_left, sigma_left = gather_detections(blob_left, blobs_left.uv, blobs_left.sigma)
    uv_right, sigma_right = gather_detections(blob_right, blobs_right.uv, blobs_right.sigma)
    sigma_left, sigma_right = pixel_sigma(sigma_left), pixel_sigma(sigma_right)
    if corrections.model_sigma_px is not None:
        model_sigma = corrections.model_sigma_px[marker_index]
        sigma_left, sigma_right = np.hypot(sigma_left, model_sigma), np.hypot(sigma_right, model_sigma)
    model = body.markers[marker_index]
    return BodyObservation(body, marker_index, StereoObservations(model, uv_left, uv_right, sigma_left, sigma_right),
                           np.asarray(blob_left, dtype=int), np.asarray(blob_right, dtype=int),
                           corrections.shift_left[marker_index], corrections.shift_right[marker_index],
                           corrections.row_offset[marker_index], fit, source)


def fit_observation(rig: StereoRig, observation: BodyObservation, R0: np.ndarray, t0: np.ndarray,
                    refine: bool = True, local: bool = False) -> PoseFit:
    """The per-frame pose of an observation's centres, from (R0, t0).

    Arun's pose only without ``refine``; Gauss–Newton from (R0, t0) alone with
    ``local`` (staying in that start's minimum), else also from a flat body's mirror.
    """
    centres = observation.centres(rig)
    if not refine:
        return gauss_newton(rig, centres, R0, t0, iterations=0)
    if local:
        return gauss_newton(rig, centres, R0, t0)
    return fit_pose(rig, centres, R0, t0)
