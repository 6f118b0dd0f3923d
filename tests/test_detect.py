from __future__ import annotations

import numpy as np
import pytest

from mmtrack.detect import BlobDetector, Blobs, DetectorConfig, background_and_noise, detect
from mmtrack.sim.record import render_frames
from mmtrack.sim.testbed import get_scenario, paper_rig
from tests.helpers import nearest_errors, true_image_centres

RIG = paper_rig()


def detection_errors(name: str, config: DetectorConfig, frames: int = 20, seed: int = 3):
    scenario = get_scenario(name)
    body = scenario.bodies[0]
    errors, sigmas, counts = [], [], []
    left_detector, right_detector = BlobDetector(config), BlobDetector(config)
    for frame in render_frames(scenario, RIG, seed=seed, frames=frames):
        truth_left, truth_right = true_image_centres(RIG, body, frame.truth[body.name])
        views = ((left_detector, frame.left, truth_left), (right_detector, frame.right, truth_right))
        for detector, image, truth in views:
            blobs = detector.detect(image)
            counts.append(len(blobs))
            errors.append(nearest_errors(blobs.uv, truth))
            for target in truth:
                if len(blobs):
                    sigmas.append(blobs.sigma[np.argmin(np.linalg.norm(blobs.uv - target, axis=1))])
    return np.vstack(errors), np.array(sigmas), np.array(counts)


@pytest.mark.parametrize("name", ["static-d0.90-a+0.00", "static-d1.34-a+0.17", "static-d1.78-a-0.34"])
def test_centroid_detector_is_accurate_and_knows_its_sigma(name: str) -> None:
    errors, sigmas, counts = detection_errors(name, DetectorConfig())
    assert np.all(counts == 3) and len(errors) == len(counts) * 3
    rms = float(np.sqrt(np.mean(errors**2)))  # per axis
    # the reported sigma is the noise-propagated centroid sigma: the measured scatter must agree
    predicted = float(np.sqrt(np.mean(sigmas**2)))
    assert 0.6 <= rms / predicted <= 1.6
    if get_scenario(name).parameters["distance"] < 1.5:
        # 30 mm discs nearer than 1.5 m are >= 5.7 px wide: the 0.03 px target holds; beyond, the
        # read-noise limit itself (predicted) exceeds it and the check above is the honest one
        assert rms <= 0.03
    print(f"{name}: centroid RMS {rms:.4f} px per axis, predicted {predicted:.4f} px")


def test_centroid_method_beats_the_paper_ellipse_fit() -> None:
    centroid, _, _ = detection_errors("static-d0.90-a+0.00", DetectorConfig())
    paper, _, counts = detection_errors("static-d0.90-a+0.00", DetectorConfig(method="paper"))
    assert np.all(counts == 3)
    rms_centroid, rms_paper = np.sqrt(np.mean(centroid**2)), np.sqrt(np.mean(paper**2))
    print(f"centroid {rms_centroid:.4f} px vs ellipse fit {rms_paper:.4f} px")
    assert rms_centroid * 3 < rms_paper


def test_auto_threshold_finds_dim_far_markers_a_fixed_one_misses() -> None:
    frame = next(render_frames(get_scenario("static-d2.23-a+0.00"), RIG, seed=1, frames=1))
    auto = detect(frame.left)
    assert len(auto) == 3 and auto.peak.max() < 120  # dim: a peak well below saturation
    fixed = detect(frame.left, DetectorConfig(threshold=100.0))
    assert len(fixed) < 3


def test_green_visible_light_is_rejected_on_colour_frames() -> None:
    scenario = get_scenario("clutter")
    frame = next(render_frames(scenario, RIG, seed=1, frames=1))
    near_green = lambda blobs: np.linalg.norm(blobs.uv - [540.0, 400.0], axis=1).min()  # noqa: E731
    assert near_green(detect(frame.left)) > 5
    assert near_green(detect(frame.left, DetectorConfig(reject_green=False))) < 1


def test_filters_and_blob_cap() -> None:
    frame = next(render_frames(get_scenario("clutter"), RIG, seed=1, frames=1))
    everything = detect(frame.left)
    assert everything.area.max() > 300  # the sun
    no_sun = detect(frame.left, DetectorConfig(max_area=300))
    assert len(no_sun) == len(everything) - 1
    assert len(detect(frame.left, DetectorConfig(max_blobs=2))) == 2


