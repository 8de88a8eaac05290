"""The hand-eye solve: from (flange pose, board pose) pairs to the camera's extrinsics.

Two setups (DROID's):

- ``eye_to_hand`` (third-person camera, board on the gripper): unknowns ``X = T_base_cam`` and
  ``Y = T_flange_board``; each pair obeys ``T_cam_board_i = X^-1 @ T_base_flange_i @ Y``.
- ``eye_in_hand`` (wrist camera, board on the table): unknowns ``X = T_flange_cam`` and
  ``Y = T_base_board``; each pair obeys ``T_cam_board_i = X^-1 @ T_base_flange_i^-1 @ Y``.

So with ``G_i = T_base_flange_i`` (eye-to-hand) or its inverse (eye-in-hand), ``T_cam_board_i = X^-1 G_i Y``.

The closed-form OpenCV solvers (``cv2.calibrateHandEye``: Tsai, Park, Horaud, Andreff, Daniilidis;
``cv2.calibrateRobotWorldHandEye``: Shah, Li) give a first estimate; ``auto`` runs them all on the training
pairs and keeps the most consistent. Outlier pairs are rejected on their residual, and the estimate is then
refined by minimising the reprojection error of every board corner over ``X`` and ``Y`` together. DROID's
validation is kept: a random 70/30 split, the model fitted on 70 % predicts the flange pose of each held-out
pair from its board detection, and the errors (mm, degrees) and reprojection RMS (px) must be within the
thresholds for the result to be accepted.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from calibration.errors import DegeneratePosesError, NotEnoughViewsError
from robot.geometry import FloatArray, invert_pose, make_pose

log = logging.getLogger(__name__)


class Setup(str, enum.Enum):
    """Where the camera and the board are."""

    EYE_TO_HAND = "eye_to_hand"  # camera fixed in the base frame, board on the gripper
    EYE_IN_HAND = "eye_in_hand"  # camera on the flange, board fixed in the base frame


HAND_EYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
ROBOT_WORLD_METHODS = ("shah", "li")
METHODS = HAND_EYE_METHODS + ROBOT_WORLD_METHODS


@dataclasses.dataclass(frozen=True)
class Pair:
    """One view: the flange pose and what the camera saw of the board at the same instant.

    Attributes:
        T_base_flange: (4, 4) the measured flange pose.
        T_cam_board: (4, 4) the board pose from PnP.
        object_points: (n, 3) the board corners seen (board frame, m).
        image_points: (n, 2) where they were seen (px).
    """

    T_base_flange: FloatArray
    T_cam_board: FloatArray
    object_points: FloatArray
    image_points: FloatArray


@dataclasses.dataclass(frozen=True)
class SolveConfig:
    """Attributes:
    method: ``auto`` (try every method, keep the most consistent) or one of ``tsai``, ``park``,
        ``horaud``, ``andreff``, ``daniilidis`` (DROID's), ``shah``, ``li``.
    refine: minimise the corners' reprojection error over both unknowns after the closed-form solve.
    validation_fraction: share of the pairs held out for validation (DROID: 0.3).
    seed: of the random split.
    min_pairs: fewest usable pairs (DROID: 10).
    outlier_factor: a pair is an outlier when its residual exceeds this many times the median residual ...
    outlier_floor_mm, outlier_floor_deg: ... and these floors (so clean data loses no pairs).
    max_outlier_fraction: refuse when more pairs than this are outliers.
    max_translation_mm: accept only when the held-out flange-position RMS error is below this (5 mm: the
        accuracy a calibration is held to; DROID's threshold is an MSE of 1e-3 m^2, 32 mm RMS) ...
    max_rotation_deg: ... and the held-out flange-rotation RMS error below this (0.5 deg) ...
    max_reprojection_px: ... and the held-out reprojection RMS below this (DROID: 3 px).
    min_rotation_deg: the pose set is degenerate when the relative rotations span less than this about
        their second principal axis (hand-eye needs rotations about two non-parallel axes).
    """

    method: str = "auto"
    refine: bool = True
    validation_fraction: float = 0.3
    seed: int = 0
    min_pairs: int = 10
    outlier_factor: float = 4.0
    outlier_floor_mm: float = 5.0
    outlier_floor_deg: float = 0.5
    max_outlier_fraction: float = 0.25
    max_translation_mm: float = 5.0
    max_rotation_deg: float = 0.5
    max_reprojection_px: float = 3.0
    min_rotation_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.method != "auto" and self.method not in METHODS:
            raise ValueError(f"solve.method must be 'auto' or one of {METHODS}, got {self.method!r}")
        if not 0 <= self.validation_fraction < 0.9:
            raise ValueError(f"solve.validation_fraction must be in [0, 0.9), got {self.validation_fraction}")


@dataclasses.dataclass(frozen=True)
class Residuals:
    """Errors of a model on a set of pairs.

    Attributes:
        translation_mm: per pair, the distance between the measured flange position and the one predicted
            from the board detection (mm).
        rotation_deg: per pair, the angle between measured and predicted flange orientation (deg).
        reprojection_px: per pair, the RMS distance between seen corners and the model's projection (px).
    """

    translation_mm: FloatArray
    rotation_deg: FloatArray
    reprojection_px: FloatArray

    @property
    def n(self) -> int:
        return int(len(self.translation_mm))

    def rms(self) -> tuple[float, float, float]:
        """(translation mm, rotation deg, reprojection px) RMS over the pairs."""
        if self.n == 0:
            return (math.nan, math.nan, math.nan)
        return tuple(
            float(np.sqrt(np.mean(np.square(a))))
            for a in (self.translation_mm, self.rotation_deg, self.reprojection_px)
        )  # type: ignore[return-value]

    def summary(self) -> dict[str, float]:
        t, r, p = self.rms()
        return {"n": self.n, "translation_rms_mm": t, "rotation_rms_deg": r, "reprojection_rms_px": p}


@dataclasses.dataclass(frozen=True)
class Conditioning:
    """How well the flange motions constrain the problem.

    Attributes:
        rotation_spread_deg: RMS relative rotation about each principal axis of the relative rotations
            (largest first); the second must be well above zero.
        translation_spread_m: RMS of the flange positions about their mean, per principal axis.
    """

    rotation_spread_deg: tuple[float, float, float]
    translation_spread_m: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class HandEyeResult:
    """A solved calibration.

    Attributes:
        setup: eye-to-hand or eye-in-hand.
        X: the camera pose: ``T_base_cam`` (eye-to-hand) or ``T_flange_cam`` (eye-in-hand).
        Y: the board pose: ``T_flange_board`` (eye-to-hand) or ``T_base_board`` (eye-in-hand).
        method: the closed-form method kept (``+refine`` when refined).
        n_pairs: usable pairs given.
        train, validation: indices (into the pairs given) used to fit and held out.
        outliers: (index, reason) of pairs rejected.
        train_residuals, validation_residuals: of the train-only model (the reported accuracy).
        final_residuals: of the saved model (fitted on every inlier) on every inlier.
        methods: per closed-form method, its training (translation RMS mm, rotation RMS deg).
        conditioning: of the flange motions.
        refusals: why the result is outside the thresholds (empty: accepted).
    """

    setup: Setup
    X: FloatArray
    Y: FloatArray
    method: str
    n_pairs: int
    train: tuple[int, ...]
    validation: tuple[int, ...]
    outliers: tuple[tuple[int, str], ...]
    train_residuals: Residuals
    validation_residuals: Residuals
    final_residuals: Residuals
    methods: dict[str, tuple[float, float]]
    conditioning: Conditioning
    refusals: tuple[str, ...]

    @property
    def accepted(self) -> bool:
        return not self.refusals

    def report(self) -> str:
        """A human-readable account: method comparison, residuals, outliers, verdict."""
        name = "T_base_cam" if self.setup is Setup.EYE_TO_HAND else "T_flange_cam"
        lines = [
            f"hand-eye ({self.setup.value}): {self.n_pairs} pairs, {len(self.train)} train / "
            f"{len(self.validation)} held out, method {self.method}"
        ]
        for m, (t, r) in sorted(self.methods.items(), key=lambda kv: kv[1][0]):
            lines.append(f"  {m:<11s} train RMS {t:8.2f} mm {r:7.3f} deg")
        for label, res in (
            ("train", self.train_residuals),
            ("held-out", self.validation_residuals),
            ("final fit", self.final_residuals),
        ):
            t, r, p = res.rms()
            lines.append(f"  {label:<9s} ({res.n:2d} pairs): {t:6.2f} mm  {r:6.3f} deg  {p:5.2f} px RMS")
        for i, why in self.outliers:
            lines.append(f"  rejected pair {i}: {why}")
        xyz = self.X[:3, 3]
        rpy = np.rad2deg(Rotation.from_matrix(self.X[:3, :3]).as_euler("xyz"))
        lines.append(
            f"  {name}: xyz {np.round(xyz, 4).tolist()} m, euler xyz {np.round(rpy, 2).tolist()} deg"
        )
        lines.append("  ACCEPTED" if self.accepted else "  REFUSED: " + "; ".join(self.refusals))
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------


def _G(pair: Pair, setup: Setup) -> FloatArray:
    return pair.T_base_flange if setup is Setup.EYE_TO_HAND else invert_pose(pair.T_base_flange)


def predicted_board(X: FloatArray, Y: FloatArray, pair: Pair, setup: Setup) -> FloatArray:
    """The board pose ``T_cam_board`` the model predicts for a pair's flange pose."""
    return invert_pose(X) @ _G(pair, setup) @ Y


def predicted_flange(X: FloatArray, Y: FloatArray, T_cam_board: FloatArray, setup: Setup) -> FloatArray:
    """The flange pose ``T_base_flange`` the model predicts from a board detection (DROID's validation)."""
    G = X @ T_cam_board @ invert_pose(Y)
    return G if setup is Setup.EYE_TO_HAND else invert_pose(G)


def residuals(X: FloatArray, Y: FloatArray, pairs: Sequence[Pair], setup: Setup, K: FloatArray) -> Residuals:
    """Per pair: flange position (mm) and rotation (deg) prediction errors, and reprojection RMS (px)."""
    from calibration.detect import project

    t_mm, r_deg, px = [], [], []
    for pair in pairs:
        F = predicted_flange(X, Y, pair.T_cam_board, setup)
        t_mm.append(1000.0 * float(np.linalg.norm(F[:3, 3] - pair.T_base_flange[:3, 3])))
        r_deg.append(
            float(np.rad2deg(Rotation.from_matrix(F[:3, :3].T @ pair.T_base_flange[:3, :3]).magnitude()))
        )
        uv = project(predicted_board(X, Y, pair, setup), pair.object_points, K)
        px.append(float(np.sqrt(np.mean(np.sum((uv - pair.image_points) ** 2, axis=1)))))
    return Residuals(np.array(t_mm), np.array(r_deg), np.array(px))


def conditioning(pairs: Sequence[Pair]) -> Conditioning:
    """Principal spreads of the relative flange rotations (about the mean orientation) and of the positions."""
    R = Rotation.from_matrix(np.stack([p.T_base_flange[:3, :3] for p in pairs]))
    rel = (R.mean().inv() * R).as_rotvec()  # in the base frame, about the mean orientation
    s_rot = np.sqrt(np.linalg.svd(rel.T @ rel / len(pairs), compute_uv=False))
    pos = np.stack([p.T_base_flange[:3, 3] for p in pairs])
    s_pos = np.linalg.svd(pos - pos.mean(0), compute_uv=False) / np.sqrt(len(pairs))
    return Conditioning(tuple(float(np.rad2deg(s)) for s in s_rot), tuple(float(s) for s in s_pos))  # type: ignore[arg-type]


def check_conditioning(pairs: Sequence[Pair], *, min_rotation_deg: float) -> Conditioning:
    """Raise :class:`DegeneratePosesError` when the flange motions cannot determine the hand-eye transform."""
    c = conditioning(pairs)
    big, second, _ = c.rotation_spread_deg
    if big < min_rotation_deg:
        raise DegeneratePosesError(
            f"the flange barely rotates between views (RMS {big:.2f} deg < {min_rotation_deg} deg): with pure "
            "translations the camera rotation is known but its position is not; add views with varied tilt"
        )
    if second < min_rotation_deg:
        raise DegeneratePosesError(
            f"the flange rotates about one axis only (spread about the second axis {second:.2f} deg < "
            f"{min_rotation_deg} deg): the translation along that axis is unobservable; tilt about another axis too"
        )
    return c


def _average_pose(poses: Sequence[FloatArray]) -> FloatArray:
    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in poses])).mean().as_matrix()
    return make_pose(R, np.mean([T[:3, 3] for T in poses], axis=0))


