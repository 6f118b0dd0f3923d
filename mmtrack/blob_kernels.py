"""The per-pixel work of blob detection, compiled with numba.

``foreground_points`` lists the pixels above the threshold (one vectorised pass
over the frame, then only the rows that reach above it); the two kernels after
it work on those few hundred pixels alone, never on the whole frame, and
``detect_blobs`` runs them all for one frame in a single call:

``label_foreground``
    Connected components (8-connected) of the foreground pixels that
    ``cv2.findNonZero`` lists in raster order: union-find, each pixel joined to
    its left neighbour and its three neighbours in the row above. O(n) in the
    foreground pixels, so a frame full of dots costs what its dots cost.

``fit_blobs``
    Per blob, the weighted least-squares fit of the image model around it::

        m(x) = b0 + bx (x - xc) + by (y - yc) + A mean_f T(rho(x - f l); R, s),   f in [-1, 1]
        T(rho) = [erf((R - rho) / (sqrt2 s)) + erf((R + rho) / (sqrt2 s))] / 2
        rho^2 = (1 + e1) dx^2 + 2 e2 dx dy + (1 - e1) dy^2,   (dx, dy) = x - (u, v)

    ``T`` is a disc of radius R blurred by a Gaussian of sigma s (exact along
    any diameter, close in 2-D), on an elliptical metric so that a disc seen
    obliquely is fitted too, and swept along ``l`` (half the motion over the
    exposure) when the blob is elongated by motion blur; the plane is the local
    background, level and gradient. Each pixel is weighted by the inverse of
    its noise variance ``var_bg + kappa (m - b)`` (read noise and the
    background's shot noise measured from the image, plus the shot noise of the
    signal), saturated pixels carry no weight, and pixels of another blob or
    next to one are left out. Levenberg–Marquardt from the blob's moments, with
    weak priors on s (the optics) and on the elongation, which small blobs do
    not determine. The inverse of the final information matrix is the centre's
    covariance: for a symmetric blob the fit is unbiased whatever the template's
    mismatch, and with the right weights this is its variance — at the
    Cramér–Rao bound when the template fits (``mmtrack bench --detection``).

Written by hand because no library fits thousands of tiny models a second: at
numpy's per-call cost the same fit takes ~1 ms per image, here ~20 us.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numba
import numpy as np

from mmtrack.small_linalg import cholesky, cholesky_into, cholesky_inverse_columns, cholesky_solve_into

SQRT2 = math.sqrt(2.0)
SQRT2PI = math.sqrt(2.0 * math.pi)
N_PARAMS = 12  # u, v, A, b0, bx, by, R, s, e1, e2, l1, l2
#: prior widths (one sigma) on the blur and the elongation, and their bounds
S_PRIOR_SIGMA = 0.35
E_PRIOR_SIGMA = 0.5
SWEEP_PRIOR_PX = 10.0
#: copies of the disc along a sweep are at most this many of the optics' blur sigmas apart. The sum of copies
#: d apart differs from the continuous sweep by a ripple of relative size ~2 exp(-2 pi^2 s^2 / d^2) (Poisson
#: summation: the blur's Gaussian filters the comb's harmonics), 2e-5 at d = 1.3 s; symmetric about the centre,
#: it biases nothing
SWEEP_SPACING_SIGMAS = 1.3
MAX_SWEEPS = 25
#: residual chi2 per pixel above which the model's centre is not trusted and the light's centroid is
CENTROID_CHI2 = 6.0
S_BOUNDS = (0.25, 4.0)
E_BOUND = 0.95
MAX_ITERATIONS = 12
#: Levenberg–Marquardt's first damping (times the information's diagonal): the moments start a disc close to its
#: fit, a swept disc farther (its sweep and radius trade off), where undamped steps were refused one after another
#: (a fifth of the swept fits' passes on generated two-body scenes)
ELLIPSE_DAMPING = 1e-3
SWEPT_DAMPING = 1e-1
#: |R - rho| / (sqrt2 s) beyond which a pixel is flat template (inside or outside the rim)
FLAT_ERF = 4.0
#: a step moving the centre less than this ends the fit: far below any blob's precision
CONVERGED_PX = 2e-3
#: ...as does a predicted decrease g^T H^-1 g of the cost (chi2) below this: it is the squared Mahalanobis distance
#: to the optimum, so the parameters (the centre among them) are within sqrt(1e-3) ~ 0.03 sigma of it, where a
#: further step buys nothing and may be lost in the cost's own rounding (the erf approximation's 1.5e-7)
CONVERGED_DECREMENT = 1e-3
#: the damping up to which the damped step's decrement g^T step stands for the undamped one (it is smaller by
#: about the damping's share of each diagonal)
DECREMENT_DAMPING = 1e-2


@numba.njit(cache=True, nogil=True)
def _find(parent: np.ndarray, i: int) -> int:
    root = i
    while parent[root] != root:
        root = parent[root]
    while parent[i] != root:  # path compression
        nxt = parent[i]
        parent[i] = root
        i = nxt
    return root


@numba.njit(cache=True, nogil=True)
def foreground_points(grey: np.ndarray, level: int) -> np.ndarray:
    """(n, 2) int64 ``(x, y)`` of the pixels brighter than ``level``, in raster order.

    What ``cv2.threshold`` then ``cv2.findNonZero`` list, in one call that
    writes no binary image: each row's maximum first (a reduction the compiler
    vectorises), then only rows that reach above the level are scanned
    (:func:`_lit_points`). A frame of retroreflectors lights a few dozen of its
    rows: 19 us a 640x480 frame where the two OpenCV calls took 45.
    """
    height, width = grey.shape
    brightest = np.empty(height, np.uint8)
    for y in range(height):
        brightest[y] = _row_maximum(grey, y)
    return _lit_points(grey, level, brightest)


@numba.njit(cache=True, nogil=True, inline="always")
def _row_maximum(grey: np.ndarray, y: int) -> np.uint8:
    # a select, not max(), from zero, not from the row's first pixel: the form the compiler turns into vector
    # maxima over the whole row (started at the first pixel, the loop compiled to code 2.8x slower on a row in
    # the cache)
    brightest = np.uint8(0)
    for x in range(grey.shape[1]):
        value = grey[y, x]
        brightest = value if value > brightest else brightest
    return brightest


#: pixels of a lit row compared at once before each is looked at: most of a lit row is background
_CHUNK = 16


@numba.njit(cache=True, nogil=True)
def _lit_points(grey: np.ndarray, level: int, brightest: np.ndarray) -> np.ndarray:
    """:func:`foreground_points` from each row's brightest pixel: the rows that reach above ``level`` are counted
    (a vectorised comparison), then listed chunk by chunk, skipping the chunks whose maximum does not reach it.

    A chunk's maximum is a loop of the fixed ``_CHUNK`` pixels, from zero, which compiles to one vector maximum;
    the row's last, shorter chunk is listed pixel by pixel. Chunks cut at the row's end, of a variable length,
    compiled to a scalar loop: the listing took 2.8x as long on the bench's frames.
    """
    height, width = grey.shape
    count = 0
    for y in range(height):
        if brightest[y] > level:
            for x in range(width):
                count += grey[y, x] > level
    points = np.empty((count, 2), np.int64)
    n = 0
    whole_chunks = width - width % _CHUNK
    for y in range(height):
        if brightest[y] <= level:
            continue
        for start in range(0, whole_chunks, _CHUNK):
            chunk = np.uint8(0)
            for i in range(_CHUNK):
                value = grey[y, start + i]
                chunk = value if value > chunk else chunk
            if chunk <= level:
                continue
            for x in range(start, start + _CHUNK):
                if grey[y, x] > level:
                    points[n, 0] = x
                    points[n, 1] = y
                    n += 1
        for x in range(whole_chunks, width):
            if grey[y, x] > level:
                points[n, 0] = x
                points[n, 1] = y
                n += 1
    return points


@numba.njit(cache=True, nogil=True)
def label_foreground(points: np.ndarray) -> tuple[np.ndarray, int]:
    """Component label (0..n_components-1) of each of (n, 2) int (x, y) foreground pixels in raster order, numbered
    in the order of the components' first pixels.

    Union-find over the rows' runs of consecutive pixels, each run joined to the runs of the row above that touch
    it (8-connected: overlapping or diagonal): a blob's dozen runs instead of its hundred pixels, each of which
    was joined to its left and upper neighbours (18 ns a pixel, against 4 for the runs).
    """
    n = points.shape[0]
    run_of = np.empty(n, np.int64)
    run_y, run_first, run_last = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    runs = 0
    for i in range(n):
        x, y = points[i, 0], points[i, 1]
        if runs == 0 or y != run_y[runs - 1] or x != run_last[runs - 1] + 1:
            run_y[runs], run_first[runs] = y, x
            runs += 1
        run_last[runs - 1] = x
        run_of[i] = runs - 1
    parent = np.arange(runs)
    above = 0  # the first run of the row above that may still touch a run of this row
    row_start = 0
    for r in range(runs):
        y = run_y[r]
        if r > 0 and run_y[r - 1] != y:
            row_start = r
        while above < row_start and (run_y[above] < y - 1 or (run_y[above] == y - 1
                                                              and run_last[above] < run_first[r] - 1)):
            above += 1
        j = above
        while j < row_start and run_y[j] == y - 1 and run_first[j] <= run_last[r] + 1:
            a, b = _find(parent, r), _find(parent, j)
            if a != b:
                parent[max(a, b)] = min(a, b)
            j += 1
    run_label = np.empty(runs, np.int64)
    remap = np.full(runs, -1, np.int64)
    count = 0
    for r in range(runs):  # runs are in raster order, as their pixels are
        root = _find(parent, r)
        if remap[root] < 0:
            remap[root] = count
            count += 1
        run_label[r] = remap[root]
    labels = np.empty(n, np.int64)
    for i in range(n):
        labels[i] = run_label[run_of[i]]
    return labels, count


@numba.njit(cache=True, nogil=True)
def component_moments(grey: np.ndarray, points: np.ndarray, labels: np.ndarray, count: int,
                      background: float) -> np.ndarray:
    """Per component: area, flux, peak, mean x, mean y, mu20, mu02, mu11, x0, y0, x1, y1, first pixel, spread.

    Moments of (I - background) over the component's own pixels; the box is
    inclusive; spread is the unweighted ``sum ((x - u)^2 + (y - v)^2) / 2`` about
    the weighted centre (what a centroid's read-noise variance needs).
    """
    out = np.zeros((count, 14))
    plain = np.zeros((count, 4))
    for k in range(count):
        out[k, 8] = 1e9
        out[k, 9] = 1e9
        out[k, 10] = -1.0
        out[k, 11] = -1.0
        out[k, 12] = -1.0
    for i in range(points.shape[0]):
        k = labels[i]
        x, y = points[i, 0], points[i, 1]
        value = grey[y, x] - background
        w = max(value, 0.0)
        out[k, 0] += 1.0
        out[k, 1] += w
        out[k, 2] = max(out[k, 2], value)
        out[k, 3] += w * x
        out[k, 4] += w * y
        out[k, 5] += w * x * x
        out[k, 6] += w * y * y
        out[k, 7] += w * x * y
        out[k, 8] = min(out[k, 8], x)
        out[k, 9] = min(out[k, 9], y)
        out[k, 10] = max(out[k, 10], x)
        out[k, 11] = max(out[k, 11], y)
        if out[k, 12] < 0:
            out[k, 12] = i
        plain[k, 0] += x
        plain[k, 1] += y
        plain[k, 2] += x * x
        plain[k, 3] += y * y
    for k in range(count):
        flux = max(out[k, 1], 1e-9)
        mx, my = out[k, 3] / flux, out[k, 4] / flux
        out[k, 3], out[k, 4] = mx, my
        out[k, 5] = out[k, 5] / flux - mx * mx
        out[k, 6] = out[k, 6] / flux - my * my
        out[k, 7] = out[k, 7] / flux - mx * my
        n = out[k, 0]
        out[k, 13] = 0.5 * (plain[k, 2] - 2 * mx * plain[k, 0] + n * mx * mx
                            + plain[k, 3] - 2 * my * plain[k, 1] + n * my * my)
    return out


@numba.njit(cache=True, nogil=True)
def choose_components(moments: np.ndarray, min_area: float, max_area: float, min_peak: float,
                      max_elongation: float, max_blobs: int, cluttered_blobs: int) -> tuple[np.ndarray, int]:
    """The components of :func:`component_moments` that may be markers, brightest first, at most ``max_blobs``;
    and their number when it exceeds ``cluttered_blobs`` (else 0).

    A marker's image has an area in range, a peak above ``min_peak``, light above the background and an
    elongation ``sqrt(major / minor)`` of its second moments within ``max_elongation`` (a blob of one or two
    pixels has no minor axis to speak of). Compiled: as a dozen numpy operations on a few components, it
    cost a tenth of a detection.
    """
    count = moments.shape[0]
    keep = np.empty(count, np.int64)
    n = 0
    for k in range(count):
        area, flux, peak = moments[k, 0], moments[k, 1], moments[k, 2]
        mu20, mu02, mu11 = moments[k, 5], moments[k, 6], moments[k, 7]
        spread = math.sqrt(((mu20 - mu02) / 2) ** 2 + mu11 ** 2)
        major, minor = (mu20 + mu02) / 2 + spread, (mu20 + mu02) / 2 - spread
        elongation = math.sqrt(max(major, 0.0) / max(minor, 1e-12))
        if (min_area <= area <= max_area and peak >= min_peak and flux > 0 and (minor > 0 or area <= 2)
                and elongation <= max_elongation):
            keep[n] = k
            n += 1
    chosen = keep[:n]
    flux = np.empty(n)
    for i in range(n):
        flux[i] = -moments[chosen[i], 1]
    order = np.argsort(flux, kind="mergesort")  # stable: equal fluxes keep raster order
    return chosen[order[:max_blobs]], n if n > cluttered_blobs else 0


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, inline="always")
def _exp_of_negative(x: float) -> float:
    """exp(x) for -20.25 <= x <= 0, as (exp(x / 32))^32 with the inner exp by its Taylor series to degree 9.

    Written by hand because numba's ``math.exp`` is a call into the C library, which keeps the template's
    loop over pixels from compiling to vector instructions; this is 14 multiply-adds. With y = x / 32,
    |y| <= 0.64, the alternating series' remainder is below |y|^10 / 10!, relative to exp(y) at most
    0.64^10 / 10! / exp(-0.64) ~ 6e-9, and 32 times that through the squarings: 2e-7 at the range's end,
    where exp(x) ~ 2e-9, and below 4e-11 at the template's usual |x| < 9 — at most the erf approximation's own
    1.5e-7 of the template.
    """
    y = x * (1.0 / 32.0)
    e = 1.0 + y * (1.0 + y * (1.0 / 2 + y * (1.0 / 6 + y * (1.0 / 24 + y * (1.0 / 120 + y * (1.0 / 720 + y * (
        1.0 / 5040 + y * (1.0 / 40320 + y * (1.0 / 362880)))))))))
    e *= e
    e *= e
    e *= e
    e *= e
    return e * e


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, inline="always")
def _erf_of_positive(x: float, exp_minus_x2: float) -> float:
    """erf(x), x >= 0, from the exp(-x^2) the template computes anyway (Abramowitz & Stegun 7.1.26,
    |error| < 1.5e-7)."""
    t = 1.0 / (1.0 + 0.3275911 * x)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    return 1.0 - poly * exp_minus_x2


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, error_model="numpy")
def _evaluate_copies(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, values: np.ndarray, xc: float, yc: float,
                     var_bg: float, kappa: float, sweeps: int, J: np.ndarray, r: np.ndarray, w: np.ndarray,
                     signal: np.ndarray) -> None:
    """Residuals, weights, template signal and d(model)/d(params) at the window's pixels, for any number of
    copies.

    The template is the mean of ``sweeps`` copies of the elliptical disc spread
    along the motion ``(l1, l2)`` (half the sweep): a disc moving during the
    exposure. Its derivative with respect to the sweep is that of the centre,
    weighted by each copy's place along it. ``J`` is (N_PARAMS, pixels), one
    parameter's derivatives contiguous, for the information's dot products.

    Written to compile to vector instructions (eight pixels at a time): copies
    outside, pixels inside, accumulating into J's rows; no branch (a pixel's
    kind is a selection), no library call, and numpy's error model so that a
    division carries no zero check. Every pixel of every copy costs the rim's
    arithmetic then, and the whole is still 2.4x (one copy) to 3x (three to
    nine) faster than a loop that skipped the flat pixels' sqrt and exp.

    Fast-math is limited to no NaN, no infinity, no signed zero: with all of it,
    numba's cached machine code and the code it compiles in memory rounded
    differently (fused multiply-adds, approximate reciprocals), and a detection
    worker loading the cache disagreed in the last bits with a caller that had
    just compiled — the pipelined mode must give the same bits. 6-16 % slower.
    """
    u, v, A, b0, bx, by, R, s, e1, e2, l1, l2 = p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], \
        p[11]
    inv = 1.0 / (SQRT2 * s)
    norm = 1.0 / (SQRT2PI * s)
    inv_s = 1.0 / s
    weight = 1.0 / sweeps
    # A copy more than FLAT_ERF blur widths inside or outside the rim is flat template, 1 or 0, and all its shape
    # derivatives vanish, to exp(-FLAT_ERF^2) ~ 1e-7 (the erf approximation's own accuracy): it is told by rho^2.
    flat = FLAT_ERF * SQRT2 * s
    inside2 = (R - flat) ** 2 if R > flat else -1.0
    outside2 = (R + flat) ** 2
    Ml1, Ml2 = (1.0 + e1) * l1 + e2 * l2, e2 * l1 + (1.0 - e1) * l2
    pixels = xs.shape[0]
    for row in (0, 1, 2, 6, 7, 8, 9, 10, 11):  # the rows the copies add to; the plane's are written below
        for n in range(pixels):
            J[row, n] = 0.0
    for q in range(sweeps):
        f = (2.0 * q + 1.0) / sweeps - 1.0 if sweeps > 1 else 0.0
        for n in range(pixels):
            # the copy's offset (dx, dy) = d - f l from the pixel, and M (dx, dy) = M d - f M l (M the metric)
            d1, d2 = xs[n] - u, ys[n] - v
            dx, dy = d1 - f * l1, d2 - f * l2
            Mx = (1.0 + e1) * d1 + e2 * d2 - f * Ml1
            My = e2 * d1 + (1.0 - e1) * d2 - f * Ml2
            rho2 = dx * Mx + dy * My
            inside = rho2 <= inside2
            rim = 1.0 if rho2 < outside2 and not inside else 0.0
            rho = math.sqrt(max(rho2, 1e-18))
            near = min(max((R - rho) * inv, -FLAT_ERF), FLAT_ERF)  # the clamp only touches flat copies
            ea = _exp_of_negative(-near * near)
            erf_a = _erf_of_positive(abs(near), ea)
            erf_a = erf_a if near >= 0 else -erf_a
            # the rim's far side: flat to the same accuracy beyond FLAT_ERF (all but the smallest blobs' pixels)
            b = min((R + rho) * inv, FLAT_ERF + 0.5)
            far = b > FLAT_ERF
            eb = 0.0 if far else _exp_of_negative(-b * b)
            erf_b = 1.0 if far else _erf_of_positive(b, eb)
            J[2, n] += 0.5 * (erf_a + erf_b) * rim + (1.0 if inside else 0.0)
            k = (eb - ea) * norm / rho * rim
            J[6, n] += (ea + eb) * norm * rim
            J[7, n] -= ((R - rho) * ea + (R + rho) * eb) * norm * inv_s * rim
            du = -k * Mx
            dv = -k * My
            J[0, n] += du
            J[1, n] += dv
            J[10, n] += f * du
            J[11, n] += f * dv
            J[8, n] += 0.5 * k * (dx * dx - dy * dy)
            J[9, n] += k * dx * dy
    Aw = A * weight
    for n in range(pixels):
        x, y = xs[n], ys[n]
        T = J[2, n] * weight
        J[2, n] = T
        J[3, n] = 1.0
        J[4, n] = x - xc
        J[5, n] = y - yc
        light = A * T
        signal[n] = light
        model = b0 + bx * (x - xc) + by * (y - yc) + light
        w[n] = 1.0 / (var_bg + kappa * max(light, 0.0))
        r[n] = values[n] - model
    for row in (0, 1, 6, 7, 8, 9, 10, 11):
        for n in range(pixels):
            J[row, n] *= Aw


@numba.njit(cache=True, nogil=True)
def _evaluate(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, values: np.ndarray, xc: float, yc: float,
              var_bg: float, kappa: float, sweeps: int, J: np.ndarray, r: np.ndarray, w: np.ndarray,
              signal: np.ndarray) -> None:
    """Residuals, weights, template signal and d(model)/d(params) at the window's pixels: one disc
    (:func:`_evaluate_disc`) or ``sweeps`` copies along its motion (:func:`_evaluate_copies`)."""
    if sweeps == 1:
        _evaluate_disc(p, xs, ys, values, xc, yc, var_bg, kappa, J, r, w, signal)
    else:
        _evaluate_copies(p, xs, ys, values, xc, yc, var_bg, kappa, sweeps, J, r, w, signal)


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, error_model="numpy", inline="always")
def _rim_near_side(x: float, y: float, u: float, v: float, R: float, e1: float, e2: float, inv: float,
                   inside2: float, outside2: float) -> tuple[float, float, float, float, float, bool, float, float,
                                                             float]:
    """A pixel's offset from the disc (dx, dy), its metric image (Mx, My), the elliptical radius rho, whether it is
    inside the flat top, on the rim, and exp(-a^2), erf(a) of the rim's near side a = (R - rho) / (sqrt2 s)."""
    dx, dy = x - u, y - v
    Mx = (1.0 + e1) * dx + e2 * dy
    My = e2 * dx + (1.0 - e1) * dy
    rho2 = dx * Mx + dy * My
    inside = rho2 <= inside2
    rim = 1.0 if rho2 < outside2 and not inside else 0.0
    rho = math.sqrt(max(rho2, 1e-18))
    near = min(max((R - rho) * inv, -FLAT_ERF), FLAT_ERF)
    ea = _exp_of_negative(-near * near)
    erf_a = _erf_of_positive(abs(near), ea)
    return dx, dy, Mx, My, rho, inside, rim, ea, (erf_a if near >= 0 else -erf_a)


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, error_model="numpy", inline="always")
def _rim_far_side(rho: float, R: float, inv: float) -> tuple[float, float]:
    """exp(-b^2) and erf(b) of the rim's far side b = (R + rho) / (sqrt2 s): flat, 0 and 1, beyond FLAT_ERF."""
    b = min((R + rho) * inv, FLAT_ERF + 0.5)
    far = b > FLAT_ERF
    eb = 0.0 if far else _exp_of_negative(-b * b)
    return eb, (1.0 if far else _erf_of_positive(b, eb))


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, error_model="numpy", inline="always")
def _disc_terms(dx: float, dy: float, Mx: float, My: float, rho: float, inside: bool, rim: float, ea: float,
                erf_a: float, eb: float, erf_b: float, R: float, norm: float, inv_s: float,
                A: float) -> tuple[float, float, float, float, float, float, float]:
    """One pixel's template T and the amplitude-scaled derivatives of the model in R, s, u, v, e1, e2 (J's rows
    2, 6, 7, 0, 1, 8, 9), from both sides of the rim."""
    k = (eb - ea) * norm / rho * rim
    return (0.5 * (erf_a + erf_b) * rim + (1.0 if inside else 0.0), ((ea + eb) * norm * rim) * A,
            -(((R - rho) * ea + (R + rho) * eb) * norm * inv_s * rim) * A, (-k * Mx) * A, (-k * My) * A,
            (0.5 * k * (dx * dx - dy * dy)) * A, (k * dx * dy) * A)


