"""Finding the ChArUco board in an image and its pose in the camera frame.

``cv2.aruco.CharucoDetector`` finds the markers and interpolates the chessboard corners, ``cornerSubPix``
refines them, PnP (IPPE, then Levenberg-Marquardt refinement) gives the board pose ``T_cam_board`` (camera
frame in OpenCV's convention: x right, y down, z forward; metres). A view is rejected, with its reason, when
it has too few corners, when they are (nearly) collinear, or when the reprojection error is too large.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from calibration.board import BoardConfig, make_board
from robot.geometry import FloatArray, make_pose


@dataclasses.dataclass(frozen=True)
class DetectConfig:
    """Attributes:
    min_corners: fewest ChArUco corners for a usable view (DROID: 10).
    max_reprojection_px: largest RMS reprojection error (px) of a usable view (DROID: 3).
    subpix_window: half-size (px) of the ``cornerSubPix`` search window (shrunk for small boards in view).
    """

    min_corners: int = 10
    max_reprojection_px: float = 3.0
    subpix_window: int = 5


@dataclasses.dataclass(frozen=True)
class BoardDetection:
    """The board in one image.

    Attributes:
        ok: whether the view is usable.
        reason: why it was rejected ("" when ok).
        ids: (n,) ChArUco corner ids found.
        image_points: (n, 2) their sub-pixel image positions (px).
        object_points: (n, 3) the same corners in the board frame (m).
        T_cam_board: (4, 4) the board pose in the camera frame, None when not usable.
        reprojection_px: RMS reprojection error (px) of that pose, nan when there is none.
    """

    ok: bool
    reason: str
    ids: npt.NDArray[np.int32]
    image_points: FloatArray
    object_points: FloatArray
    T_cam_board: FloatArray | None
    reprojection_px: float

    @property
    def n_corners(self) -> int:
        return int(len(self.ids))


def _rejected(
    reason: str, ids=None, image_points=None, object_points=None, reprojection=np.nan
) -> BoardDetection:
    return BoardDetection(
        ok=False,
        reason=reason,
        ids=np.zeros(0, np.int32) if ids is None else ids,
        image_points=np.zeros((0, 2)) if image_points is None else image_points,
        object_points=np.zeros((0, 3)) if object_points is None else object_points,
        T_cam_board=None,
        reprojection_px=float(reprojection),
    )


class BoardDetector:
    """Detects one board in images of a camera with intrinsics ``K`` and distortion ``dist``."""

    def __init__(self, board: BoardConfig, config: DetectConfig | None = None) -> None:
        import cv2

        self.board_config = board
        self.config = config or DetectConfig()
        self.board = make_board(board)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.CharucoDetector(self.board, cv2.aruco.CharucoParameters(), params)
        self._corners = np.asarray(self.board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def detect(
        self, image: npt.NDArray[np.uint8], K: FloatArray, dist: npt.ArrayLike | None = None
    ) -> BoardDetection:
        """The board in ``image`` (H, W, 3 RGB or H, W grey uint8), with its pose when the view is usable."""
        import cv2

        cfg = self.config
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        K = np.asarray(K, dtype=np.float64)
        dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        charuco_params = self._detector.getCharucoParameters()
        charuco_params.cameraMatrix = K
        charuco_params.distCoeffs = dist
        self._detector.setCharucoParameters(charuco_params)
        corners, ids, _, marker_ids = self._detector.detectBoard(grey)
        if ids is None or len(ids) == 0:
            n_markers = 0 if marker_ids is None else len(marker_ids)
            return _rejected(f"no ChArUco corners found ({n_markers} markers)")
        ids = ids.ravel().astype(np.int32)
        points = corners.reshape(-1, 2).astype(np.float32)
        object_points = self._corners[ids]
        if len(ids) < cfg.min_corners:
            return _rejected(
                f"{len(ids)} corners < {cfg.min_corners} required", ids, points.astype(float), object_points
            )
        if self.board.checkCharucoCornersCollinear(ids.reshape(-1, 1)):
            return _rejected(
                "the corners found are collinear (pose is ambiguous)",
                ids,
                points.astype(float),
                object_points,
            )
        # Window no larger than a third of the smallest corner spacing, so a corner cannot jump to its neighbour.
        spacing = _min_spacing(points)
        win = int(max(2, min(cfg.subpix_window, spacing / 3)))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        points = cv2.cornerSubPix(grey, points.reshape(-1, 1, 2), (win, win), (-1, -1), criteria).reshape(
            -1, 2
        )
        image_points = points.astype(np.float64)
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, K, dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return _rejected("PnP failed", ids, image_points, object_points)
        rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, K, dist, rvec, tvec)
        projected, _ = cv2.projectPoints(object_points, rvec, tvec, K, dist)
        rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - image_points) ** 2, axis=1))))
        T = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
        if rms > cfg.max_reprojection_px:
            return _rejected(
                f"reprojection error {rms:.2f} px > {cfg.max_reprojection_px} px",
                ids,
                image_points,
                object_points,
                rms,
            )
        if T[2, 3] <= 0:
            return _rejected("board pose behind the camera", ids, image_points, object_points, rms)
        return BoardDetection(
            ok=True,
            reason="",
            ids=ids,
            image_points=image_points,
            object_points=object_points,
            T_cam_board=T,
            reprojection_px=rms,
        )


def _min_spacing(points: npt.NDArray[np.float32]) -> float:
    if len(points) < 2:
        return 10.0
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return float(d.min())


def project(T_cam_board: FloatArray, object_points: FloatArray, K: FloatArray) -> FloatArray:
    """(n, 2) pinhole projection (no distortion) of board-frame points through the board pose ``T_cam_board``."""
    p = object_points @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    uv = p @ np.asarray(K).T
    return uv[:, :2] / uv[:, 2:3]