def test_components_are_chosen_brightest_first_ties_in_raster_order() -> None:
    from mmtrack.blob_kernels import choose_components

    moments = np.zeros((7, 14))
    moments[:, 0], moments[:, 1], moments[:, 2] = 10.0, [5, 7, 5, 7, 5, 1, 9], 50.0  # area, flux, peak
    moments[:, 5] = moments[:, 6] = 1.0  # round: mu20 = mu02
    moments[5, 2] = 0.5  # too faint a peak
    moments[6, 5], moments[6, 6] = 16.0, 1.0  # elongation 4
    chosen, cluttered = choose_components(moments, 1.0, 100.0, 1.0, 3.0, 3, 4)
    assert chosen.tolist() == [1, 3, 0] and cluttered == 5
    chosen, cluttered = choose_components(moments, 1.0, 100.0, 1.0, 5.0, 10, 10)
    assert chosen.tolist() == [6, 1, 3, 0, 2, 4] and cluttered == 0


def test_background_and_noise_estimates() -> None:
    rng = np.random.default_rng(0)
    image = np.clip(rng.normal(20.0, 4.0, (480, 640)), 0, 255).astype(np.uint8)
    background, noise = background_and_noise(image)
    assert abs(background - 20) <= 1 and abs(noise - 4.0) < 0.5


def test_the_detectors_one_pass_measures_the_frame_as_the_separate_statistics_do() -> None:
    """The detector takes each frame's background, noise and threshold in its pass over the rows: the same numbers,
    bit for bit, as ``background_and_noise`` and ``threshold_for`` on their own, on frames of any size (rows not
    a multiple of the sampling stride), clipped at black or not, with dots, at auto and fixed thresholds."""
    from mmtrack import blob_kernels
    from mmtrack.detect import threshold_for

    rng = np.random.default_rng(11)
    for trial in range(40):
        shape = (int(rng.integers(9, 130)), int(rng.integers(9, 170)))
        image = rng.normal(rng.uniform(-5.0, 60.0), rng.uniform(0.5, 8.0), shape)
        for _ in range(int(rng.integers(0, 4))):
            row, column = int(rng.integers(0, shape[0])), int(rng.integers(0, shape[1]))
            image[max(row - 2, 0):row + 2, max(column - 2, 0):column + 2] += rng.uniform(30.0, 250.0)
        grey = np.clip(image, 0, 255).astype(np.uint8)
        config = DetectorConfig(threshold="auto" if trial % 3 else float(rng.uniform(10.0, 200.0)))
        blobs = BlobDetector(config).detect(grey)
        background, noise = background_and_noise(grey)
        assert (blobs.background, blobs.noise) == (background, noise)
        brightest, _, _, level = blob_kernels.frame_level(grey, 8, np.nan if config.threshold == "auto" else
                                                          float(config.threshold), config.threshold_sigmas,
                                                          config.min_contrast)
        np.testing.assert_array_equal(brightest, grey.max(axis=1))
        assert level == threshold_for(background, noise, config)


def test_a_replaced_config_takes_effect_and_kernel_blobs_are_in_the_one_layout() -> None:
    """The detector reads the kernel's settings once per config: replacing ``config`` must still change what it
    does, and the Blobs it builds without ``__post_init__`` must be what that conversion would have made."""
    frame = next(iter(render_frames(get_scenario("static-d0.90-a+0.00"), RIG, seed=1, frames=1)))
    detector = BlobDetector()
    fitted = detector.detect(frame.left)
    detector.config = DetectorConfig(method="centroid")
    by_centroid = detector.detect(frame.left)
    fresh = BlobDetector(DetectorConfig(method="centroid")).detect(frame.left)
    assert len(fitted) == len(by_centroid) == len(fresh) >= 3
    np.testing.assert_array_equal(by_centroid.uv, fresh.uv)
    assert np.abs(by_centroid.uv - fitted.uv).max() > 1e-6  # not the fit's centres: the new config was read
    detector.config = DetectorConfig(min_area=4000)  # no marker here is that big
    assert len(detector.detect(frame.left)) == 0
    for blobs in (fitted, by_centroid):
        converted = Blobs(*(getattr(blobs, name) for name in ("uv", "radius", "area", "peak", "score", "sigma",
                                                               "background", "noise", "cluttered")))
        for name in ("uv", "radius", "area", "peak", "score", "sigma"):
            value = getattr(blobs, name)
            assert value.dtype == np.float64 and value.flags.c_contiguous
            np.testing.assert_array_equal(value, getattr(converted, name))
        for name in ("background", "noise", "cluttered"):
            assert type(getattr(blobs, name)) is type(getattr(converted, name))
            assert getattr(blobs, name) == getattr(converted, name)