@numba.njit(cache=True, fastmath={"nnan", "ninf", "nsz"}, nogil=True, error_model="numpy")
def _evaluate_disc(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, values: np.ndarray, xc: float, yc: float,
                   var_bg: float, kappa: float, J: np.ndarray, r: np.ndarray, w: np.ndarray,
                   signal: np.ndarray) -> None:
    """:func:`_evaluate` for one copy (an unswept disc, most blobs' every pass).

    The same arithmetic in the same order, with what one copy makes trivial left out: its place along the
    sweep is f = 0, so ``d - f l`` is ``d`` and the sweep's rows are zero; the rows need no clearing before
    one copy writes them, and the amplitude's scaling is applied as each is written rather than in a
    third pass. The numbers are the general loop's (up to the sign of a zero, which fast-math's no-signed-
    zeros already leaves to the compiler): 1.8 us a pass over a bench blob's 171 pixels, against 2.35.
    """
    u, v, A, b0, bx, by, R, s, e1, e2 = p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9]
    inv = 1.0 / (SQRT2 * s)
    norm = 1.0 / (SQRT2PI * s)
    inv_s = 1.0 / s
    flat = FLAT_ERF * SQRT2 * s
    inside2 = (R - flat) ** 2 if R > flat else -1.0
    outside2 = (R + flat) ** 2
    pixels = xs.shape[0]
    # The template, then the plane and the weights: one loop that also wrote r, w and signal did not vectorise.
    # The rim's far side, b = (R + rho) / (sqrt2 s), is flat (0 and 1) beyond FLAT_ERF for all but the pixels
    # within ~FLAT_ERF sqrt2 s - R of a small disc's centre: every pixel is computed without it, then those few
    # again with it (listed first: a conditional loop body was vectorised, every pixel paying for it), the same
    # arithmetic. Its exp and erf were a third of the loop's work.
    for n in range(pixels):
        dx, dy, Mx, My, rho, inside, rim, ea, erf_a = _rim_near_side(xs[n], ys[n], u, v, R, e1, e2, inv, inside2,
                                                                       outside2)
        (J[2, n], J[6, n], J[7, n], J[0, n], J[1, n], J[8, n],
         J[9, n]) = _disc_terms(dx, dy, Mx, My, rho, inside, rim, ea, erf_a, 0.0, 1.0, R, norm, inv_s, A)
    # The far side may not be flat where rho <= reach; rho^2 >= (1 - |e|)(dx^2 + dy^2) (the metric's smaller
    # eigenvalue), so no pixel farther than within2 from the centre needs it: a margin of 1 % and 1e-9 px^2
    # covers the rounding of rho and of the test itself, and a metric not positive definite lists every pixel.
    reach = max(FLAT_ERF / inv - R, 0.0)
    shrink = 1.0 - math.sqrt(e1 * e1 + e2 * e2)
    within2 = (1.01 * reach * reach + 1e-9) / shrink if shrink > 1e-3 else np.inf
    central = np.empty(pixels, np.int64)
    count = 0
    for n in range(pixels):
        dx, dy = xs[n] - u, ys[n] - v
        central[count] = n
        count += dx * dx + dy * dy <= within2
    for m in range(count):
        n = central[m]
        dx, dy, Mx, My, rho, inside, rim, ea, erf_a = _rim_near_side(xs[n], ys[n], u, v, R, e1, e2, inv, inside2,
                                                                       outside2)
        eb, erf_b = _rim_far_side(rho, R, inv)
        (J[2, n], J[6, n], J[7, n], J[0, n], J[1, n], J[8, n],
         J[9, n]) = _disc_terms(dx, dy, Mx, My, rho, inside, rim, ea, erf_a, eb, erf_b, R, norm, inv_s, A)
    for n in range(pixels):
        x, y = xs[n], ys[n]
        T = J[2, n]
        J[3, n] = 1.0
        J[4, n] = x - xc
        J[5, n] = y - yc
        J[10, n] = 0.0
        J[11, n] = 0.0
        light = A * T
        signal[n] = light
        model = b0 + bx * (x - xc) + by * (y - yc) + light
        w[n] = 1.0 / (var_bg + kappa * max(light, 0.0))
        r[n] = values[n] - model


