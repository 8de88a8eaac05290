"""The ChArUco board: its definition (DROID's by default), its image, and a printable PDF at exact scale.

Board frame (OpenCV's): origin at the board's top-left outer corner as printed, x along the long side
(``squares_x``), y down the short side, z into the board (away from a viewer facing the printed side).
Metres.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import numpy.typing as npt

from robot.errors import ConfigError

MM_PER_INCH = 25.4
POINTS_PER_INCH = 72.0


@dataclasses.dataclass(frozen=True)
class BoardConfig:
    """A ChArUco board. Defaults are DROID's (droid/calibration/parameters.py): 14 x 9 squares of 20 mm with
    16 mm DICT_5X5_100 markers (a 280 mm x 180 mm board).

    Attributes:
        squares_x: squares along the board's x axis (its long side).
        squares_y: squares along its y axis.
        square_length: side of one chessboard square (m).
        marker_length: side of one ArUco marker inside a white square (m).
        dictionary: name of the OpenCV predefined ArUco dictionary (``cv2.aruco.<name>``).
        legacy_pattern: OpenCV < 4.6 layout (a marker, not a black square, at the top-left); off for new boards.
    """

    squares_x: int = 14
    squares_y: int = 9
    square_length: float = 0.020
    marker_length: float = 0.016
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        # the messages name the options (--board.squares-x, ...) that the CLI's users type
        if self.squares_x < 3 or self.squares_y < 3:
            raise ConfigError(
                f"--board.squares-x and --board.squares-y must be >= 3, got {self.squares_x} x {self.squares_y}"
            )
        if not 0 < self.marker_length < self.square_length:
            raise ConfigError(
                f"need 0 < --board.marker-length ({self.marker_length}) < --board.square-length "
                f"({self.square_length}), in metres"
            )
        import cv2

        if not hasattr(cv2.aruco, self.dictionary):
            raise ConfigError(
                f"--board.dictionary: {self.dictionary!r} is not an OpenCV predefined ArUco dictionary"
            )
        n_markers = (self.squares_x * self.squares_y) // 2
        dict_size = (
            int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else None
        )
        if dict_size is not None and n_markers > dict_size:
            raise ConfigError(
                f"--board.dictionary: {n_markers} markers do not fit in {self.dictionary} ({dict_size} markers)"
            )

    @property
    def size(self) -> tuple[float, float]:
        """(width, height) of the board's chessboard area (m)."""
        return self.squares_x * self.square_length, self.squares_y * self.square_length

    @property
    def n_corners(self) -> int:
        """Number of inner ChArUco corners."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def describe(self) -> str:
        w, h = self.size
        return (
            f"ChArUco {self.squares_x}x{self.squares_y}, squares {self.square_length * 1000:g} mm, markers "
            f"{self.marker_length * 1000:g} mm, {self.dictionary}; board {w * 1000:g} x {h * 1000:g} mm"
        )


def make_board(config: BoardConfig):  # -> cv2.aruco.CharucoBoard (cv2 is imported lazily)
    """The OpenCV ``CharucoBoard`` of ``config``."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.dictionary))
    board = cv2.aruco.CharucoBoard(
        (config.squares_x, config.squares_y), config.square_length, config.marker_length, dictionary
    )
    board.setLegacyPattern(config.legacy_pattern)
    return board