def test_empty_frame_gives_no_blobs() -> None:
    assert len(detect(np.zeros((480, 640), np.uint8))) == 0


# --- detection at the noise limit ----------------------------------------------
from mmtrack.bench import BlobCell, measure_cell  # noqa: E402


@pytest.mark.parametrize("cell", [
    BlobCell(2.7, 40.0, 2.5, 12.0, (0.0, 0.0), (0.0, 0.0), 0.0, 0.6),  # small and dim: 16 sigmas of contrast
    BlobCell(4.0, 120.0, 3.0, 40.0, (0.02, -0.01), (0.0, 0.0), 0.3, 0.8),  # shot noise, a background gradient
    BlobCell(9.0, 60.0, 4.0, 5.0, (0.0, 0.0), (3.0, 1.0), 0.0, 0.5),  # larger, blurred by motion
    # a small disc swept over more than its width: from the short-sweep start alone its fit stalls half-way
    BlobCell(8.0, 150.0, 2.0, 20.0, (0.0, 0.0), (9.0, 3.0), 0.0, 0.7),
    BlobCell(16.0, 200.0, 1.5, 40.0, (0.0, 0.0), (0.0, 0.0), 0.0, 0.7),  # large and bright
])
def test_blob_centre_reaches_the_cramer_rao_bound(cell: BlobCell) -> None:
    """Scatter within 1.3x the bound and the reported sigma within 0.8-1.25x the scatter.

    120 frames give the scatter to ~5 % (its relative standard error is 1/sqrt(2n) per axis),
    well inside both bands. The plain floor-subtracted centroid is never better.
    """
    result = measure_cell(cell, np.random.default_rng(1))
    efficiency = result.scatter["fit"] / result.crb
    print(f"{cell.label()}: CRB {result.crb:.4f} px, fit {efficiency:.2f}x, plain centroid "
          f"{result.scatter['plain'] / result.crb:.2f}x, sigma/scatter {result.sigma_ratio['fit']:.2f}")
    assert result.found["fit"] == 1.0
    assert efficiency <= 1.3
    assert 0.8 <= result.sigma_ratio["fit"] <= 1.25
    assert result.scatter["fit"] <= result.scatter["plain"]
    assert result.bias["fit"] <= 0.5 * result.crb  # unbiased within the noise of 4 x 30 frames


def test_shot_noise_is_learned_from_the_fits() -> None:
    from mmtrack.sim.cramer_rao import blob_cramer_rao, expose

    rng = np.random.default_rng(2)
    detector = BlobDetector()
    yy, xx = np.mgrid[0:240, 0:320]
    for _ in range(30):
        mean = np.full((240, 320), 10.0)
        for cx, cy in ((80.3, 60.7), (200.1, 150.4), (260.8, 70.2)):
            _, blob = blob_cramer_rao((240, 320), (cx, cy), 6.0, 0.7, 150.0, 0.0, 2.0)
            mean += blob
        detector.detect(expose(mean, 2.0, 0.4, rng))
    assert detector.kappa == pytest.approx(0.4, rel=0.25)


@pytest.mark.parametrize("background, slope, clipped", [(20.0, 0.0, False), (30.0, 0.04, False), (0.5, 0.0, True)])
def test_noise_estimate_survives_gradients_and_clipping(background: float, slope: float, clipped: bool) -> None:
    rng = np.random.default_rng(3)
    xx = np.arange(640)[None, :]
    for sigma in (1.0, 2.5, 4.0):
        image = np.clip(np.floor(rng.normal(background + slope * (xx - 320), sigma, (480, 640)) + 0.5), 0, 255)
        level, noise = background_and_noise(image.astype(np.uint8))
        # the frame's noise includes its quantisation (1/12 of a grey level squared); ~5000 samples give +-5 %,
        # the upper quantiles a clipped frame falls back on about twice that
        expected = np.hypot(sigma, np.sqrt(1 / 12))
        assert noise == pytest.approx(expected, rel=0.2 if clipped else 0.1), (sigma, noise)
        if not clipped:
            assert level == pytest.approx(background, abs=0.25 * sigma + abs(slope) * 160)