@numba.njit(cache=True, fastmath=True, nogil=True)
def _gram_rows(J: np.ndarray, w: np.ndarray, r: np.ndarray, A: int, B: int, H: np.ndarray, g: np.ndarray) -> None:
    """Rows A, A+1 by columns B..B+3 of ``H = sum_n w_n J[:, n] J[:, n]^T`` (those on or above the diagonal, mirrored
    below it), and where B == A also ``g[A:A+2] = sum_n w_n J[A:A+2, n] r_n``.

    Eight sums over one pass of the pixels, four pixels at a time in vector instructions: each pixel's seven
    loads feed eight multiply-adds. A 4x4 block's sixteen sums, with its loads, did not fit the sixteen vector
    registers, and spilling them made the whole information 1.44x as slow (1.65 us against 1.15 on 171
    pixels); the sums are the same.
    """
    s00 = s01 = s02 = s03 = s10 = s11 = s12 = s13 = 0.0
    g0 = g1 = 0.0
    for n in range(w.shape[0]):
        a0, a1 = w[n] * J[A, n], w[n] * J[A + 1, n]
        b0, b1, b2, b3 = J[B, n], J[B + 1, n], J[B + 2, n], J[B + 3, n]
        s00 += a0 * b0
        s01 += a0 * b1
        s02 += a0 * b2
        s03 += a0 * b3
        s10 += a1 * b0
        s11 += a1 * b1
        s12 += a1 * b2
        s13 += a1 * b3
        if A == B:  # the same for every pixel: the compiler takes it out of the loop
            g0 += a0 * r[n]
            g1 += a1 * r[n]
    block = ((s00, s01, s02, s03), (s10, s11, s12, s13))
    for i in range(2):
        for j in range(4):
            if B + j >= A + i:
                H[A + i, B + j] = block[i][j]
                H[B + j, A + i] = block[i][j]
    if A == B:
        g[A], g[A + 1] = g0, g1


