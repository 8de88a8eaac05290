"""Is the board printed at the size it is declared at? A depth camera and a ruler can tell.

PnP cannot: a board printed at 97 % with 20 mm squares declared looks exactly like the right board 3 % farther
away, so every board pose comes out 3 % too far, and the hand-eye solve absorbs that into a camera pose some
10-15 mm off while its held-out residuals stay small. The depth image measures the true distance to the
board: at each detected corner the ratio of the depth there to the corner's depth in the PnP pose (which
assumes the declared size) is the printed scale. Its median over the corners of every view is compared with
1 and refused beyond ``max_scale_error`` (1 %). The ruler check is the user's: the length they measure for
one printed square against the declared one (:func:`check_ruler`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from calibration.detect import BoardDetection
from robot.geometry import FloatArray

#: refuse a board whose measured size differs from the declared one by more than this fraction
MAX_SCALE_ERROR = 0.01


@dataclasses.dataclass(frozen=True)
class ScaleEstimate:
    """The printed board's size over the declared one, from the depth camera.

    Attributes:
        scale: median over the corners of (depth measured) / (depth the PnP pose implies); nan when no
            corner had valid depth.
        n_corners: corners with valid depth that entered the median.
        spread: the corners' interquartile range of that ratio (a noisy or biased depth shows here).
    """

    scale: float
    n_corners: int
    spread: float

    def square_mm(self, declared_m: float) -> float:
        """The square length the depth camera measured (mm)."""
        return 1000.0 * declared_m * self.scale


def corner_depth_ratios(
    detection: BoardDetection, depth: npt.NDArray[np.floating], *, window: int = 2
) -> FloatArray:
    """Per detected corner with valid depth: depth measured there / depth of the corner in the PnP pose.

    The measured depth is the median of the valid pixels in a (2 ``window`` + 1)^2 patch around the corner
    (the board is flat there; a patch is robust to a missing pixel or an edge of the depth map).
    """
    if detection.T_cam_board is None or len(detection.ids) == 0:
        return np.zeros(0)
    T = detection.T_cam_board
    z_pnp = (detection.object_points @ T[:3, :3].T + T[:3, 3])[:, 2]
    h, w = depth.shape
    out = []
    for (u, v), z in zip(detection.image_points, z_pnp):
        c, r = int(round(u)), int(round(v))
        patch = depth[
            max(0, r - window) : min(h, r + window + 1), max(0, c - window) : min(w, c + window + 1)
        ]
        patch = patch[np.isfinite(patch) & (patch > 0)]
        if len(patch) and z > 0:
            out.append(float(np.median(patch)) / float(z))
    return np.asarray(out)


def estimate_scale(ratios: npt.ArrayLike) -> ScaleEstimate:
    """The scale from the corner ratios of one or more views."""
    r = np.asarray(ratios, dtype=np.float64).ravel()
    r = r[np.isfinite(r)]
    if len(r) == 0:
        return ScaleEstimate(float("nan"), 0, float("nan"))
    q1, q3 = np.percentile(r, [25, 75])
    return ScaleEstimate(float(np.median(r)), int(len(r)), float(q3 - q1))


def scale_unchecked(estimate: ScaleEstimate, *, declared_square_m: float, min_corners: int = 20) -> str:
    """A warning when too few corners had depth to check the size ("" when it was checked)."""
    if estimate.n_corners >= min_corners:
        return ""
    return (
        f"the board's printed size could not be checked: only {estimate.n_corners} corners had valid depth "
        f"(< {min_corners}); check with a ruler that a square measures {declared_square_m * 1000:g} mm"
    )


def scale_refusal(
    estimate: ScaleEstimate,
    *,
    declared_square_m: float,
    max_error: float = MAX_SCALE_ERROR,
    min_corners: int = 20,
) -> str:
    """Why the board's measured size is refused ("" when within ``max_error`` of the declared one, or when too
    few corners had depth to tell: see :func:`scale_unchecked`)."""
    if estimate.n_corners < min_corners:
        return ""
    if abs(estimate.scale - 1.0) > max_error:
        return (
            f"{SCALE_REFUSAL_START} {estimate.scale:.1%} of its declared size: the depth camera measures "
            f"{estimate.square_mm(declared_square_m):.2f} mm squares, {declared_square_m * 1000:g} mm are "
            f"declared (limit {max_error:.1%}). Reprint it at 100 % ('actual size'), or declare the printed "
            "size with --board.square-length and --board.marker-length"
        )
    return ""


#: how :func:`scale_refusal`'s text starts (:func:`is_scale_refusal`)
SCALE_REFUSAL_START = "the board is printed at"


def is_scale_refusal(refusal: str) -> bool:
    """Whether a result's refusal is the board's printed size (:func:`scale_refusal`): a fault of the print,
    which no number of views can fix, unlike the solve's residuals."""
    return refusal.startswith(SCALE_REFUSAL_START)


def check_ruler(measured_mm: float, *, declared_square_m: float, max_error: float = MAX_SCALE_ERROR) -> str:
    """Why a square the user measured with a ruler is refused ("" when within ``max_error``)."""
    declared = declared_square_m * 1000.0
    if not (measured_mm > 0 and np.isfinite(measured_mm)):
        return f"a measured square length must be a positive number of mm, got {measured_mm!r}"
    if abs(measured_mm / declared - 1.0) > max_error:
        return (
            f"a printed square measures {measured_mm:g} mm but {declared:g} mm are declared "
            f"({measured_mm / declared:.1%}, limit {max_error:.1%}): reprint the board at 100 % ('actual "
            "size'), or declare the printed size with --board.square-length and --board.marker-length"
        )
    return ""