def test_connected_components_match_opencv() -> None:
    import cv2

    from mmtrack import blob_kernels

    rng = np.random.default_rng(4)
    for case in range(15):
        binary = ((rng.random((60, 80)) < (0.1, 0.3, 0.6)[case % 3]) * 255).astype(np.uint8)
        if case % 5 == 4:  # wide runs: a blob's rows, bridged diagonally, and a run touching two below it
            binary = cv2.dilate(binary, np.ones((1, 5), np.uint8))
        points = cv2.findNonZero(binary).reshape(-1, 2).astype(np.int64)
        labels, count = blob_kernels.label_foreground(points)
        reference_count, reference = cv2.connectedComponents(binary, connectivity=8)
        assert count == reference_count - 1
        ours = {}
        for (x, y), label in zip(points, labels, strict=True):
            ours.setdefault(label, set()).add(int(reference[y, x]))
        assert all(len(v) == 1 for v in ours.values())  # each of our components is one of OpenCV's
        # numbered by their first pixels in raster order (what the components' order downstream rests on)
        first = [int(np.argmax(labels == label)) for label in range(count)]
        assert first == sorted(first)


def test_a_windows_owners_are_the_components_of_its_pixels() -> None:
    """Each fit's window learns which blob owns each of its pixels from the raster-ordered foreground alone: the
    same labels as a map of the whole frame, windows at the image's edges and across other blobs included."""
    import cv2

    from mmtrack import blob_kernels

    rng = np.random.default_rng(8)
    for case in range(20):
        binary = ((rng.random((50, 70)) < (0.02, 0.1, 0.4)[case % 3]) * 255).astype(np.uint8)
        points = cv2.findNonZero(binary).reshape(-1, 2).astype(np.int64)
        labels, _ = blob_kernels.label_foreground(points)
        whole = np.full(binary.shape, -1, np.int64)
        whole[points[:, 1], points[:, 0]] = labels
        for _ in range(10):
            x0, x1 = sorted(rng.integers(0, 70, 2))
            y0, y1 = sorted(rng.integers(0, 50, 2))
            window = blob_kernels.window_owners(points, labels, int(x0), int(y0), int(x1), int(y1))
            np.testing.assert_array_equal(window, whole[y0:y1 + 1, x0:x1 + 1])


def test_foreground_points_are_opencvs_threshold_then_find_non_zero() -> None:
    """The detector's one kernel against the two OpenCV calls it replaces: the same pixels in the same order, on
    dense, sparse and saturated frames and at fractional, negative and saturating levels."""
    import cv2

    from mmtrack import blob_kernels

    rng = np.random.default_rng(5)
    for trial in range(200):
        image = rng.integers(0, 256, (int(rng.integers(1, 60)), int(rng.integers(1, 80)))).astype(np.uint8)
        if trial % 2:
            image = ((image > 250) * 255).astype(np.uint8)
        level = float(rng.choice([rng.uniform(-5.0, 260.0), float(rng.integers(0, 256)), 254.0, 255.0]))
        _, binary = cv2.threshold(image, min(level, 254.0), 255, cv2.THRESH_BINARY)
        found = cv2.findNonZero(binary)
        expected = np.zeros((0, 2), np.int64) if found is None else found.reshape(-1, 2).astype(np.int64)
        ours = blob_kernels.foreground_points(image, int(np.floor(min(level, 254.0))))
        np.testing.assert_array_equal(ours, expected)


def test_two_merged_markers_are_measured_between_them_far_outside_either_gate() -> None:
    """Two overlapping discs look like one disc swept by motion, and are fitted as one: at their middle.

    No single image tells the two apart; what keeps a merged blob out of a pose is that it lies
    pixels from either marker's prediction, tens of its sigmas, far outside association's 4.3-sigma gate.
    """
    from mmtrack.sim.cramer_rao import blob_cramer_rao, expose

    _, first = blob_cramer_rao((120, 160), (78.0, 60.0), 8.0, 0.6, 150.0, 10.0, 2.0)
    _, second = blob_cramer_rao((120, 160), (85.0, 62.0), 8.0, 0.6, 150.0, 0.0, 2.0)
    blobs = detect(expose(first + second, 2.0, 0.0, np.random.default_rng(5)))
    assert len(blobs) == 1
    for marker in ([78.0, 60.0], [85.0, 62.0]):
        assert np.linalg.norm(blobs.uv[0] - marker) > 20 * blobs.sigma[0]