@numba.njit(cache=True, fastmath=True, nogil=True)
def _gram_diagonal(J: np.ndarray, w: np.ndarray, r: np.ndarray, A: int, H: np.ndarray, g: np.ndarray) -> None:
    """The 2x2 diagonal block ``H[A:A+2, A:A+2]`` and ``g[A:A+2]`` (:func:`_gram_rows`' sums, three of four)."""
    s00 = s01 = s11 = 0.0
    g0 = g1 = 0.0
    for n in range(w.shape[0]):
        a0, a1 = w[n] * J[A, n], w[n] * J[A + 1, n]
        b0, b1 = J[A, n], J[A + 1, n]
        s00 += a0 * b0
        s01 += a0 * b1
        s11 += a1 * b1
        g0 += a0 * r[n]
        g1 += a1 * r[n]
    H[A, A], H[A, A + 1], H[A + 1, A], H[A + 1, A + 1] = s00, s01, s01, s11
    g[A], g[A + 1] = g0, g1


@numba.njit(cache=True, fastmath=True, nogil=True)
def _gram(J: np.ndarray, w: np.ndarray, r: np.ndarray, H: np.ndarray, g: np.ndarray) -> None:
    """``H = J W J^T`` and ``g = J W r`` for the (N_PARAMS, pixels) Jacobian and weights w: the upper triangle two
    rows at a time (:func:`_gram_rows`), from the diagonal on in blocks of four columns, a pair of rows that starts
    mid-block with its own 2x2 diagonal (:func:`_gram_diagonal`)."""
    for A in range(0, N_PARAMS, 2):
        first = A
        if A % 4 == 2:
            _gram_diagonal(J, w, r, A, H, g)
            first = A + 2
        for B in range(first, N_PARAMS, 4):
            _gram_rows(J, w, r, A, B, H, g)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _information(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, values: np.ndarray, xc: float, yc: float,
                 var_bg: float, kappa: float, s0: float, sweeps: int, H: np.ndarray, g: np.ndarray, J: np.ndarray,
                 r: np.ndarray, w: np.ndarray, signal: np.ndarray, w_ref: np.ndarray) -> tuple[float, float]:
    """The Gauss–Newton information H = J^T W J (+ priors) and gradient g = J^T W r.

    Returns the cost (chi2 with the weights at p, plus the priors) and the same
    residuals' cost under the weights ``w_ref`` (another point's; ``w`` itself
    gives the cost twice).

    H and g are summed by :func:`_gram`; an unswept disc's sweep rows are zero
    and cost their share of the last blocks, less than splitting them off would.
    """
    pixels = xs.shape[0]
    _evaluate(p, xs, ys, values, xc, yc, var_bg, kappa, sweeps, J, r, w, signal)
    chi2 = chi2_ref = 0.0
    for n in range(pixels):
        chi2 += w[n] * r[n] * r[n]
        chi2_ref += w_ref[n] * r[n] * r[n]
    _gram(J, w, r, H, g)
    ds = (p[7] - s0) / S_PRIOR_SIGMA
    H[7, 7] += 1.0 / (S_PRIOR_SIGMA * S_PRIOR_SIGMA)
    g[7] -= ds / S_PRIOR_SIGMA
    prior = ds * ds
    for a, width in ((8, E_PRIOR_SIGMA), (9, E_PRIOR_SIGMA), (10, SWEEP_PRIOR_PX), (11, SWEEP_PRIOR_PX)):
        H[a, a] += 1.0 / (width * width)
        g[a] -= p[a] / (width * width)
        prior += (p[a] / width) ** 2
    return chi2 + prior, chi2_ref + prior


