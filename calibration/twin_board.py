"""The ChArUco board in the MuJoCo twin: a thin textured box on the gripper or on the table.

Use through the twin's ``edit_spec`` hook, e.g. ``Twin(config, edit_spec=GripperBoard(board).edit)``. Each
placement knows the true pose of the board frame (see :mod:`calibration.board`) in its parent frame, which
tests use as ground truth for the complementary transform of the hand-eye solve.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from calibration.board import BoardConfig, board_image
from robot.geometry import FloatArray, invert_pose, make_pose

BOARD_BODY = "calibration_board"
BOARD_GEOM = "calibration_board"
_TEXTURE = "calibration_board"
#: flange body added by the twin's scene builder (panda_link8)
FLANGE_BODY = "flange_body"


#: The textured box's +z face carries the image with its u axis along the geom's +x and its v axis along
#: the geom's -y (measured in the twin), so the board frame sits on that face as below.
def _T_geom_board(width: float, height: float, half_thickness: float) -> FloatArray:
    return make_pose(np.diag([1.0, -1.0, -1.0]), [-width / 2, height / 2, half_thickness])


@dataclasses.dataclass(frozen=True)
class TwinBoardConfig:
    """How the board is rendered.

    Attributes:
        board: the board.
        pixels_per_square: texture resolution (a square of 20 mm at 48 px is 0.4 mm per texel).
        margin_squares: white border around the chessboard, in squares (real boards have one).
        thickness: of the box (m).
        print_scale: the printed board's size over ``board``'s (a board printed at 97 % is 0.97), to show
            what a misprint does; the true board frame is then that of the printed board.
    """

    board: BoardConfig = dataclasses.field(default_factory=BoardConfig)
    pixels_per_square: int = 48
    margin_squares: float = 1.0
    thickness: float = 0.002
    print_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.5 <= self.print_scale <= 2.0:
            raise ValueError(
                f"the twin board's print scale (--twin-print-scale) must be within 0.5..2, got {self.print_scale}"
            )

    @property
    def printed_size(self) -> tuple[float, float]:
        """(width, height) of the printed squares (m)."""
        w, h = self.board.size
        return w * self.print_scale, h * self.print_scale


def _texture(config: TwinBoardConfig) -> tuple[npt.NDArray[np.uint8], float, float]:
    """RGB texture with its white margin, and the half sizes (m) of the face it must cover."""
    image = board_image(config.board, pixels_per_square=config.pixels_per_square)
    margin_px = int(round(config.margin_squares * config.pixels_per_square))
    image = np.pad(image, margin_px, constant_values=255)
    margin_m = margin_px / config.pixels_per_square * config.board.square_length * config.print_scale
    w, h = config.printed_size
    return np.repeat(image[..., None], 3, axis=2), w / 2 + margin_m, h / 2 + margin_m


def _add_board(spec, parent, T_parent_board: FloatArray, config: TwinBoardConfig) -> None:
    import mujoco
    from scipy.spatial.transform import Rotation

    rgb, half_w, half_h = _texture(config)
    tex = spec.add_texture(
        name=_TEXTURE,
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=rgb.shape[1],
        height=rgb.shape[0],
        nchannel=3,
    )
    tex.data = rgb.tobytes()
    material = spec.add_material(name=_TEXTURE)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = _TEXTURE
    w, h = config.printed_size
    half_t = config.thickness / 2
    T_parent_geom = T_parent_board @ invert_pose(_T_geom_board(w, h, half_t))
    x, y, z, qw = Rotation.from_matrix(T_parent_geom[:3, :3]).as_quat()
    body = parent.add_body(name=BOARD_BODY, pos=T_parent_geom[:3, 3].tolist(), quat=[qw, x, y, z])
    body.gravcomp = 1.0  # held by magnets / resting: it must not load the arm's servos
    body.add_geom(
        name=BOARD_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[half_w, half_h, half_t],
        material=_TEXTURE,
        mass=0.05,
        contype=0,
        conaffinity=0,  # a visual target only: it must not push the fingers or the table
    )


@dataclasses.dataclass(frozen=True)
class GripperBoard:
    """The board on the gripper, for eye-to-hand calibration of the third-person camera.

    It hangs beside the 2F-85, on the side across its finger axis (the fingers open along the flange's
    (1, 1, 0) diagonal), facing outward along the flange's (1, -1, 0) diagonal and tilted up by ``tilt``,
    so that with the flange pointing down it faces the twin's third-person camera.

    Attributes:
        config: the rendered board.
        offset: distance (m) of the board's centre from the flange axis.
        depth: flange-z (m) of the board's centre (the fingers reach 0.15 m).
        tilt: rotation (rad) of the board's outward normal from horizontal towards the flange's -z.
    """

    config: TwinBoardConfig = dataclasses.field(default_factory=TwinBoardConfig)
    offset: float = 0.08
    depth: float = 0.07
    tilt: float = np.deg2rad(15.0)

    @property
    def T_flange_board(self) -> FloatArray:
        """The true pose of the board frame in the flange frame."""
        out = np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)
        along = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
        normal = np.cos(self.tilt) * out + np.sin(self.tilt) * np.array([0.0, 0.0, -1.0])
        z = -normal  # the board frame's z points into the board
        x = along
        y = np.cross(z, x)
        R = np.stack([x, y, z], axis=1)
        w, h = self.config.printed_size
        centre = self.offset * out + np.array([0.0, 0.0, self.depth])
        return make_pose(R, centre - R @ np.array([w / 2, h / 2, 0.0]))

    @property
    def centre_in_flange(self) -> FloatArray:
        """The board's centre (m, flange frame)."""
        return self.offset * np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0) + np.array([0.0, 0.0, self.depth])

    @property
    def normal_in_flange(self) -> FloatArray:
        """The unit normal out of the printed face (flange frame)."""
        return -self.T_flange_board[:3, 2]

    def edit(self, spec) -> None:
        """The ``edit_spec`` hook: adds the board under the flange body."""
        _add_board(spec, spec.body(FLANGE_BODY), self.T_flange_board, self.config)


@dataclasses.dataclass(frozen=True)
class TableBoard:
    """The board lying on the table, for eye-in-hand calibration of the wrist camera.

    Attributes:
        config: the rendered board.
        centre: (x, y) of the board's centre on the table (m, base frame).
        yaw: rotation (rad) of the board about the base z axis; 0 puts its long side along base y, which is
            the wrist camera's image width when the flange points down.
    """

    config: TwinBoardConfig = dataclasses.field(default_factory=TwinBoardConfig)
    centre: tuple[float, float] = (0.5, 0.0)
    yaw: float = 0.0

    @property
    def T_base_board(self) -> FloatArray:
        """The true pose of the board frame in the base frame (its printed face on z = thickness)."""
        from scipy.spatial.transform import Rotation

        # board x along base -y, y along base -x, z down (into the table): a right-handed frame facing up
        R = Rotation.from_euler("z", self.yaw).as_matrix() @ np.array(
            [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
        )
        w, h = self.config.printed_size
        centre = np.array([self.centre[0], self.centre[1], self.config.thickness])
        return make_pose(R, centre - R @ np.array([w / 2, h / 2, 0.0]))

    def edit(self, spec) -> None:
        """The ``edit_spec`` hook: adds the board on the table, in the world body."""
        _add_board(spec, spec.worldbody, self.T_base_board, self.config)