def test_a_cluttered_frame_is_measured_by_centroids_keeping_the_brightest() -> None:
    """5000 dots (sun through foliage): the model fit would cost seconds; the frame says it was cluttered."""
    import cv2

    rng = np.random.default_rng(0)
    image = np.full((480, 640), 10, np.uint8)
    for _ in range(5000):
        x, y = rng.integers(2, 638), rng.integers(2, 478)
        cv2.circle(image, (int(x), int(y)), 1, int(rng.integers(60, 250)), -1)
    image = cv2.GaussianBlur(image, (3, 3), 0.7)
    config = DetectorConfig()
    blobs = BlobDetector(config).detect(image)
    assert blobs.cluttered > config.cluttered_blobs and len(blobs) == config.max_blobs
    everything = BlobDetector(DetectorConfig(max_blobs=100000, cluttered_blobs=100000, method="centroid")).detect(image)
    assert blobs.score.min() >= np.sort(everything.score)[-config.max_blobs]  # the brightest were kept
    assert BlobDetector(config).detect(image[:40, :40]).cluttered == 0


@pytest.mark.parametrize("method", ["fit", "centroid", "paper"])
def test_the_warm_up_frame_has_its_two_blobs(method: str) -> None:
    """The synthetic frame a detection worker loads its kernels on holds a round disc and a swept one: both
    found, whatever the method (the fit's swept model is among the kernels loaded only if the second is)."""
    from mmtrack.detect import warm_up

    assert warm_up(DetectorConfig(method=method)) == 2


def test_the_exp_the_template_computes_by_hand_is_exp_to_its_stated_accuracy() -> None:
    from mmtrack.blob_kernels import _exp_of_negative

    x = -np.linspace(0.0, 20.25, 20001)
    ours = np.array([_exp_of_negative(v) for v in x])
    # the alternating Taylor remainder |y|^10 / 10! relative to exp(y), y = x / 32, times the 32 of the squarings
    y = x / 32
    assert np.all(np.abs(ours / np.exp(x) - 1.0) <= 32 * np.abs(y) ** 10 / 3628800 / np.exp(y) + 1e-14)


def _template_model(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, sweeps: int) -> tuple[np.ndarray, np.ndarray]:
    """The fit's model m(x) at the pixels and its Jacobian (N_PARAMS, pixels), from ``_evaluate``: with zero grey
    levels its residuals are -m."""
    from mmtrack.blob_kernels import N_PARAMS, _evaluate

    n = len(xs)
    J, r, w, signal = np.empty((N_PARAMS, n)), np.empty(n), np.empty(n), np.empty(n)
    _evaluate(p, xs, ys, np.zeros(n), 20.0, 20.0, 4.0, 0.5, sweeps, J, r, w, signal)
    return -r, J


def test_the_fits_information_is_j_w_j_transpose() -> None:
    """The blocked sums of the fit's information and gradient against numpy's products, on random Jacobians and
    weights and pixel counts that are not multiples of the vector width: every entry (the blocks must tile
    the whole matrix), exactly symmetric, within the rounding of a sum of that many terms."""
    from mmtrack.blob_kernels import N_PARAMS, _gram

    rng = np.random.default_rng(8)
    for pixels in (13, 64, 171, 402):
        J, w, r = rng.normal(size=(N_PARAMS, pixels)), rng.uniform(0.01, 3.0, pixels), rng.normal(size=pixels)
        H, g = np.full((N_PARAMS, N_PARAMS), np.nan), np.full(N_PARAMS, np.nan)
        _gram(J, w, r, H, g)
        np.testing.assert_array_equal(H, H.T)
        bound = 4 * pixels * np.finfo(float).eps
        scale = (np.abs(J) * w) @ np.abs(J).T
        assert np.all(np.abs(H - (J * w) @ J.T) <= bound * scale)
        assert np.all(np.abs(g - (J * w) @ r) <= bound * (np.abs(J) * w) @ np.abs(r))


