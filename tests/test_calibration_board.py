"""The ChArUco board: printable PDF at exact physical size, and detection + pose against a known projection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.board import BoardConfig, board_image, pdf_page_size_mm, write_board_pdf
from calibration.detect import BoardDetector, DetectConfig
from robot.errors import ConfigError
from robot.geometry import make_pose, pose_error


def _corner_spacing_px(page: np.ndarray, config: BoardConfig) -> float:
    """Median distance (px) between horizontally adjacent ChArUco corners found by OpenCV in ``page``."""
    board = cv2.aruco.CharucoBoard(
        (config.squares_x, config.squares_y),
        config.square_length,
        config.marker_length,
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.dictionary)),
    )
    small = cv2.resize(page, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(small)
    assert ids is not None and len(ids) == config.n_corners
    pos = {int(i): c * 4.0 for i, c in zip(ids.ravel(), corners.reshape(-1, 2))}
    nx = config.squares_x - 1
    d = [np.linalg.norm(pos[i + 1] - pos[i]) for i in pos if (i + 1) in pos and (i % nx) != nx - 1]
    return float(np.median(d))


def test_pdf_page_is_the_board_plus_margins_at_exact_scale(tmp_path):
    config = BoardConfig()  # DROID's: 14 x 9 squares of 20 mm = 280 x 180 mm
    printed = write_board_pdf(config, tmp_path / "board.pdf", margin_mm=8.0, label_mm=10.0)
    width_mm, height_mm = pdf_page_size_mm(tmp_path / "board.pdf")
    assert width_mm == pytest.approx(280.0 + 2 * 8.0, abs=0.1)
    assert height_mm == pytest.approx(180.0 + 2 * 8.0 + 10.0, abs=0.1)
    assert width_mm <= 297.0 and height_mm <= 210.0  # fits A4 landscape
    # the physical length of one square, measured on the page: pixel spacing of the corners / pixels per mm
    px_per_mm = printed.page.shape[1] / width_mm
    assert _corner_spacing_px(printed.page, config) / px_per_mm == pytest.approx(20.0, abs=0.05)


def test_any_board_size_is_configurable(tmp_path):
    config = BoardConfig(squares_x=7, squares_y=5, square_length=0.04, marker_length=0.03)
    printed = write_board_pdf(config, tmp_path / "b.pdf", dpi=200, margin_mm=5.0, label_mm=10.0)
    width_mm, height_mm = pdf_page_size_mm(tmp_path / "b.pdf")
    assert (width_mm, height_mm) == pytest.approx((290.0, 220.0), abs=0.2)
    assert _corner_spacing_px(printed.page, config) / (printed.page.shape[1] / width_mm) == pytest.approx(
        40.0, abs=0.2
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(marker_length=0.025),
        dict(squares_x=2),
        dict(dictionary="DICT_NOPE"),
        dict(squares_x=20, squares_y=12),
    ],
)
def test_bad_board_definitions_are_refused(kwargs):
    with pytest.raises(ConfigError):
        BoardConfig(**kwargs)


def test_cli_writes_the_board(tmp_path, capsys):
    from fp3.cli import main

    out = tmp_path / "board.pdf"
    assert main(["calibrate", "board", "--out", str(out)]) == 0
    assert out.exists() and out.read_bytes().startswith(b"%PDF")
    assert "280 x 180 mm" in capsys.readouterr().out


# ---- detection --------------------------------------------------------------------------------------------

K = np.array([[900.0, 0.0, 639.5], [0.0, 900.0, 359.5], [0.0, 0.0, 1.0]])
PPS = 60  # board texture pixels per square


def _render(config: BoardConfig, T_cam_board: np.ndarray, size=(1280, 720)) -> np.ndarray:
    """An exact pinhole image of the flat board at ``T_cam_board`` (a homography warp of its image)."""
    image = board_image(config, pixels_per_square=PPS)
    image = np.pad(image, PPS, constant_values=255)  # white border, as printed
    L = config.square_length / PPS
    # board-image pixel centre (u, v) -> board point ((u - PPS + 0.5) L, (v - PPS + 0.5) L, 0)
    S = np.array([[L, 0, (0.5 - PPS) * L], [0, L, (0.5 - PPS) * L], [0, 0, 1]])
    H = K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]]) @ S
    return cv2.warpPerspective(image, H, size, flags=cv2.INTER_AREA, borderValue=128)


@pytest.mark.parametrize("seed", range(3))
def test_detected_pose_matches_the_projection(seed):
    rng = np.random.default_rng(seed)
    config = BoardConfig()
    R = Rotation.from_rotvec(rng.uniform(-0.4, 0.4, 3)).as_matrix()
    # the board frame's origin is its top-left corner: (-0.14, -0.09) centres the board in the view
    T_true = make_pose(
        R, [-0.14 + rng.uniform(-0.05, 0.05), -0.09 + rng.uniform(-0.03, 0.03), 0.5 + rng.uniform(0, 0.2)]
    )
    det = BoardDetector(config).detect(_render(config, T_true), K)
    assert det.ok, det.reason
    assert det.n_corners >= 100
    dp, dr = pose_error(det.T_cam_board, T_true)
    assert dp < 1e-3 and np.rad2deg(dr) < 0.25  # corner noise ~0.2 px RMS on a planar target
    assert det.reprojection_px < 0.5


def test_views_with_too_few_corners_or_no_board_are_rejected_with_a_reason():
    config = BoardConfig()
    detector = BoardDetector(config, DetectConfig(min_corners=10))
    blank = np.full((720, 1280), 200, np.uint8)
    det = detector.detect(blank, K)
    assert not det.ok and "no ChArUco corners" in det.reason and det.T_cam_board is None
    # only the board's top-left 2.5 x 2.5 squares in view (the image ends at x = 0.355, y = 0.2 m): 4 corners
    T = make_pose(np.eye(3), [0.305, 0.15, 0.5])
    det = detector.detect(_render(config, T), K)
    assert not det.ok and "required" in det.reason, det.reason