@numba.njit(cache=True, nogil=True)
def _clamp(p: np.ndarray) -> None:
    p[6] = max(p[6], 0.05)
    p[7] = min(max(p[7], S_BOUNDS[0]), S_BOUNDS[1])
    norm = math.sqrt(p[8] * p[8] + p[9] * p[9])
    if norm > E_BOUND:
        p[8] *= E_BOUND / norm
        p[9] *= E_BOUND / norm


@numba.njit(cache=True, nogil=True)
def _window_pixels(grey: np.ndarray, owner: np.ndarray, k: int, x0: int, y0: int, x1: int, y1: int,
                   saturation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates and grey levels of a window's usable pixels: not saturated, not of or next to another blob
    (``owner``: the window's :func:`window_owners`)."""
    h, w = y1 - y0 + 1, x1 - x0 + 1
    use = np.ones((h, w), np.bool_)
    # the window's corners are background far from a round blob: keep the inscribed ellipse (plus a pixel)
    cy, cx = 0.5 * (h - 1), 0.5 * (w - 1)
    ry, rx = 0.5 * h + 0.5, 0.5 * w + 0.5
    # ((j - cy) / ry) ** 2 + ((i - cx) / rx) ** 2, its quotients once per row and column (an exact integer test
    # would differ from it on the rim, where the rounding decides)
    across = np.empty(w)
    for i in range(w):
        across[i] = ((i - cx) / rx) ** 2
    for j in range(h):
        down = ((j - cy) / ry) ** 2
        for i in range(w):
            if down + across[i] > 1.0:
                use[j, i] = False
                continue
            o = owner[j, i]
            if o >= 0 and o != k:
                for jj in range(max(j - 2, 0), min(j + 3, h)):
                    for ii in range(max(i - 2, 0), min(i + 3, w)):
                        use[jj, ii] = False
            elif grey[y0 + j, x0 + i] >= saturation:
                use[j, i] = False
    count = 0
    for j in range(h):
        for i in range(w):
            if use[j, i]:
                count += 1
    xs, ys, values = np.empty(count), np.empty(count), np.empty(count)
    n = 0
    for j in range(h):
        for i in range(w):
            if use[j, i]:
                xs[n], ys[n], values[n] = x0 + i, y0 + j, grey[y0 + j, x0 + i]
                n += 1
    return xs, ys, values


@numba.njit(cache=True, nogil=True)
def _inverse(H: np.ndarray) -> np.ndarray:
    """H^-1; a window with too few usable pixels (saturated, crowded, no light) leaves parameters undetermined,
    which a ridge of 1e-9 of the largest information then pins to their priors."""
    return _ridged_inverse_columns(H, N_PARAMS)


@numba.njit(cache=True, nogil=True)
def _ridged_inverse_columns(H: np.ndarray, count: int) -> np.ndarray:
    """The first ``count`` columns of :func:`_inverse`'s H^-1, ridged alike."""
    ridged = H.copy()
    ridge = 1e-9 * max(np.max(np.diag(H)), 1e-12)
    for a in range(N_PARAMS):
        ridged[a, a] += ridge
    L, positive = cholesky(ridged)
    if not positive:
        return np.ascontiguousarray(np.linalg.pinv(ridged)[:, :count])
    return cholesky_inverse_columns(L, count)


@numba.njit(cache=True, nogil=True)
def _centre_covariance(H: np.ndarray, J: np.ndarray, w: np.ndarray, r: np.ndarray) -> tuple[float, float, float]:
    """The centre's covariance (var_u, var_v, cov_uv): the (u, v) block of H^-1, or of the sandwich
    ``H^-1 J^T W diag(r^2) W J H^-1`` (the same covariance from the residuals themselves) where that is the larger.
    Where the noise model falls short (shot noise not yet learned, a saturated edge) the sandwich is the larger,
    and then it is the one reported; where the model holds the two agree, up to the sandwich's own noise.

    Only the centre's two columns c_u, c_v of H^-1 are solved for (:func:`_inverse`'s numbers), and the
    sandwich's block is ``a a^T`` with ``a = [c_u, c_v]^T J W diag(r)``: the whole 12x12 inverse and sandwich,
    three BLAS products, cost ten times this, a sixth of a blob's fit.
    """
    columns = _ridged_inverse_columns(H, 2)
    var_u, var_v, cov_uv = columns[0, 0], columns[1, 1], columns[0, 1]
    pixels = w.shape[0]
    # a's two rows parameter by parameter, pixels innermost (J's rows are contiguous): each pixel's sums run in the
    # parameters' order as in a loop over pixels outermost, the same numbers, four pixels at a time
    a_u, a_v = np.zeros(pixels), np.zeros(pixels)
    for j in range(N_PARAMS):
        c_u, c_v = columns[j, 0], columns[j, 1]
        for n in range(pixels):
            a_u[n] += c_u * J[j, n]
            a_v[n] += c_v * J[j, n]
    s_uu = s_vv = s_uv = 0.0
    for n in range(pixels):
        weight = w[n] * r[n]
        u_n, v_n = a_u[n] * weight, a_v[n] * weight
        s_uu += u_n * u_n
        s_vv += v_n * v_n
        s_uv += u_n * v_n
    if s_uu + s_vv > var_u + var_v:
        return s_uu, s_vv, s_uv
    return var_u, var_v, cov_uv


@numba.njit(cache=True, nogil=True)
def _solve_into(A: np.ndarray, b: np.ndarray, L: np.ndarray, y: np.ndarray, x: np.ndarray) -> None:
    """x = A^-1 b for the damped (positive definite) information, with the factor L (upper triangle zero) and y
    as workspace; through the ridged inverse should rounding say otherwise."""
    if cholesky_into(A, L):
        cholesky_solve_into(L, b, y, x)
    else:
        x[:] = _inverse(A) @ b


@numba.njit(cache=True, nogil=True)
def _start(p: np.ndarray, moment: np.ndarray, background: float, s0: float, longest_sweep: float) -> None:
    """Fill p with a first guess from a component's moments: a disc on an elliptical metric, swept by at most
    ``longest_sweep`` (half-length, px; 0: not swept) along the major axis, the metric keeping the rest of the
    elongation."""
    mu20, mu02, mu11 = moment[5], moment[6], moment[7]
    trace = max(mu20 + mu02, 1e-6)
    spread = math.sqrt(0.25 * (mu20 - mu02) ** 2 + mu11 * mu11)
    major, minor = 0.5 * trace + spread, max(0.5 * trace - spread, 1e-6)
    p[:] = 0.0
    p[0], p[1] = moment[3], moment[4]
    # the elongation of the moments (a round blob's are noisy: a weak prior holds them near zero)
    p[8] = (mu02 - mu20) / trace
    p[9] = -2.0 * mu11 / trace
    half = 0.0
    if longest_sweep > 0.0:
        # a sweep of half-length l along the major axis adds l^2 / 3 to the variance along it; the metric keeps
        # the rest of the elongation, (major - minor) / (major + minor) of the reduced axes
        half = min(math.sqrt(3.0 * max(major - minor, 0.0)), longest_sweep)
        angle = 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)
        p[10], p[11] = half * math.cos(angle), half * math.sin(angle)
        kept = max(major - half * half / 3.0, minor)
        scale = (kept - minor) / (kept + minor) / max(2.0 * spread / trace, 1e-12)
        p[8] *= scale
        p[9] *= scale
        major = kept
    second = max(math.sqrt(major * minor), 0.05)
    s = min(s0, 0.9 * math.sqrt(second))
    R = 2.0 * math.sqrt(max(second - s * s, 0.01))
    p[6], p[7] = R, s
    _clamp(p)
    p[2] = max(moment[2], 1.0) / max(math.erf(R / (SQRT2 * s)), 1e-3)
    p[2] *= max(half / max(R, 0.5), 1.0)  # a long sweep dims the peak
    p[3] = background


@numba.njit(cache=True, nogil=True)
def _sweep_count(half: float, s0: float) -> int:
    """Copies of the disc for a sweep of half-length ``half``: odd (one at the centre), at most
    ``SWEEP_SPACING_SIGMAS`` blur sigmas apart, and at least three (a sweep shrunk to nothing still has its
    derivatives)."""
    return min(1 + 2 * max(int(math.ceil(half / (SWEEP_SPACING_SIGMAS * s0))), 1), MAX_SWEEPS)


def _levenberg_marquardt_kernel(adaptive: bool) -> Callable[..., tuple[float, float]]:
    """The Levenberg–Marquardt loop, compiled for a fixed count of copies (``adaptive`` False: a disc) or for one
    that follows the sweep (a swept disc). Two compilations of one loop: a count that may change from pass to pass
    keeps the compiler from specialising the fixed one, whose fits were then 10% slower on the bench's frames.
    """
    @numba.njit(cache=True, nogil=True)
    def levenberg_marquardt(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, values: np.ndarray, xc: float, yc: float,
                             var_bg: float, kappa: float, s0: float, sweeps: int, H: np.ndarray, g: np.ndarray,
                             J: np.ndarray, r: np.ndarray, w: np.ndarray, signal: np.ndarray,
                             damping: float) -> tuple[float, float]:
        """Fit p in place from the initial damping; returns (cost, converged), with H, g, J, r, w, signal
        evaluated at the solution (under its own number of copies, for a swept disc).

        ``adaptive``, a swept disc's copies follow its sweep: each trial is evaluated
        with :func:`_sweep_count` copies of its own sweep's length, so a sweep that
        grows from the short start keeps its copies dense and one that stays short
        costs a few copies a pass. The cost a trial is judged against was then
        computed with the current point's count: the two templates differ by the
        comb's ripple (``SWEEP_SPACING_SIGMAS``), and only in a step where the
        count changes, which it does not near convergence.

        A trial is judged by its residuals under the current point's weights, the
        objective its Gauss–Newton step minimises: the weights follow the model
        (shot noise), and judged under its own, a step that brings the parameters
        closer to the fixed point where weights and fit agree can cost more and
        be refused over and over, which stalled one fit in twelve (on generated two-body scenes) short of it.
        """
        trial = np.empty(N_PARAMS)
        H_trial = np.empty((N_PARAMS, N_PARAMS))
        g_trial = np.empty(N_PARAMS)
        w_current = np.empty_like(w)
        # each pass's damped system, its factor and solution, allocated once (three allocations a pass otherwise)
        damped = np.empty((N_PARAMS, N_PARAMS))
        factor = np.zeros((N_PARAMS, N_PARAMS))
        forward, step = np.empty(N_PARAMS), np.empty(N_PARAMS)
        lam = damping
        cost, _ = _information(p, xs, ys, values, xc, yc, var_bg, kappa, s0, sweeps, H, g, J, r, w, signal, w)
        converged = 0.0
        current = True  # r, w, signal were evaluated at p
        for _ in range(MAX_ITERATIONS):
            damped[:, :] = H
            for a in range(N_PARAMS):
                damped[a, a] += lam * max(H[a, a], 1e-12) + 1e-12
            _solve_into(damped, g, factor, forward, step)
            if lam <= DECREMENT_DAMPING and np.dot(g, step) < CONVERGED_DECREMENT:
                converged = 1.0
                break
            for a in range(N_PARAMS):
                trial[a] = p[a] + step[a]
            _clamp(trial)
            if current:
                w_current[:] = w
            trial_sweeps = sweeps
            if adaptive:
                trial_sweeps = _sweep_count(math.sqrt(trial[10] * trial[10] + trial[11] * trial[11]), s0)
            # one pass gives the trial's cost and, if it is taken, the next step's information
            trial_cost, trial_cost_now = _information(trial, xs, ys, values, xc, yc, var_bg, kappa, s0, trial_sweeps,
                                                      H_trial, g_trial, J, r, w, signal, w_current)
            if trial_cost_now <= cost:
                p[:] = trial
                H[:, :] = H_trial
                g[:] = g_trial
                cost = trial_cost
                sweeps = trial_sweeps
                current = True
                lam = max(lam * 0.2, 1e-7)
                if abs(step[0]) < CONVERGED_PX and abs(step[1]) < CONVERGED_PX:
                    converged = 1.0
                    break
            else:
                current = False
                lam *= 10.0
        if not current:  # the last pass was a rejected trial's
            _information(p, xs, ys, values, xc, yc, var_bg, kappa, s0, sweeps, H, g, J, r, w, signal, w)
        return cost, converged

    return levenberg_marquardt


_levenberg_marquardt = _levenberg_marquardt_kernel(False)
_levenberg_marquardt_swept = _levenberg_marquardt_kernel(True)


@numba.njit(cache=True, nogil=True)
def _centroid(p: np.ndarray, grey: np.ndarray, owner: np.ndarray, k: int, x0: int, y0: int, x1: int, y1: int,
              xc: float, yc: float, var_bg: float, kappa: float, stats: np.ndarray) -> None:
    """Centre of the light above the fitted background plane, over the blob's own (above-threshold) pixels
    (``owner``: the window's :func:`window_owners`).

    Into p[0:2], and its covariance into stats[0:3]:
    ``var(u) = sum v_i (x_i - u)^2 / (sum (I_i - b_i))^2`` with each pixel's noise
    variance v_i. Only the thresholded pixels: the window's background ring
    would add its noise and nothing else.
    """
    b0, bx, by = p[3], p[4], p[5]
    total = sx = sy = 0.0
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            if owner[y - y0, x - x0] != k:
                continue
            light = grey[y, x] - (b0 + bx * (x - xc) + by * (y - yc))
            total += light
            sx += light * x
            sy += light * y
    total = max(total, 1e-9)
    u, v = sx / total, sy / total
    vu = vv = cuv = 0.0
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            if owner[y - y0, x - x0] != k:
                continue
            light = max(grey[y, x] - (b0 + bx * (x - xc) + by * (y - yc)), 0.0)
            variance = var_bg + kappa * light
            vu += variance * (x - u) ** 2
            vv += variance * (y - v) ** 2
            cuv += variance * (x - u) * (y - v)
    p[0], p[1] = u, v
    stats[0], stats[1], stats[2] = vu / total**2, vv / total**2, cuv / total**2


@numba.njit(cache=True, nogil=True)
def _has_saturated(grey: np.ndarray, x0: int, y0: int, x1: int, y1: int, saturation: float) -> bool:
    for j in range(y0, y1 + 1):
        for i in range(x0, x1 + 1):
            if grey[j, i] >= saturation:
                return True
    return False


@numba.njit(cache=True, nogil=True)
def window_owners(points: np.ndarray, labels: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """The component of each pixel of the window ``x0..x1, y0..y1`` (-1: none), from the (n, 2) ``(x, y)``
    foreground pixels in raster order and their labels: the window's rows are one run of that list.

    Per window, not an image-sized map of owners: such a map (2.5 MB a camera at 640x480, in int64) was written
    and read at scattered rows, a cache line from memory each, where these patches stay in the cache (the bench's
    stream: its fastest laps ~1% faster, the same blobs bit for bit).
    """
    owner = np.full((y1 - y0 + 1, x1 - x0 + 1), -1, np.int64)
    rows = points[:, 1]
    for i in range(np.searchsorted(rows, y0), np.searchsorted(rows, y1, side="right")):
        x = points[i, 0]
        if x0 <= x <= x1:
            owner[points[i, 1] - y0, x - x0] = labels[i]
    return owner


@numba.njit(cache=True, nogil=True)
def fit_blobs(grey: np.ndarray, points: np.ndarray, labels: np.ndarray, moments: np.ndarray,
              chosen: np.ndarray, background: float, var_bg: float, kappa: float, s0: float,
              margin: int, saturation: float) -> tuple[np.ndarray, np.ndarray]:
    """Fit the image model around each chosen component (``points`` in raster order, as
    :func:`label_foreground` takes them).

    Returns ``(params, stats)``: params (K, 12) as in the module docstring;
    stats (K, 8): var_u, var_v, cov_uv (the centre's covariance, px^2), chi2,
    pixels used, converged (1, 0; 2: the centroid stands in for a model that does not fit), and the shot-noise sums
    ``sum (r^2 - var_bg) signal`` and ``sum signal^2`` for the caller's estimate of kappa.
    """
    height, width = grey.shape
    count = chosen.shape[0]
    params = np.zeros((count, N_PARAMS))
    stats = np.zeros((count, 8))
    H = np.zeros((N_PARAMS, N_PARAMS))
    g = np.zeros(N_PARAMS)
    for n in range(count):
        k = chosen[n]
        x0 = int(max(moments[k, 8] - margin, 0))
        y0 = int(max(moments[k, 9] - margin, 0))
        x1 = int(min(moments[k, 10] + margin, width - 1))
        y1 = int(min(moments[k, 11] + margin, height - 1))
        owner = window_owners(points, labels, x0, y0, x1, y1)
        xs, ys, values = _window_pixels(grey, owner, k, x0, y0, x1, y1, saturation)
        pixels = xs.shape[0]
        J = np.empty((N_PARAMS, pixels))
        r, w, signal = np.empty(pixels), np.empty(pixels), np.empty(pixels)
        xc, yc = moments[k, 3], moments[k, 4]
        mu20, mu02, mu11 = moments[k, 5], moments[k, 6], moments[k, 7]
        trace = max(mu20 + mu02, 1e-6)
        spread = math.sqrt(0.25 * (mu20 - mu02) ** 2 + mu11 * mu11)
        major, minor = 0.5 * trace + spread, max(0.5 * trace - spread, 1e-6)
        p = params[n]
        _start(p, moments[k], background, s0, 0.0)
        if pixels <= N_PARAMS:
            continue  # nothing to fit: the moments stand, unconverged
        disc = 1  # copies of an unswept disc
        cost, converged = _levenberg_marquardt(p, xs, ys, values, xc, yc, var_bg, kappa, s0, disc, H, g, J, r, w,
                                               signal, ELLIPSE_DAMPING)
        if major > 1.5 * minor:
            # Elongated: an oblique disc (an ellipse) or a disc swept by motion (a stadium). Their moments are
            # alike and each start can stall in the other's shape, so both are fitted and the better kept.
            # The swept fit starts from the better (by cost) of two guesses: the moments' elongation all sweep, and
            # a sweep one blur sigma long with the rest of it an oblique disc. The second is the common elongated
            # blob, a disc seen obliquely, whose fit shrinks the sweep to a pixel or less: on the generated scene
            # of big discs (seed 78) it took 10.5 passes a fit of up to 21 copies from the first, 6.9 of three to
            # five from the second. A long sweep is reached from either (to first order the template depends on
            # l^2, and a Gauss–Newton step in l is then Newton's square-root iteration: 0.7, 3.4, 5.6, 6.2 px for
            # a disc swept 12 px), but a small disc swept far can stall on the way (at a half-length of 3.6 px of
            # its 4.7), which the first guess, then the cheaper, avoids.
            H_swept, g_swept = np.empty((N_PARAMS, N_PARAMS)), np.empty(N_PARAMS)
            J_swept = np.empty((N_PARAMS, pixels))
            r_swept, w_swept, signal_swept = np.empty(pixels), np.empty(pixels), np.empty(pixels)
            swept = np.empty(N_PARAMS)
            candidate = np.empty(N_PARAMS)
            best = np.inf
            swept_copies = 0
            for longest in (s0, np.inf):
                _start(candidate, moments[k], background, s0, longest)
                copies = _sweep_count(math.sqrt(candidate[10] ** 2 + candidate[11] ** 2), s0)
                start_cost, _ = _information(candidate, xs, ys, values, xc, yc, var_bg, kappa, s0, copies, H_swept,
                                             g_swept, J_swept, r_swept, w_swept, signal_swept, w_swept)
                if start_cost < best:
                    best, swept_copies = start_cost, copies
                    swept[:] = candidate
            swept_cost, swept_converged = _levenberg_marquardt_swept(
                swept, xs, ys, values, xc, yc, var_bg, kappa, s0, swept_copies, H_swept, g_swept, J_swept, r_swept,
                w_swept, signal_swept, SWEPT_DAMPING)
            if swept_cost < cost:
                p[:] = swept
                cost, converged = swept_cost, swept_converged
                H[:, :], J, r, w, signal = H_swept, J_swept, r_swept, w_swept, signal_swept
        if cost / max(pixels - N_PARAMS, 1.0) > CENTROID_CHI2 and pixels > 4 * N_PARAMS:
            # The model cannot describe this blob (a big disc bent by a strong lens near the image's edge, say):
            # its centre of symmetry is then not where the image's light is. The centroid of the light above
            # the fitted background is, whatever the shape, at a little more noise; it is reported instead.
            fitted_u, fitted_v = p[0], p[1]
            _centroid(p, grey, owner, k, x0, y0, x1, y1, xc, yc, var_bg, kappa, stats[n])
            # the two estimates' disagreement is a bias neither variance knows of: it joins the uncertainty
            disagreement = 0.5 * ((p[0] - fitted_u) ** 2 + (p[1] - fitted_v) ** 2)
            stats[n, 0] += disagreement
            stats[n, 1] += disagreement
            stats[n, 3] = cost
            stats[n, 4] = pixels
            stats[n, 5] = 2.0
            continue
        stats[n, 0], stats[n, 1], stats[n, 2] = _centre_covariance(H, J, w, r)
        shot_num = 0.0
        shot_den = 0.0
        saturated = (x1 - x0 + 1) * (y1 - y0 + 1) > 0 and _has_saturated(grey, x0, y0, x1, y1, saturation)
        for m in range(pixels):
            light = max(signal[m], 0.0)
            shot_num += (r[m] * r[m] - var_bg) * light
            shot_den += light * light
        if saturated:  # a saturated blob's edge residuals are mostly the model's, not the sensor's
            shot_num = shot_den = 0.0
        stats[n, 3] = cost
        stats[n, 4] = pixels
        stats[n, 5] = converged
        stats[n, 6] = shot_num * pixels / max(pixels - N_PARAMS, 1.0)
        stats[n, 7] = shot_den
    return params, stats


@numba.njit(cache=True, nogil=True)
def detect_blobs(grey: np.ndarray, stride: int, fixed_threshold: float, threshold_sigmas: float, min_contrast: float,
                 kappa: float, min_area: float, max_area: float, min_peak: float, max_elongation: float, max_blobs: int,
                 cluttered_blobs: int, centroids: bool, psf_sigma: float, margin: int, sigma_floor: float,
                 saturated_floor: float):
    """One frame's blobs: its background, noise and threshold (:func:`frame_level`; ``fixed_threshold`` NaN for
    ``auto``), the foreground above the threshold (as :func:`foreground_points`, above the integer grey level
    ``floor(min(threshold, 254))``, as ``cv2.threshold`` compares 8-bit pixels, so that saturation is
    foreground), components, the choice among them, and per blob either the model fit or the centroid.

    Returns ``(uv, radius, area, peak, score, sigma, cluttered, fitted, shot_sums, background, noise)``, the
    fields of ``mmtrack.detect.Blobs`` (``cluttered``: the candidates' count when there were more than
    ``cluttered_blobs``, else 0); ``fitted`` whether the model was fitted, and then ``shot_sums`` the converged
    fits' ``sum (r^2 - var_bg) signal`` and ``sum signal^2`` for the caller's estimate of kappa. One call a
    frame: the five kernels and the numpy steps between them cost ~35 us a frame in calls and small arrays.
    """
    empty = np.zeros(0)
    shot_sums = np.zeros(2)
    brightest, background, noise, threshold = frame_level(grey, stride, fixed_threshold, threshold_sigmas,
                                                          min_contrast)
    points = _lit_points(grey, int(math.floor(min(threshold, 254.0))), brightest)
    if points.shape[0] == 0:
        return np.zeros((0, 2)), empty, empty, empty, empty, empty, 0, False, shot_sums, background, noise
    labels, count = label_foreground(points)
    moments = component_moments(grey, points, labels, count, background)
    chosen, cluttered = choose_components(moments, min_area, max_area, min_peak, max_elongation, max_blobs,
                                          cluttered_blobs)
    n = chosen.shape[0]
    if n == 0:
        return np.zeros((0, 2)), empty, empty, empty, empty, empty, 0, False, shot_sums, background, noise
    area, peak, score = np.empty(n), np.empty(n), np.empty(n)
    floor = np.empty(n)
    for i in range(n):
        k = chosen[i]
        area[i], score[i], peak[i] = moments[k, 0], moments[k, 1], moments[k, 2]
        floor[i] = saturated_floor if peak[i] + background >= 255 else sigma_floor
    uv = np.empty((n, 2))
    radius, sigma = np.empty(n), np.empty(n)
    if centroids or cluttered:
        for i in range(n):
            k = chosen[i]
            uv[i, 0], uv[i, 1] = moments[k, 3], moments[k, 4]
            radius[i] = 2.0 * np.sqrt(max(0.5 * (moments[k, 5] + moments[k, 6]), 0.0))
            sigma[i] = np.sqrt(noise**2 * moments[k, 13] / score[i] ** 2 + floor[i] ** 2)
        return uv, radius, area, peak, score, sigma, cluttered, False, shot_sums, background, noise
    params, stats = fit_blobs(grey, points, labels, moments, chosen, background, noise**2, kappa, psf_sigma, margin,
                              255.0)
    for i in range(n):
        uv[i, 0], uv[i, 1] = params[i, 0], params[i, 1]
        sigma[i] = np.sqrt(0.5 * (stats[i, 0] + stats[i, 1]) + floor[i] ** 2)
        radius[i] = 2.0 * np.sqrt(params[i, 6] ** 2 / 4 + params[i, 7] ** 2)
        if stats[i, 5] == 1:  # a fit that converged (not one the centroid stood in for)
            shot_sums[0] += stats[i, 6]
            shot_sums[1] += stats[i, 7]
    return uv, radius, area, peak, score, sigma, cluttered, True, shot_sums, background, noise


@numba.njit(cache=True, nogil=True)
def _histogram_quantile(counts: np.ndarray, first_edge: float, level: float, total: float) -> float:
    """Quantile of integer data from its histogram (whose counts sum to ``total``), each value spread evenly over
    its unit bin."""
    target = level * total
    cumulative = 0.0
    for i in range(len(counts)):
        if counts[i] > 0 and cumulative + counts[i] >= target:
            return first_edge + i + (target - cumulative) / counts[i]
        cumulative += counts[i]
    return first_edge + len(counts)


#: sub-histograms a row's samples are counted into in turn: consecutive samples of a flat background hit the same
#: bin, and each increment waits for the one before it (store to load); a 640x480 frame's statistics took 9.3 us
#: in cache with one histogram, 8.0 with four
_HISTOGRAM_LANES = 4


@numba.njit(cache=True, nogil=True, inline="always")
def _sample_row(grey: np.ndarray, v: int, stride: int, levels: np.ndarray, differences: np.ndarray) -> int:
    """Row v's grid pixels into the (lanes, bins) integer histograms of levels and of differences to their right
    neighbours, sample k into lane k mod lanes."""
    n = 0
    for u in range(0, grey.shape[1] - 1, stride):
        value = grey[v, u]
        lane = n % _HISTOGRAM_LANES
        levels[lane, value] += 1
        differences[lane, int(value) - int(grey[v, u + 1]) + 255] += 1
        n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _statistics(levels: np.ndarray, differences: np.ndarray, n: int) -> tuple[float, float, float, float, float]:
    """The quantiles of :func:`sample_statistics` from its lanes' counts (summed: exact, as the float counts of
    one histogram were)."""
    level_counts = np.zeros(levels.shape[1])
    difference_counts = np.zeros(differences.shape[1])
    for lane in range(levels.shape[0]):
        for i in range(levels.shape[1]):
            level_counts[i] += levels[lane, i]
        for i in range(differences.shape[1]):
            difference_counts[i] += differences[lane, i]
    # both histograms count the n samples: their sums are n exactly (integers, well below 2^53), which the quantiles
    # summed again before, serially, a third of this function's time
    total = float(n)
    return (_histogram_quantile(level_counts, -0.5, 0.75, total), _histogram_quantile(level_counts, -0.5, 0.90, total),
            _histogram_quantile(difference_counts, -255.5, 0.25, total),
            _histogram_quantile(difference_counts, -255.5, 0.75, total), level_counts[0] / max(n, 1))


@numba.njit(cache=True, nogil=True)
def sample_statistics(grey: np.ndarray, stride: int) -> tuple[float, float, float, float, float]:
    """On a sparse grid of pixels and their right neighbours: (q75, q90 of the levels, q25, q75 of the
    neighbour differences, fraction of black pixels) — what :func:`background_and_noise` reads the
    background and the noise from, in one pass instead of a dozen array calls."""
    levels = np.zeros((_HISTOGRAM_LANES, 256), np.int64)
    differences = np.zeros((_HISTOGRAM_LANES, 511), np.int64)
    n = 0
    for v in range(0, grey.shape[0], stride):
        n += _sample_row(grey, v, stride, levels, differences)
    return _statistics(levels, differences, n)


#: standard-normal quantiles: z(0.90) - z(0.75), and z(0.75)
UPPER_QUANTILE_SPAN = 0.6071
Z75 = 0.6745
IQR_TO_SIGMA = 1.349


@numba.njit(cache=True, nogil=True)
def background_and_noise(q75: float, q90: float, difference_q25: float, difference_q75: float,
                         black: float) -> tuple[float, float]:
    """``mmtrack.detect.background_and_noise`` from a frame's :func:`sample_statistics`."""
    if black > 0.1:
        noise = (q90 - q75) / UPPER_QUANTILE_SPAN
    else:
        noise = (difference_q75 - difference_q25) / IQR_TO_SIGMA / math.sqrt(2.0)
    noise = max(noise, 0.5)
    return q75 - Z75 * noise, noise


@numba.njit(cache=True, nogil=True)
def threshold_for(background: float, noise: float, fixed: float, sigmas: float, min_contrast: float) -> float:
    """``mmtrack.detect.threshold_for``: ``fixed`` where it is a number, else ``auto`` (NaN)."""
    if math.isnan(fixed):
        return background + max(sigmas * noise, min_contrast)
    return fixed


@numba.njit(cache=True, nogil=True)
def frame_level(grey: np.ndarray, stride: int, fixed: float, sigmas: float,
                min_contrast: float) -> tuple[np.ndarray, float, float, float]:
    """Each row's brightest pixel, and the frame's background, noise and threshold, in one pass over the rows.

    The grid rows are sampled (:func:`sample_statistics`, the same numbers) as their maxima are taken, while
    each row is in the cache: apart, the sample's scattered rows were a second trip to memory for a frame
    just arrived, 20 us of a 640x480 frame.
    """
    height = grey.shape[0]
    brightest = np.empty(height, np.uint8)
    levels = np.zeros((_HISTOGRAM_LANES, 256), np.int64)
    differences = np.zeros((_HISTOGRAM_LANES, 511), np.int64)
    n = 0
    for y in range(height):
        brightest[y] = _row_maximum(grey, y)
        if y % stride == 0:
            n += _sample_row(grey, y, stride, levels, differences)
    background, noise = background_and_noise(*_statistics(levels, differences, n))
    return brightest, background, noise, threshold_for(background, noise, fixed, sigmas, min_contrast)