def test_one_discs_template_is_the_general_loops_for_one_copy() -> None:
    """The unswept disc's own loop must give the numbers the general loop gives for one copy, exactly: the fits,
    and the pipelined mode's bit-for-bit agreement, rest on it."""
    from mmtrack.blob_kernels import N_PARAMS, _evaluate_copies, _evaluate_disc

    rng = np.random.default_rng(5)
    grid = np.arange(4.0, 37.0)
    xs, ys = (a.ravel().copy() for a in np.meshgrid(grid, grid))
    values = rng.uniform(0.0, 255.0, len(xs))
    for case in range(90):
        p = np.array([20.0 + rng.uniform(-1, 1), 20.0 + rng.uniform(-1, 1), rng.uniform(5, 250), rng.uniform(0, 30),
                      rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.05, 12.0), rng.uniform(0.25, 4.0),
                      *rng.uniform(-0.6, 0.6, 2), *rng.uniform(-5, 5, 2)])
        if case >= 60:  # the disc loop takes the rim's far side flat away from the centre: its edge cases
            p[:2] = np.round(p[:2]) + rng.choice([0.0, 1e-7, 0.5])  # the centre on a pixel, or beside one
            p[7] = 0.7
            p[6] = 4.0 * np.sqrt(2.0) * 0.7 * (1.0 + rng.choice([-1e-3, -1e-12, 0.0, 1e-12, 1e-3]))
            angle, size = rng.uniform(0, np.pi), rng.choice([0.0, 0.5, 0.95, 0.9995, 1.2])
            p[8], p[9] = size * np.cos(angle), size * np.sin(angle)
        var_bg, kappa = rng.uniform(0.5, 20.0), rng.uniform(0.0, 2.0)
        outputs = []
        for evaluate, copies in ((_evaluate_copies, (1,)), (_evaluate_disc, ())):
            J, r, w, signal = (rng.uniform(-9, 9, (N_PARAMS, len(xs))), *rng.uniform(-9, 9, (3, len(xs))))
            evaluate(p, xs, ys, values, 19.5, 20.5, var_bg, kappa, *copies, J, r, w, signal)
            outputs.append((J, r, w, signal))
        for general, disc in zip(*outputs, strict=True):  # equal as numbers: -0.0 == 0.0
            np.testing.assert_array_equal(disc, general)


def test_the_blob_template_and_its_derivatives_on_random_discs_and_sweeps() -> None:
    """The compiled template against the disc formula (exact erf) and its Jacobian against central differences,
    on random radii, blurs, ellipses and sweeps over a window that spans inside, rim and outside."""
    from math import erf

    from mmtrack.blob_kernels import N_PARAMS, _sweep_count

    rng = np.random.default_rng(17)
    grid = np.arange(4.0, 37.0)
    xs, ys = (a.ravel().copy() for a in np.meshgrid(grid, grid))
    for case in range(40):
        R, s = rng.uniform(0.8, 9.0), rng.uniform(0.4, 1.6)
        e = rng.uniform(-0.4, 0.4, 2)
        sweep = rng.uniform(0.0, 4.0, 2) if case % 2 else np.zeros(2)
        p = np.array([20.0 + rng.uniform(-1, 1), 20.0 + rng.uniform(-1, 1), rng.uniform(50, 250), 12.0, 0.3, -0.2,
                      R, s, e[0], e[1], sweep[0], sweep[1]])
        sweeps = _sweep_count(float(np.hypot(*sweep)), 0.7) if case % 2 else 1
        model, J = _template_model(p, xs, ys, sweeps)
        # the disc formula: the mean over the copies of [erf((R - rho) / sqrt2 s) + erf((R + rho) / sqrt2 s)] / 2
        f = (2.0 * np.arange(sweeps) + 1.0) / sweeps - 1.0 if sweeps > 1 else np.zeros(1)
        template = np.zeros(len(xs))
        for fq in f:
            dx, dy = xs - p[0] - fq * p[10], ys - p[1] - fq * p[11]
            rho = np.sqrt((1 + e[0]) * dx * dx + 2 * e[1] * dx * dy + (1 - e[0]) * dy * dy)
            template += np.array([erf((R - q) / (np.sqrt(2) * s)) + erf((R + q) / (np.sqrt(2) * s)) for q in rho]) / 2
        expected = 12.0 + 0.3 * (xs - 20.0) - 0.2 * (ys - 20.0) + p[2] * template / sweeps
        # the erf approximation (1.5e-7 for each of two terms) and the flat cut at 4 blur widths (erfc(4) / 2)
        assert np.max(np.abs(model - expected)) <= p[2] * (1.5e-7 + 1e-8) + 1e-9
        step = 1e-4
        for a in range(N_PARAMS):
            if sweeps == 1 and a >= 10:
                continue  # an unswept disc does not depend on the sweep
            up, down = p.copy(), p.copy()
            up[a] += step
            down[a] -= step
            numeric = (_template_model(up, xs, ys, sweeps)[0] - _template_model(down, xs, ys, sweeps)[0]) / (2 * step)
            # central differences err by step^2 / 6 times the third derivative, ~A / s^3, and the flat cut's jump
            # of ~A 1e-7 over the two steps: both far below 1e-3 of the row's scale
            scale = max(np.max(np.abs(J[a])), 1.0)
            assert np.max(np.abs(numeric - J[a])) < 1e-3 * scale + p[2] * 1e-7 / step, (case, a)
