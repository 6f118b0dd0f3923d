"""OpenCV's lens model, point by point, compiled with numba.

The hot path projects and undistorts a handful of points at a time (a body's
markers, their outlines), dozens of times a frame. ``cv2.projectPoints`` and
numpy pay ~10-100 us of call overhead for each such handful; these kernels pay
~1 us. They implement OpenCV's rational model with tangential terms, which
contains the plumb-bob model (``k4 = k5 = k6 = 0``)::

    r^2 = x^2 + y^2,   a = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    x_d = a x + 2 p1 x y + p2 (r^2 + 2 x^2),   y_d = a y + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + skew y_d + cx,   v = fy y_d + cy

Thin-prism and tilted models (12 and 14 terms) stay with OpenCV
(``mmtrack/rig.py`` chooses). Written by hand because OpenCV has no
per-point entry points and numpy's per-call cost is the whole budget here;
checked against ``cv2.projectPoints`` in the tests.

Undistortion is OpenCV's fixed-point iteration as a seed, then Newton's
method on the forward model, which converges quadratically where the
fixed point stalls (the corners of strong wide-angle lenses).
"""

from __future__ import annotations

import numba
import numpy as np

from mmtrack.small_linalg import cholesky, cholesky_inverse, cholesky_solve

#: coefficients the kernels take: k1 k2 p1 p2 k3 k4 k5 k6
MODEL_LENGTH = 8
_SEED_STEPS = 20
_NEWTON_STEPS = 8
_NEWTON_TOLERANCE_PX = 1e-9


def padded_coefficients(D: np.ndarray) -> np.ndarray | None:
    """OpenCV's distortion vector padded to the kernels' 8 terms, or None for models they do not cover."""
    D = np.asarray(D, dtype=np.float64).ravel()
    if len(D) > MODEL_LENGTH:
        return None
    return np.concatenate([D, np.zeros(MODEL_LENGTH - len(D))])


