"""Floor models of the table, fitted to the stripe corners, and the error the fit predicts.

Model. The paper (Zuckerman & Kolberg 2017) counts stripe pixels per image row and interpolates
distance per row; a lateral scale per row comes from the ribbon's (or field's) pixel width. We
keep those per-row measurements as the data (stripe edges found along the ribbon, the ribbon's
pixel width at each edge, its two sides) but fit them with the geometry they obey: for a pinhole
camera (rectified/undistorted images) the floor→image map is a homography. Fitted by least
squares on image reprojection error to every edge × side corner (known floor coordinates), it
stays exact under yaw and roll (where a per-row table breaks: a row is then not a line of constant
distance), interpolates between edges without the per-row piecewise-linear error, and keeps the
far range on the scale even where the far stripes are too thin to resolve.

The pinhole model (square pixels, no skew, camera above the foot point: f, cx, cy, rotation,
height) is used unless it fits clearly worse than a general homography; with the rectified
camera's f, cx, cy known, only its pose is fitted.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from calibration_tables.subpixel import project
from service.core.errors import CalibrationError

log = logging.getLogger(__name__)

# Corners farther than this from the fit (and than 4 robust sigma) are dropped as outliers, px.
OUTLIER_FLOOR_PX = 0.75


def _fit_homography(floor: np.ndarray, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares homography (reprojection error in the image) with outlier rejection.

    Returns H, residuals (px, all points) and the inlier mask.
    """
    keep = np.ones(len(floor), bool)
    H = None
    for _ in range(4):
        H_new, _ = cv2.findHomography(floor[keep], image[keep], 0)
        if H_new is None:
            break
        H = H_new / H_new[2, 2]
        u, v = project(H, floor[:, 0], floor[:, 1])
        res = np.hypot(u - image[:, 0], v - image[:, 1])
        sigma = 1.4826 * np.median(res[keep])
        new = res <= max(4.0 * sigma, OUTLIER_FLOOR_PX)
        if new.sum() < 8 or np.array_equal(new, keep):
            break
        keep = new
    if H is None:
        raise CalibrationError("the stripe corners do not determine a floor homography (degenerate layout)")
    u, v = project(H, floor[:, 0], floor[:, 1])
    return H, np.hypot(u - image[:, 0], v - image[:, 1]), keep


def _h_general(p: np.ndarray) -> np.ndarray:
    return np.append(p, 1.0).reshape(3, 3)


def _h_pinhole(p: np.ndarray) -> np.ndarray:
    """Floor→image homography of a pinhole camera above the foot point.

    ``p`` = f, cx, cy (px), world→camera rotation vector (3), camera height (cm): the camera centre
    is ``(0, 0, height)``, as the world frame defines (origin below the camera).
    """
    f, cx, cy = p[:3]
    R, _ = cv2.Rodrigues(np.asarray(p[3:6], dtype=np.float64))
    t = -R @ np.array([0.0, 0.0, p[6]])
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    H = K @ np.column_stack([R[:, 0], R[:, 1], t])
    return H / H[2, 2]


def _residuals(h_of, p, floor, image) -> np.ndarray:
    u, v = project(h_of(p), floor[:, 0], floor[:, 1])
    return np.concatenate([u - image[:, 0], v - image[:, 1]])


def _steps(p: np.ndarray) -> np.ndarray:
    return 1e-6 * (np.abs(p) + 1e-3)


def _jacobian(h_of, p, floor, image) -> np.ndarray:
    steps = _steps(p)
    J = np.empty((2 * len(floor), len(p)))
    for i in range(len(p)):
        dp = np.zeros(len(p))
        dp[i] = steps[i]
        J[:, i] = (_residuals(h_of, p + dp, floor, image) - _residuals(h_of, p - dp, floor, image)) / (2 * steps[i])
    return J