def corner_points(config: BoardConfig) -> npt.NDArray[np.float64]:
    """(n_corners, 3) the inner corners in the board frame (m), indexed by ChArUco corner id."""
    return np.asarray(make_board(config).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def board_image(config: BoardConfig, *, pixels_per_square: int) -> npt.NDArray[np.uint8]:
    """The board's chessboard area as a grey image (H, W) uint8, exactly ``pixels_per_square`` per square."""
    if pixels_per_square < 10:
        raise ConfigError(f"board image: pixels_per_square must be >= 10, got {pixels_per_square}")
    width = config.squares_x * pixels_per_square
    height = config.squares_y * pixels_per_square
    return make_board(config).generateImage((width, height), marginSize=0, borderBits=1)


@dataclasses.dataclass(frozen=True)
class PrintedBoard:
    """What :func:`write_board_pdf` wrote.

    Attributes:
        path: the PDF.
        page_size_mm: (width, height) of the page (mm).
        dpi: the page's resolution (pixels per inch), chosen so one square is a whole number of pixels.
        pixels_per_square: pixels per chessboard square in the embedded image.
        board_origin_px: (x, y) pixel of the board's top-left corner in the page image.
        page: the page image (H, W) uint8 that the PDF holds.
    """

    path: Path
    page_size_mm: tuple[float, float]
    dpi: float
    pixels_per_square: int
    board_origin_px: tuple[int, int]
    page: npt.NDArray[np.uint8]


def write_board_pdf(
    config: BoardConfig,
    path: str | Path,
    *,
    dpi: float = 600.0,
    margin_mm: float = 8.0,
    label_mm: float = 10.0,
) -> PrintedBoard:
    """Write a one-page PDF of the board at exact physical scale (print it at 100 %, "actual size").

    The page is the board plus ``margin_mm`` of white on every side and a ``label_mm`` strip below it that
    states the board's parameters and the length a ruler should measure. The resolution is adjusted from
    ``dpi`` so that a square is a whole number of pixels; the PDF records it, so its page is exactly the
    board's size plus the margins.
    """
    from PIL import Image, ImageDraw, ImageFont

    if not 72 <= dpi <= 2400:  # above 2400 dpi the page image alone takes gigabytes
        raise ConfigError(f"board pdf: --dpi must be in [72, 2400], got {dpi}")
    if not 0 <= margin_mm < 1000 or not 0 <= label_mm < 1000:
        raise ConfigError(f"board pdf: --margin-mm must be in [0, 1000) mm, got {margin_mm}")
    if Path(path).suffix.lower() != ".pdf":
        raise ConfigError(f"board pdf: {path}: the name must end in .pdf (the board is written as a PDF)")
    square_mm = config.square_length * 1000.0
    pixels_per_square = int(round(square_mm / MM_PER_INCH * dpi))
    exact_dpi = pixels_per_square * MM_PER_INCH / square_mm
    px_per_mm = exact_dpi / MM_PER_INCH
    margin_px = int(round(margin_mm * px_per_mm))
    label_px = int(round(label_mm * px_per_mm))
    board = board_image(config, pixels_per_square=pixels_per_square)
    bh, bw = board.shape
    page = np.full((bh + 2 * margin_px + label_px, bw + 2 * margin_px), 255, dtype=np.uint8)
    page[margin_px : margin_px + bh, margin_px : margin_px + bw] = board

    image = Image.fromarray(page, mode="L")
    draw = ImageDraw.Draw(image)
    text_px = max(10, int(round(3.5 * px_per_mm)))
    try:
        font = ImageFont.load_default(size=text_px)
    except TypeError:  # Pillow < 10.1 has one bitmap size only
        font = ImageFont.load_default()
    w_mm, h_mm = (s * 1000.0 for s in config.size)
    lines = [
        config.describe(),
        f"Print at 100% (actual size). The squares must span {w_mm:g} mm x {h_mm:g} mm; "
        f"one square {square_mm:g} mm.",
    ]
    y = margin_px + bh + int(round(1.5 * px_per_mm))
    for line in lines:
        draw.text((margin_px, y), line, fill=0, font=font)
        y += int(text_px * 1.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Bilevel, so Pillow stores the page losslessly (CCITT G4) instead of as a JPEG with ringing at the edges.
    image.convert("1", dither=Image.Dither.NONE).save(path, format="PDF", resolution=exact_dpi)
    page_size_mm = (page.shape[1] / px_per_mm, page.shape[0] / px_per_mm)
    return PrintedBoard(
        path=path,
        page_size_mm=page_size_mm,
        dpi=exact_dpi,
        pixels_per_square=pixels_per_square,
        board_origin_px=(margin_px, margin_px),
        page=np.asarray(image),
    )


def pdf_page_size_mm(path: str | Path) -> tuple[float, float]:
    """(width, height) in mm of the first page's MediaBox of a PDF (a plain reader for checking our output)."""
    import re

    data = Path(path).read_bytes()
    match = re.search(rb"/MediaBox\s*\[\s*([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)\s*\]", data)
    if match is None:
        raise ValueError(f"{path}: no /MediaBox found; not a PDF this reader understands")
    x0, y0, x1, y1 = (float(v) for v in match.groups())
    to_mm = MM_PER_INCH / POINTS_PER_INCH
    return (x1 - x0) * to_mm, (y1 - y0) * to_mm