@numba.njit(cache=True, inline="always")
def _distort(D, x, y):
    """(x_d, y_d) and the four entries of d(x_d, y_d)/d(x, y)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = D[0], D[1], D[2], D[3], D[4], D[5], D[6], D[7]
    r2 = x * x + y * y
    numerator = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    denominator = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    a = numerator / denominator
    da = ((k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)) * denominator
          - numerator * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / (denominator * denominator)  # da / d(r^2)
    xd = x * a + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * a + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    j00 = a + 2.0 * da * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    j01 = 2.0 * da * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    j11 = a + 2.0 * da * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, j00, j01, j01, j11


@numba.njit(cache=True, nogil=True)
def project(K, D, points):
    """(N, 3) camera-frame points → (N, 2) distorted pixels."""
    n = points.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        x, y = points[i, 0] / points[i, 2], points[i, 1] / points[i, 2]
        xd, yd, _, _, _, _ = _distort(D, x, y)
        out[i, 0] = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        out[i, 1] = K[1, 1] * yd + K[1, 2]
    return out


@numba.njit(cache=True, nogil=True)
def normalize(K, D, uv):
    """(N, 2) distorted pixels → (N, 2) normalised coordinates, to 1e-9 px of reprojection where the lens allows."""
    n = uv.shape[0]
    out = np.empty((n, 2))
    fx, fy, skew, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    k1, k2, p1, p2, k3, k4, k5, k6 = D[0], D[1], D[2], D[3], D[4], D[5], D[6], D[7]
    for i in range(n):
        y0 = (uv[i, 1] - cy) / fy
        x0 = (uv[i, 0] - cx - skew * y0) / fx
        x, y = x0, y0
        for _ in range(_SEED_STEPS):  # OpenCV's fixed point: divide out the radial term, remove the tangential
            r2 = x * x + y * y
            inverse = (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            x_next = (x0 - 2.0 * p1 * x * y - p2 * (r2 + 2.0 * x * x)) * inverse
            y = (y0 - p1 * (r2 + 2.0 * y * y) - 2.0 * p2 * x * y) * inverse
            x = x_next
        # Newton with backtracking: a step that raises the reprojection error is halved, so a seed past the
        # lens's fold walks back instead of diverging, and a pixel outside the one-to-one range keeps the best point
        xd, yd, j00, j01, j10, j11 = _distort(D, x, y)
        ru = uv[i, 0] - (fx * xd + skew * yd + cx)
        rv = uv[i, 1] - (fy * yd + cy)
        error = ru * ru + rv * rv
        best_x, best_y = x, y
        for _ in range(_NEWTON_STEPS * 3):
            if abs(ru) < _NEWTON_TOLERANCE_PX and abs(rv) < _NEWTON_TOLERANCE_PX:
                break
            a00, a01 = fx * j00 + skew * j10, fx * j01 + skew * j11  # [[fx, skew], [0, fy]] @ J
            a10, a11 = fy * j10, fy * j11
            det = a00 * a11 - a01 * a10
            if abs(det) < 1e-12:
                break
            step_x, step_y = (a11 * ru - a01 * rv) / det, (a00 * rv - a10 * ru) / det
            improved = False
            for _ in range(12):
                x, y = best_x + step_x, best_y + step_y
                xd, yd, j00, j01, j10, j11 = _distort(D, x, y)
                ru_new = uv[i, 0] - (fx * xd + skew * yd + cx)
                rv_new = uv[i, 1] - (fy * yd + cy)
                error_new = ru_new * ru_new + rv_new * rv_new
                if error_new < error:
                    improved = True
                    break
                step_x, step_y = 0.5 * step_x, 0.5 * step_y
            if not improved:
                break
            best_x, best_y, ru, rv, error = x, y, ru_new, rv_new, error_new
        out[i, 0], out[i, 1] = best_x, best_y
    return out


@numba.njit(cache=True, nogil=True)
def outline_centroids(K, D, middles, e1, e2, rings, count):
    """(N, 2) area centroids of the distorted images of N circles ``middle + ring (cos p e1 + sin p e2)``.

    Green's theorem turns the image's area and first moments into integrals
    over its outline ``(u(p), v(p))``::

        A = 1/2 ∮ (u v' - v u') dp,   A c_u = 1/2 ∮ u^2 v' dp,   A c_v = -1/2 ∮ v^2 u' dp

    with ``u', v'`` from the chain rule through the perspective division and the
    lens (:func:`_distort`'s Jacobian). The integrands are smooth and periodic in
    p, so the trapezoid rule on ``count`` equally spaced phases converges
    geometrically: 12 phases agree with a 20,000-gon to 1e-6 px on random lenses
    and poses, where the inscribed 64-gon's shoelace centroid was up to 0.016 px
    off (its error falls only as 1/count^2). A circle seen edge-on (zero area)
    gives the mean of its projected points.
    """
    n = middles.shape[0]
    out = np.empty((n, 2))
    cosines = np.empty(count)  # the same phases for every circle: the trigonometry was half the work
    sines = np.empty(count)
    for k in range(count):
        phase = 2.0 * np.pi * k / count
        cosines[k], sines[k] = np.cos(phase), np.sin(phase)
    fx, skew, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for i in range(n):
        area, moment_u, moment_v, mean_u, mean_v = 0.0, 0.0, 0.0, 0.0, 0.0
        for k in range(count):
            c, s = cosines[k] * rings[i], sines[k] * rings[i]
            px = middles[i, 0] + c * e1[i, 0] + s * e2[i, 0]
            py = middles[i, 1] + c * e1[i, 1] + s * e2[i, 1]
            pz = middles[i, 2] + c * e1[i, 2] + s * e2[i, 2]
            dpx, dpy, dpz = c * e2[i, 0] - s * e1[i, 0], c * e2[i, 1] - s * e1[i, 1], c * e2[i, 2] - s * e1[i, 2]
            x, y = px / pz, py / pz
            dx, dy = (dpx - x * dpz) / pz, (dpy - y * dpz) / pz
            xd, yd, j00, j01, j10, j11 = _distort(D, x, y)
            dxd, dyd = j00 * dx + j01 * dy, j10 * dx + j11 * dy
            u, v = fx * xd + skew * yd + cx, fy * yd + cy
            du, dv = fx * dxd + skew * dyd, fy * dyd
            area += u * dv - v * du
            moment_u += u * u * dv
            moment_v -= v * v * du
            mean_u += u
            mean_v += v
        # each sum is count / (2 pi) times its integral, and the factors 1/2 cancel in the ratios
        if abs(area) * np.pi / count < 1e-9:
            out[i, 0], out[i, 1] = mean_u / count, mean_v / count
        else:
            out[i, 0], out[i, 1] = moment_u / area, moment_v / area
    return out


@numba.njit(cache=True, nogil=True)
def project_pose(K, D, R_camera, T_camera, rotated, t):
    """Pixels of body points at a pose in one camera, and their Jacobian in the pose.

    ``p = rotated + t`` in the left frame (``rotated = R m``), ``q = R_camera p +
    T_camera`` in this camera's; the Jacobian (N, 2, 6) is with respect to the
    contract's left perturbation ``(dt, dtheta)``: ``dq/d(dt) = R_camera``,
    ``dq/d(dtheta) = -R_camera [R m]x``.
    """
    n = rotated.shape[0]
    uv = np.empty((n, 2))
    J = np.empty((n, 2, 6))
    fx, fy, skew, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    dq = np.empty((3, 6))
    for i in range(n):
        p0, p1, p2 = rotated[i, 0] + t[0], rotated[i, 1] + t[1], rotated[i, 2] + t[2]
        q = np.empty(3)
        for r in range(3):
            q[r] = R_camera[r, 0] * p0 + R_camera[r, 1] * p1 + R_camera[r, 2] * p2 + T_camera[r]
        inverse_z = 1.0 / q[2]
        x, y = q[0] * inverse_z, q[1] * inverse_z
        xd, yd, j00, j01, j10, j11 = _distort(D, x, y)
        uv[i, 0] = fx * xd + skew * yd + cx
        uv[i, 1] = fy * yd + cy
        # d(pixel)/d(q) = [[fx, skew], [0, fy]] J_distortion [[1/z, 0, -x/z], [0, 1/z, -y/z]]
        a00, a01 = fx * j00 + skew * j10, fx * j01 + skew * j11
        a10, a11 = fy * j10, fy * j11
        b = np.empty((2, 3))
        b[0, 0], b[0, 1], b[0, 2] = a00 * inverse_z, a01 * inverse_z, -(a00 * x + a01 * y) * inverse_z
        b[1, 0], b[1, 1], b[1, 2] = a10 * inverse_z, a11 * inverse_z, -(a10 * x + a11 * y) * inverse_z
        m0, m1, m2 = rotated[i, 0], rotated[i, 1], rotated[i, 2]
        for r in range(3):
            # columns: R_camera, then -R_camera [m]x = R_camera [[0, m2, -m1], [-m2, 0, m0], [m1, -m0, 0]]
            dq[r, 0], dq[r, 1], dq[r, 2] = R_camera[r, 0], R_camera[r, 1], R_camera[r, 2]
            dq[r, 3] = -R_camera[r, 1] * m2 + R_camera[r, 2] * m1
            dq[r, 4] = R_camera[r, 0] * m2 - R_camera[r, 2] * m0
            dq[r, 5] = -R_camera[r, 0] * m1 + R_camera[r, 1] * m0
        for row in range(2):
            for c in range(6):
                J[i, row, c] = b[row, 0] * dq[0, c] + b[row, 1] * dq[1, c] + b[row, 2] * dq[2, c]
    return uv, J


@numba.njit(cache=True, nogil=True)
def rectify(K, D, M, uv):
    """Distorted pixels → rectified pixels, ``M = P_rect[:, :3] R_rect`` applied to the undistorted ray."""
    xy = normalize(K, D, uv)
    out = np.empty_like(xy)
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        w = M[2, 0] * x + M[2, 1] * y + M[2, 2]
        out[i, 0] = (M[0, 0] * x + M[0, 1] * y + M[0, 2]) / w
        out[i, 1] = (M[1, 0] * x + M[1, 1] * y + M[1, 2]) / w
    return out


@numba.njit(cache=True, nogil=True)
def unrectify(K, D, M_inverse, uv_rect):
    """Rectified pixels → distorted pixels: the ray ``M^-1 (u, v, 1)`` through the lens."""
    rays = np.empty((uv_rect.shape[0], 3))
    for i in range(uv_rect.shape[0]):
        for r in range(3):
            rays[i, r] = M_inverse[r, 0] * uv_rect[i, 0] + M_inverse[r, 1] * uv_rect[i, 1] + M_inverse[r, 2]
    return project(K, D, rays)


@numba.njit(cache=True, nogil=True)
def shift_rectified_rows(K, D, M, M_inverse, uv, rows):
    """Distorted pixels moved by ``rows`` along their rectified row coordinate (v_rect + rows), back as
    distorted pixels: how a learned right-row offset is put on (or, negated, taken off) a detection."""
    rectified = rectify(K, D, M, uv)
    for i in range(rectified.shape[0]):
        rectified[i, 1] += rows[i]
    return unrectify(K, D, M_inverse, rectified)


@numba.njit(cache=True, nogil=True)
def outline_circles(centres, normals, radius, sphere):
    """The circle each marker's image outlines, camera frame: (middles, e1, e2, rings), the circle
    ``middle + ring (cos p e1 + sin p e2)``.

    A disc's outline is its rim; a sphere's, its limb: the circle of tangency
    seen from the camera, centre ``c (1 - r^2/|c|^2)``, radius ``r sqrt(1 - r^2/|c|^2)``,
    perpendicular to the line of sight (see ``mmtrack/marker_image.py``).
    """
    n = centres.shape[0]
    middles = np.empty((n, 3))
    e1 = np.empty((n, 3))
    e2 = np.empty((n, 3))
    rings = np.empty(n)
    for i in range(n):
        c0, c1, c2 = centres[i, 0], centres[i, 1], centres[i, 2]
        if sphere:
            distance2 = c0 * c0 + c1 * c1 + c2 * c2
            scale = 1.0 - radius * radius / distance2
            a0, a1, a2 = c0, c1, c2
            middles[i, 0], middles[i, 1], middles[i, 2] = c0 * scale, c1 * scale, c2 * scale
            rings[i] = radius * np.sqrt(max(scale, 0.0))
        else:
            a0, a1, a2 = normals[i, 0], normals[i, 1], normals[i, 2]
            middles[i, 0], middles[i, 1], middles[i, 2] = c0, c1, c2
            rings[i] = radius
        length = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        a0, a1, a2 = a0 / length, a1 / length, a2 / length
        h0, h1 = (1.0, 0.0) if abs(a0) < 0.9 else (0.0, 1.0)  # a helper not along the axis
        u0, u1, u2 = -a2 * h1, a2 * h0, a0 * h1 - a1 * h0  # axis x helper
        length = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        u0, u1, u2 = u0 / length, u1 / length, u2 / length
        e1[i, 0], e1[i, 1], e1[i, 2] = u0, u1, u2
        e2[i, 0], e2[i, 1], e2[i, 2] = a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0
    return middles, e1, e2, rings


@numba.njit(cache=True, nogil=True)
def marker_outline_centroids(K, D, centres, normals, radius, sphere, count):
    """(N, 2) image centroids of discs (``normals``) or spheres (``sphere``) of ``radius`` at camera-frame centres."""
    middles, e1, e2, rings = outline_circles(centres, normals, radius, sphere)
    return outline_centroids(K, D, middles, e1, e2, rings, count)


@numba.njit(cache=True, nogil=True, inline="always")
def _transformed(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``points @ R.T + t``, written out: numba's product is a BLAS call whose fixed cost is many times the
    arithmetic of a body's few markers."""
    out = np.empty((points.shape[0], 3))
    for i in range(points.shape[0]):
        for r in range(3):
            out[i, r] = R[r, 0] * points[i, 0] + R[r, 1] * points[i, 1] + R[r, 2] * points[i, 2] + t[r]
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _normal_equations(J: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(J^T J, J^T r)`` for a (rows, 6) J, written out (the upper triangle, mirrored), for the BLAS calls'
    fixed cost as in :func:`_transformed`."""
    H = np.empty((6, 6))
    g = np.empty(6)
    for a in range(6):
        for b in range(a, 6):
            v = 0.0
            for row in range(J.shape[0]):
                v += J[row, a] * J[row, b]
            H[a, b] = v
            H[b, a] = v
        v = 0.0
        for row in range(J.shape[0]):
            v += J[row, a] * r[row]
        g[a] = v
    return H, g


@numba.njit(cache=True, nogil=True, inline="always")
def _product_3x3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@numba.njit(cache=True, nogil=True)
def stereo_centroid_shifts(K_left, D_left, K_right, D_right, R_rig, T_rig, model, normal, R, t, radius, sphere,
                           count):
    """(M, 2) left and right shifts from each marker's projected centre to its image centroid, a body at (R, t).

    :func:`marker_outline_centroids` minus :func:`project` in both cameras, in one call: the tracker asks
    for it at every followed frame, where six calls' overheads were most of its cost.
    """
    centres = _transformed(model, R, t)
    normals = np.empty_like(centres)
    direction = R @ normal
    for i in range(centres.shape[0]):
        normals[i] = direction
    left = marker_outline_centroids(K_left, D_left, centres, normals, radius, sphere, count) - project(
        K_left, D_left, centres)
    centres_right = _transformed(centres, R_rig, T_rig)
    normals_right = _transformed(normals, R_rig, np.zeros(3))
    right = marker_outline_centroids(K_right, D_right, centres_right, normals_right, radius, sphere, count) - \
        project(K_right, D_right, centres_right)
    return left, right


@numba.njit(cache=True, nogil=True)
def predicted_marker_images(K_left, D_left, K_right, D_right, R_rig, T_rig, M_left, M_right, M_right_inverse,
                            model, normal, R, t, radius, sphere, disc, count, row_coefficients, width, height):
    """Where the detector should see each marker of a body at (R, t), in both cameras, in one call.

    Returns ``(shift_left, shift_right, row_offset, uv_left, J_left, in_view_left,
    uv_right, J_right, in_view_right)``: the centroid shifts of
    :func:`stereo_centroid_shifts`; the learned right-row offset at each marker
    (``row_coefficients`` of ``mmtrack.match.LinearRowOffset``, at the marker's
    rectified left pixel and disparity); each marker's image centroid as the
    detector reports it (projected centre + shift, the right one moved off its
    rectified row by the offset) with the projection's Jacobian (M, 2, 6) in the
    contract's perturbation; and whether it is inside the image, in front of the
    camera and, for a disc, facing it. ``M_*``: ``P_rect[:, :3] R_rect`` of each
    camera and the right one's inverse.

    The tracker's association asks for all of this for every followed body and
    frame; as separate numpy and kernel calls, their overheads were a fifth of a
    tracked frame's glue.
    """
    n = model.shape[0]
    rotated = np.empty((n, 3))
    for i in range(n):
        for r in range(3):
            rotated[i, r] = R[r, 0] * model[i, 0] + R[r, 1] * model[i, 1] + R[r, 2] * model[i, 2]
    shift_left, shift_right = stereo_centroid_shifts(K_left, D_left, K_right, D_right, R_rig, T_rig, model, normal,
                                                     R, t, radius, sphere, count)
    centres = np.empty((n, 3))
    for i in range(n):
        for r in range(3):
            centres[i, r] = rotated[i, r] + t[r]
    centres_right = _transformed(centres, R_rig, T_rig)
    row_offset = np.zeros(n)
    if np.any(row_coefficients != 0.0):
        c0, c1, c2, c3 = row_coefficients[0], row_coefficients[1], row_coefficients[2], row_coefficients[3]
        for i in range(n):
            # a projected point's rectified pixel is M applied to its ray: no distortion to remove
            p, q = centres[i], centres_right[i]
            w_left = M_left[2, 0] * p[0] + M_left[2, 1] * p[1] + M_left[2, 2] * p[2]
            u_left = (M_left[0, 0] * p[0] + M_left[0, 1] * p[1] + M_left[0, 2] * p[2]) / w_left
            v_left = (M_left[1, 0] * p[0] + M_left[1, 1] * p[1] + M_left[1, 2] * p[2]) / w_left
            w_right = M_right[2, 0] * q[0] + M_right[2, 1] * q[1] + M_right[2, 2] * q[2]
            u_right = (M_right[0, 0] * q[0] + M_right[0, 1] * q[1] + M_right[0, 2] * q[2]) / w_right
            row_offset[i] = (c0 + c1 * (u_left / width - 0.5) + c2 * (v_left / height - 0.5)
                             + c3 * ((u_left - u_right) / width))
    uv_left, J_left = project_pose(K_left, D_left, np.eye(3), np.zeros(3), rotated, t)
    uv_right, J_right = project_pose(K_right, D_right, R_rig, T_rig, rotated, t)
    uv_left += shift_left
    uv_right += shift_right
    if np.abs(row_offset).max() > 1e-6:
        uv_right = shift_rectified_rows(K_right, D_right, M_right, M_right_inverse, uv_right, -row_offset)
    direction = R @ normal
    direction_right = R_rig @ direction
    in_view_left = np.empty(n, np.bool_)
    in_view_right = np.empty(n, np.bool_)
    for side in range(2):
        points, uv, direction_side = (centres, uv_left, direction) if side == 0 else \
            (centres_right, uv_right, direction_right)
        in_view = in_view_left if side == 0 else in_view_right
        for i in range(n):
            visible = (points[i, 2] > 0 and uv[i, 0] >= -0.5 and uv[i, 0] <= width - 0.5 and uv[i, 1] >= -0.5
                       and uv[i, 1] <= height - 0.5)
            if disc:  # the disc faces this camera
                visible = visible and (points[i, 0] * direction_side[0] + points[i, 1] * direction_side[1]
                                       + points[i, 2] * direction_side[2]) < 0
            in_view[i] = visible
    return shift_left, shift_right, row_offset, uv_left, J_left, in_view_left, uv_right, J_right, in_view_right


@numba.njit(cache=True, nogil=True)
def stereo_residuals(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right, sigma_left,
                     sigma_right):
    """Sigma-whitened residuals (measured - predicted) of a body's detections in both cameras, and their Jacobian.

    Rows: every finite left detection (u, v), then every finite right one,
    in marker order; the Jacobian (rows, 6) is in the left perturbation
    ``(dt, dtheta)`` (see :func:`project_pose`).
    """
    n = model.shape[0]
    rotated = np.empty((n, 3))
    for i in range(n):
        for r in range(3):
            rotated[i, r] = R[r, 0] * model[i, 0] + R[r, 1] * model[i, 1] + R[r, 2] * model[i, 2]
    rows = 0
    for i in range(n):
        rows += 2 * (np.isfinite(uv_left[i, 0]) + np.isfinite(uv_right[i, 0]))
    residuals = np.empty(rows)
    jacobian = np.empty((rows, 6))
    identity, zero = np.eye(3), np.zeros(3)
    row = 0
    for side in range(2):
        K, D = (K_left, D_left) if side == 0 else (K_right, D_right)
        R_camera, T_camera = (identity, zero) if side == 0 else (R_rig, T_rig)
        uv, sigma = (uv_left, sigma_left) if side == 0 else (uv_right, sigma_right)
        projected, J = project_pose(K, D, R_camera, T_camera, rotated, t)
        for i in range(n):
            if not np.isfinite(uv[i, 0]):
                continue
            weight = 1.0 / sigma[i]
            for a in range(2):
                residuals[row] = (uv[i, a] - projected[i, a]) * weight
                for c in range(6):
                    jacobian[row, c] = J[i, a, c] * weight
                row += 1
    return residuals, jacobian


@numba.njit(cache=True, nogil=True, inline="always")
def rodrigues(w0, w1, w2):
    """exp([w]x): the rotation by |w| about w."""
    angle = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    out = np.eye(3)
    if angle < 1e-12:
        out[0, 1], out[0, 2], out[1, 0], out[1, 2], out[2, 0], out[2, 1] = -w2, w1, w2, -w0, -w1, w0
        return out
    k0, k1, k2 = w0 / angle, w1 / angle, w2 / angle
    s, c = np.sin(angle), np.cos(angle)
    v = 1.0 - c
    out[0, 0], out[0, 1], out[0, 2] = c + k0 * k0 * v, k0 * k1 * v - k2 * s, k0 * k2 * v + k1 * s
    out[1, 0], out[1, 1], out[1, 2] = k1 * k0 * v + k2 * s, c + k1 * k1 * v, k1 * k2 * v - k0 * s
    out[2, 0], out[2, 1], out[2, 2] = k2 * k0 * v - k1 * s, k2 * k1 * v + k0 * s, c + k2 * k2 * v
    return out


@numba.njit(cache=True, nogil=True)
def _conditioned_cholesky(H):
    """H's Cholesky factor and ``det(H) / prod(diag H)``: 1 for orthogonal columns, 0 for dependent ones,
    at any scale (0 where rounding leaves H not positive definite). The determinant is ``prod(L_ii^2)``."""
    L, positive = cholesky(H)
    if not positive:
        return L, 0.0
    ratio = 1.0
    for i in range(H.shape[0]):
        ratio *= L[i, i] * L[i, i] / H[i, i]
    return L, ratio


@numba.njit(cache=True, nogil=True)
def _gauss_newton_steps(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right, sigma_left,
                        sigma_right, iterations, cauchy_width):
    """:func:`gauss_newton`'s iterations: the pose, and the whitened residuals and Jacobian there."""
    R = R.copy()
    t = t.copy()
    r, J = stereo_residuals(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right,
                            sigma_left, sigma_right)
    cost = np.dot(r, r)
    for _ in range(iterations):
        if cauchy_width > 0.0:
            weighted_r, weighted_J = r.copy(), J.copy()
            for row in range(0, len(r), 2):
                root = 1.0 / np.sqrt(1.0 + (r[row] ** 2 + r[row + 1] ** 2) / cauchy_width**2)
                weighted_r[row:row + 2] *= root
                weighted_J[row:row + 2] *= root
            H, g = _normal_equations(weighted_J, weighted_r)
        else:
            H, g = _normal_equations(J, r)
        # a (nearly) rank-deficient system — too few detections — takes no step: the caller sees it in the
        # covariance
        L, conditioning = _conditioned_cholesky(H)
        if conditioning < 1e-14:
            break
        step = cholesky_solve(L, g)
        t = t + step[:3]
        R = _product_3x3(rodrigues(step[3], step[4], step[5]), R)
        r, J = stereo_residuals(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right,
                                sigma_left, sigma_right)
        previous, cost = cost, np.dot(r, r)
        if np.abs(step).max() < 1e-6 or abs(previous - cost) < 1e-3:
            break
    return R, t, r, J


@numba.njit(cache=True, nogil=True)
def gauss_newton(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right, sigma_left,
                 sigma_right, iterations, cauchy_width):
    """Gauss–Newton on the whitened stereo reprojection error from (R, t), left perturbation.

    With ``cauchy_width > 0`` it is iteratively reweighted: each detection's two
    rows weighted by Cauchy's ``1 / (1 + |e|^2 / c^2)`` at the current pose, so
    that a wrong detection loses its pull (the smoother's kernel, per detection).

    ``t <- t + dt``, ``R <- exp([dtheta]x) R``; stops once a step is below a
    micrometre / microradian or chi2 changes by less than a thousandth (these
    small-residual problems converge ~30x a step). Returns the pose, the
    covariance ``(J^T J)^-1`` there (a pseudo-inverse where J is rank-deficient),
    chi2 and the RMS residual in pixels.
    """
    R, t, r, J = _gauss_newton_steps(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right,
                                     sigma_left, sigma_right, iterations, cauchy_width)
    H, _ = _normal_equations(J, r)
    L, conditioning = _conditioned_cholesky(H)
    covariance = cholesky_inverse(L) if conditioning > 1e-12 else np.linalg.pinv(H)
    covariance = 0.5 * (covariance + covariance.T)
    squared_px = 0.0  # residuals are whitened: put the sigmas back for the pixel RMS
    row = 0
    for side in range(2):
        uv, sigma = (uv_left, sigma_left) if side == 0 else (uv_right, sigma_right)
        for i in range(uv.shape[0]):
            if np.isfinite(uv[i, 0]):
                squared_px += (r[row] ** 2 + r[row + 1] ** 2) * sigma[i] ** 2
                row += 2
    return R, t, covariance, np.dot(r, r), len(r), np.sqrt(squared_px / max(len(r), 1))


@numba.njit(cache=True, nogil=True)
def fitted_start(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right, sigma_left,
                 sigma_right, iterations, cauchy_width):
    """:func:`gauss_newton`'s pose and the largest whitened residual there, without its covariance and pixel RMS:
    all a smoother's start asks of the fit (its residuals were evaluated a second time for it)."""
    R, t, r, _ = _gauss_newton_steps(K_left, D_left, K_right, D_right, R_rig, T_rig, model, R, t, uv_left, uv_right,
                                     sigma_left, sigma_right, iterations, cauchy_width)
    return R, t, np.abs(r).max() if r.shape[0] else 0.0