def _pinhole_init(H: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Pinhole parameters from a general floor homography (principal point at the image centre)."""
    w, h = image_size
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    T = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    G = T @ H
    (a1, b1, c1), (a2, b2, c2) = G[:, 0], G[:, 1]
    # Orthonormal columns of K⁻¹H: two linear equations in x = 1/f².
    A = np.array([a1 * a2 + b1 * b2, a1**2 + b1**2 - a2**2 - b2**2])
    B = np.array([c1 * c2, c1**2 - c2**2])
    x = -float(A @ B) / float(A @ A) if float(A @ A) > 0 else -1.0
    f = 1.0 / math.sqrt(x) if x > 0 else 0.8 * w
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    M = np.linalg.inv(K) @ H
    lam = 2.0 / (np.linalg.norm(M[:, 0]) + np.linalg.norm(M[:, 1]))
    r1, r2, t = lam * M[:, 0], lam * M[:, 1], lam * M[:, 2]
    R = np.column_stack([r1, r2, np.cross(r1, r2)])
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    C = -R.T @ t
    if C[2] < 0:  # the other sign of the scale puts the camera above the floor
        R = np.column_stack([-R[:, 0], -R[:, 1], R[:, 2]])
        C = -R.T @ (-t)
    rvec, _ = cv2.Rodrigues(R)
    return np.concatenate([[f, cx, cy], rvec.ravel(), [C[2]]])


def _levenberg_marquardt(h_of, p0, floor, image, *, iterations: int = 50) -> np.ndarray:
    p = np.asarray(p0, dtype=np.float64).copy()
    r = _residuals(h_of, p, floor, image)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(iterations):
        J = _jacobian(h_of, p, floor, image)
        JtJ, Jtr = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            step = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-12), -Jtr)
            p_new = p + step
            r_new = _residuals(h_of, p_new, floor, image)
            c_new = float(r_new @ r_new)
            if np.isfinite(c_new) and c_new < cost:
                p, r, lam, improved = p_new, r_new, max(lam / 10, 1e-9), True
                break
            lam *= 10
        if not improved or abs(cost - c_new) < 1e-12 * max(cost, 1e-12):
            cost = min(cost, c_new) if improved else cost
            break
        cost = c_new
    return p


def fit_pinhole(
    floor: np.ndarray, image: np.ndarray, image_size: tuple[int, int], H_general: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares pinhole camera (square pixels, no skew) over the floor corners.

    Returns the parameters (f px, cx, cy px, rotation vector, height cm) and the floor→image
    homography they imply.
    """
    p = _levenberg_marquardt(_h_pinhole, _pinhole_init(H_general, image_size), floor, image)
    return p, _h_pinhole(p)


def predicted_error(
    h_of, params: np.ndarray, floor: np.ndarray, image: np.ndarray, image_size: tuple[int, int], *, sigma_px: float
) -> np.ndarray:
    """Predicted 1-sigma error of the ground distance at every pixel, cm (H×W float64).

    Propagates image noise of ``sigma_px`` on the corners through the least-squares fit
    (Gauss–Newton covariance of the model's parameters; ``h_of(params)`` gives the floor→image
    homography) to ``hypot(X, Y)`` of each pixel's floor point: small where the ribbon was
    measured, growing with extrapolation.
    """
    p0 = np.asarray(params, dtype=np.float64)
    J = _jacobian(h_of, p0, floor, image)
    steps = _steps(p0)
    grads = []
    for i in range(len(p0)):
        dp = np.zeros(len(p0))
        dp[i] = steps[i]
        fp, lp = _dense_floor64(h_of(p0 + dp), image_size)
        fm, lm = _dense_floor64(h_of(p0 - dp), image_size)
        grads.append((np.hypot(fp, lp) - np.hypot(fm, lm)) / (2 * steps[i]))
    cov = sigma_px**2 * np.linalg.pinv(J.T @ J)
    g = np.stack(grads, axis=-1)  # H×W×8
    var = np.einsum("...i,ij,...j->...", g, cov, g)
    return np.sqrt(np.maximum(var, 0.0))


def _dense_floor64(H: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    w, h = image_size
    Hi = np.linalg.inv(H)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    W = Hi[2, 0] * uu + Hi[2, 1] * vv + Hi[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return ((Hi[1, 0] * uu + Hi[1, 1] * vv + Hi[1, 2]) / W, (Hi[0, 0] * uu + Hi[0, 1] * vv + Hi[0, 2]) / W)


def dense_floor(H: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Floor coordinates (forward Y, lateral X) cm of every pixel centre through ``H`` (floor → image).

    Returns float32 H×W arrays, NaN for pixels at or above the horizon.
    """
    w, h = image_size
    Hi = np.linalg.inv(H)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    X = Hi[0, 0] * uu + Hi[0, 1] * vv + Hi[0, 2]
    Y = Hi[1, 0] * uu + Hi[1, 1] * vv + Hi[1, 2]
    W = Hi[2, 0] * uu + Hi[2, 1] * vv + Hi[2, 2]
    # Floor side of the horizon: the sign W has at a point on the floor in front of the camera.
    ref = Hi @ (H @ np.array([0.0, 100.0, 1.0]))
    side = np.sign(ref[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        Xf, Yf = X / W, Y / W
    on_floor = (W * side > 1e-12) & (Yf > 0)
    Xf[~on_floor] = np.nan
    Yf[~on_floor] = np.nan
    return Yf.astype(np.float32), Xf.astype(np.float32)


@dataclass(frozen=True, eq=False)
class FloorFit:
    """One floor model fitted to the stripe corners.

    Attributes
    ----------
    model : str
        ``"homography"``, ``"pinhole"`` or ``"pinhole-known-intrinsics"``.
    H : ndarray, (3, 3)
        Floor (X, Y, 1) cm → image (u, v, 1) px.
    h_of : callable
        The model's parameters → its floor→image homography (for the error prediction).
    params : ndarray
        The fitted parameters of ``h_of``.
    residuals : ndarray
        Reprojection error of every corner, px.
    keep : ndarray of bool
        The corners kept as inliers by the general homography's fit.
    rms_general : float
        The general homography's rms over the inliers, px (the yardstick of the other models).
    camera : dict or None
        The pinhole camera (f_px, cx, cy, height_cm, rotation_vector) of a pinhole model.
    """

    model: str
    H: np.ndarray
    h_of: Callable[[np.ndarray], np.ndarray]
    params: np.ndarray
    residuals: np.ndarray
    keep: np.ndarray
    rms_general: float
    camera: dict | None = None

    @property
    def rms(self) -> float:
        """Root mean square reprojection error over the inliers, px."""
        return _rms(self.residuals, self.keep)


def _rms(residuals: np.ndarray, keep: np.ndarray) -> float:
    return float(np.sqrt(np.mean(residuals[keep] ** 2)))


def _reprojection_px(H: np.ndarray, floor: np.ndarray, image: np.ndarray) -> np.ndarray:
    u, v = project(H, floor[:, 0], floor[:, 1])
    return np.hypot(u - image[:, 0], v - image[:, 1])


def _camera(p: np.ndarray) -> dict:
    """The header's description of a pinhole parameter vector (f, cx, cy, rotation vector, height)."""
    return {
        "f_px": float(p[0]),
        "cx": float(p[1]),
        "cy": float(p[2]),
        "height_cm": float(p[6]),
        "rotation_vector": [float(x) for x in p[3:6]],
    }


def fit_floor(
    floor: np.ndarray,
    image: np.ndarray,
    image_size: tuple[int, int],
    *,
    model_name: str = "auto",
    intrinsics: dict | None = None,
) -> FloorFit:
    """Fit the floor model the build asks for to the stripe corners.

    Parameters
    ----------
    floor, image : ndarray, (N, 2)
        The corners' floor (X, Y) cm and image (u, v) px.
    image_size : (int, int)
        (width, height) px.
    model_name : {"auto", "pinhole", "homography"}
        ``auto``: the pinhole model unless it fits clearly worse than the general homography (a
        non-rectified image, a misplaced start_cm).
    intrinsics : dict, optional
        ``{"f_px", "cx", "cy"}`` of the rectified camera: a pinhole model then fits only its pose,
        unless those intrinsics fit clearly worse than fitted ones (another camera or image size).

    Returns
    -------
    FloorFit
    """
    general = _fit_general(floor, image)
    if model_name not in ("pinhole", "auto"):
        return general
    pinhole = _fit_pinhole_model(floor, image, image_size, general)
    # The pinhole model (square pixels, no skew, camera above the foot point) is used unless it
    # fits clearly worse than the general homography (a non-rectified image, a misplaced start_cm).
    if not (model_name == "pinhole" or pinhole.rms <= 1.5 * general.rms + 0.05):
        log.warning(
            "pinhole model fits the stripe corners with %.2f px rms against %.2f px for a general "
            "homography: using the homography (are the images rectified? is start_cm measured from "
            "the camera's foot point?)",
            pinhole.rms,
            general.rms,
        )
        return general
    if intrinsics is None:
        return pinhole
    return _fit_known_intrinsics(floor, image, intrinsics, pinhole)


def _fit_general(floor: np.ndarray, image: np.ndarray) -> FloorFit:
    """The general homography (8 parameters), which also picks the inlier corners."""
    H, residuals, keep = _fit_homography(floor, image)
    return FloorFit(
        model="homography",
        H=H,
        h_of=_h_general,
        params=(H / H[2, 2]).ravel()[:8],
        residuals=residuals,
        keep=keep,
        rms_general=_rms(residuals, keep),
    )


def _fit_pinhole_model(
    floor: np.ndarray, image: np.ndarray, image_size: tuple[int, int], general: FloorFit
) -> FloorFit:
    """The pinhole camera (7 parameters) over the general fit's inliers."""
    keep = general.keep
    p_pin, H_pin = fit_pinhole(floor[keep], image[keep], image_size, general.H)
    return FloorFit(
        model="pinhole",
        H=H_pin,
        h_of=_h_pinhole,
        params=p_pin,
        residuals=_reprojection_px(H_pin, floor, image),
        keep=keep,
        rms_general=general.rms_general,
        camera=_camera(p_pin),
    )


def _fit_known_intrinsics(floor: np.ndarray, image: np.ndarray, intrinsics: dict, pinhole: FloorFit) -> FloorFit:
    """Known (rectified) intrinsics: only the pose is fitted, 4 parameters; the pinhole fit when they fit badly."""
    k = np.array([intrinsics["f_px"], intrinsics["cx"], intrinsics["cy"]], dtype=np.float64)

    def h_of(p, k=k):
        return _h_pinhole(np.concatenate([k, p]))

    keep = pinhole.keep
    p_pose = _levenberg_marquardt(h_of, pinhole.params[3:7], floor[keep], image[keep])
    H_k = h_of(p_pose)
    res_k = _reprojection_px(H_k, floor, image)
    rms_k = _rms(res_k, keep)
    if not rms_k <= 1.5 * pinhole.rms + 0.05:
        log.warning(
            "the given intrinsics fit the stripe corners with %.2f px rms against %.2f px when "
            "fitted: ignoring them (another camera or image size?)",
            rms_k,
            pinhole.rms,
        )
        return pinhole
    return FloorFit(
        model="pinhole-known-intrinsics",
        H=H_k,
        h_of=h_of,
        params=p_pose,
        residuals=res_k,
        keep=keep,
        rms_general=pinhole.rms_general,
        camera=_camera(np.concatenate([k, p_pose])),
    )