def _split(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    return T[:3, :3].copy(), T[:3, 3].reshape(3, 1).copy()


def closed_form(pairs: Sequence[Pair], setup: Setup, method: str) -> tuple[FloatArray, FloatArray]:
    """``(X, Y)`` by one of OpenCV's closed-form solvers."""
    import cv2

    if method in HAND_EYE_METHODS:
        flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
        # eye-in-hand: gripper2base = T_base_flange gives T_flange_cam; eye-to-hand: passing T_flange_base
        # instead gives T_base_cam (DROID's trick)
        A = [
            _split(p.T_base_flange if setup is Setup.EYE_IN_HAND else invert_pose(p.T_base_flange))
            for p in pairs
        ]
        B = [_split(p.T_cam_board) for p in pairs]
        R, t = cv2.calibrateHandEye(
            [a[0] for a in A], [a[1] for a in A], [b[0] for b in B], [b[1] for b in B], method=flag
        )
        X = make_pose(R, t.ravel())
        Y = _average_pose([invert_pose(_G(p, setup)) @ X @ p.T_cam_board for p in pairs])
        return X, Y
    if method in ROBOT_WORLD_METHODS:
        flag = getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{method.upper()}")
        T_flange_base = [invert_pose(p.T_base_flange) for p in pairs]
        if setup is Setup.EYE_IN_HAND:
            W = [_split(p.T_cam_board) for p in pairs]  # world = board
        else:
            W = [_split(invert_pose(p.T_cam_board)) for p in pairs]  # the board plays the camera
        B = [_split(T) for T in T_flange_base]
        R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
            [w[0] for w in W], [w[1] for w in W], [b[0] for b in B], [b[1] for b in B], method=flag
        )
        T_world_base = make_pose(R_bw, t_bw.ravel())
        T_cam_gripper = make_pose(R_gc, t_gc.ravel())
        if setup is Setup.EYE_IN_HAND:  # T_board_base, T_cam_flange
            return invert_pose(T_cam_gripper), invert_pose(T_world_base)
        return invert_pose(T_world_base), invert_pose(T_cam_gripper)  # T_base_cam, T_flange_board
    raise ValueError(f"unknown hand-eye method {method!r}; choose from {METHODS}")


def refine(
    X: FloatArray, Y: FloatArray, pairs: Sequence[Pair], setup: Setup, K: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Minimise the reprojection error (px) of all corners of all pairs over ``X`` and ``Y`` together."""
    from scipy.optimize import least_squares

    G = [_G(p, setup) for p in pairs]
    obj = [p.object_points for p in pairs]
    img = [p.image_points for p in pairs]
    K = np.asarray(K, dtype=np.float64)

    def unpack(v: npt.NDArray[np.float64]) -> tuple[FloatArray, FloatArray]:
        dX = make_pose(Rotation.from_rotvec(v[0:3]).as_matrix(), v[3:6])
        dY = make_pose(Rotation.from_rotvec(v[6:9]).as_matrix(), v[9:12])
        return X @ dX, Y @ dY

    def fun(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        Xv, Yv = unpack(v)
        Xi = invert_pose(Xv)
        out = []
        for Gi, o, u in zip(G, obj, img):
            T = Xi @ Gi @ Yv
            p = o @ T[:3, :3].T + T[:3, 3]
            uv = p @ K.T
            out.append((uv[:, :2] / uv[:, 2:3] - u).ravel())
        return np.concatenate(out)

    # Levenberg-Marquardt (MINPACK): outlier pairs are already gone and each view passed the reprojection check
    sol = least_squares(fun, np.zeros(12), method="lm", x_scale=np.full(12, 0.01), max_nfev=400)
    return unpack(sol.x)


def _fit(
    pairs: Sequence[Pair], setup: Setup, K: FloatArray, config: SolveConfig, *, refine_it: bool | None = None
) -> tuple[FloatArray, FloatArray, str, dict[str, tuple[float, float]]]:
    """Closed form (the most consistent method when ``auto``), then refinement (when configured)."""
    import cv2

    methods = METHODS if config.method == "auto" else (config.method,)
    scores: dict[str, tuple[float, float]] = {}
    best: tuple[float, str, FloatArray, FloatArray] | None = None
    for m in methods:
        try:
            X, Y = closed_form(pairs, setup, m)
        except (
            cv2.error,
            np.linalg.LinAlgError,
            ValueError,
        ) as exc:  # one failing method must not stop the rest
            scores[m] = (math.nan, math.nan)
            log.warning("hand-eye method %s failed: %s", m, exc)
            if len(methods) == 1:
                raise
            continue
        t, r, _ = residuals(X, Y, pairs, setup, K).rms()
        scores[m] = (t, r)
        score = t / config.max_translation_mm + r / config.max_rotation_deg
        if math.isfinite(score) and (best is None or score < best[0]):
            best = (score, m, X, Y)
    if best is None:
        raise NotEnoughViewsError(f"every hand-eye method failed on {len(pairs)} pairs")
    _, method, X, Y = best
    if config.refine if refine_it is None else refine_it:
        X, Y = refine(X, Y, pairs, setup, K)
        method += "+refine"
    return X, Y, method, scores


def _outliers(res: Residuals, config: SolveConfig) -> npt.NDArray[np.bool_]:
    t_lim = max(config.outlier_floor_mm, config.outlier_factor * float(np.median(res.translation_mm)))
    r_lim = max(config.outlier_floor_deg, config.outlier_factor * float(np.median(res.rotation_deg)))
    return (res.translation_mm > t_lim) | (res.rotation_deg > r_lim)


def _why(res: Residuals, i: int) -> str:
    return (
        f"residual {res.translation_mm[i]:.1f} mm / {res.rotation_deg[i]:.2f} deg / "
        f"{res.reprojection_px[i]:.1f} px is an outlier"
    )


def solve_hand_eye(
    pairs: Sequence[Pair], *, setup: Setup, K: FloatArray, config: SolveConfig | None = None
) -> HandEyeResult:
    """Solve, reject outliers, validate on held-out pairs, and say whether the result is acceptable.

    Raises :class:`NotEnoughViewsError` for fewer than ``min_pairs`` pairs and
    :class:`DegeneratePosesError` for a pose set that cannot determine the answer. A result outside the
    thresholds is returned with its ``refusals`` (the store will not save it unless forced).
    """
    config = config or SolveConfig()
    setup = Setup(setup)
    pairs = list(pairs)
    if len(pairs) < config.min_pairs:
        raise NotEnoughViewsError(
            f"{len(pairs)} usable views < {config.min_pairs} required: move through more poses with the board in view"
        )
    cond = check_conditioning(pairs, min_rotation_deg=config.min_rotation_deg)

    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(pairs))
    n_val = int(round(config.validation_fraction * len(pairs)))
    val_idx = np.sort(order[:n_val])
    train_idx = np.sort(order[n_val:])

    # Fit on the training pairs, dropping outliers until none is left (at most a few rounds).
    keep = train_idx.copy()
    outliers: list[tuple[int, str]] = []
    # (closed form only while looking for outliers: refinement is for the final inlier set)
    X, Y, method, scores = _fit([pairs[i] for i in keep], setup, K, config, refine_it=False)
    for _ in range(3):
        res = residuals(X, Y, [pairs[i] for i in keep], setup, K)
        bad = _outliers(res, config)
        if not bad.any() or len(keep) - bad.sum() < 3:
            break
        outliers += [(int(keep[j]), _why(res, j)) for j in np.nonzero(bad)[0]]
        keep = keep[~bad]
        X, Y, method, scores = _fit([pairs[i] for i in keep], setup, K, config, refine_it=False)
    if config.refine:
        X, Y = refine(X, Y, [pairs[i] for i in keep], setup, K)
        method += "+refine"
    train_res = residuals(X, Y, [pairs[i] for i in keep], setup, K)

    # Held-out pairs: the train-only model predicts them; outliers among them are counted, not hidden.
    val_keep = val_idx
    if len(val_idx):
        full = residuals(X, Y, [pairs[i] for i in val_idx], setup, K)
        t_lim = max(
            config.outlier_floor_mm, config.outlier_factor * float(np.median(train_res.translation_mm))
        )
        r_lim = max(
            config.outlier_floor_deg, config.outlier_factor * float(np.median(train_res.rotation_deg))
        )
        bad = (full.translation_mm > t_lim) | (full.rotation_deg > r_lim)
        outliers += [(int(val_idx[j]), _why(full, j)) for j in np.nonzero(bad)[0]]
        val_keep = val_idx[~bad]
    val_res = residuals(X, Y, [pairs[i] for i in val_keep], setup, K)

    # The saved model uses every inlier.
    inliers = np.sort(np.concatenate([keep, val_keep]))
    Xf, Yf, method_f, _ = _fit(
        [pairs[i] for i in inliers], setup, K, dataclasses.replace(config, method=method.split("+")[0])
    )
    final_res = residuals(Xf, Yf, [pairs[i] for i in inliers], setup, K)

    refusals: list[str] = []
    frac = len(outliers) / len(pairs)
    if frac > config.max_outlier_fraction:
        refusals.append(
            f"{len(outliers)} of {len(pairs)} pairs are outliers (> {config.max_outlier_fraction:.0%}): "
            "views and flange poses disagree (latency? a loose board? wrong intrinsics?)"
        )
    check = val_res if val_res.n else train_res
    label = "held-out" if val_res.n else "training"
    t, r, p = check.rms()
    if not t <= config.max_translation_mm:
        refusals.append(f"{label} translation RMS {t:.1f} mm > {config.max_translation_mm} mm")
    if not r <= config.max_rotation_deg:
        refusals.append(f"{label} rotation RMS {r:.2f} deg > {config.max_rotation_deg} deg")
    if not p <= config.max_reprojection_px:
        refusals.append(f"{label} reprojection RMS {p:.2f} px > {config.max_reprojection_px} px")
    if len(inliers) < config.min_pairs:
        refusals.append(f"only {len(inliers)} inlier pairs < {config.min_pairs}")
    return HandEyeResult(
        setup=setup,
        X=Xf,
        Y=Yf,
        method=method_f,
        n_pairs=len(pairs),
        train=tuple(int(i) for i in train_idx),
        validation=tuple(int(i) for i in val_idx),
        outliers=tuple(sorted(outliers)),
        train_residuals=train_res,
        validation_residuals=val_res,
        final_residuals=final_res,
        methods=scores,
        conditioning=cond,
        refusals=tuple(refusals),
    )
