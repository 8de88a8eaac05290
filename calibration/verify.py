"""Checking a calibration: how well the cameras' clouds agree with the robot model and with each other.

Two figures, both in millimetres, measurable on the real robot as well as in the twin:

- **gripper agreement**, per camera: the points of its cloud (base frame, through the calibrated
  extrinsics) that lie within ``radius`` of the gripper model are compared with the model's surface
  (sampled from the twin's MJCF of the Panda + 2F-85 at the measured joint positions); the median distance
  is about the depth noise when the extrinsics are right, and grows with their error.
- **cross-camera agreement**: the median distance from each point of the wrist cloud to the nearest
  point of the third-person cloud, over the points both see, and the rigid correction that ICP would apply
  between them.

The ICP is open3d's (:func:`icp`): point-to-plane, with the robot model's own surface normals (from its
meshes) and normals open3d estimates on a camera cloud, point-to-point where a target has too few points to
estimate them. open3d is imported inside :func:`icp` only.

:func:`show` puts the fused cloud over the robot model in a viser scene (127.0.0.1 by default).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from robot.geometry import FloatArray, invert_pose, pose_error
from robot.types import CameraFrame, CameraRole, Observation

F32 = npt.NDArray[np.float32]

#: root body of the Robotiq 2F-85 in the twin's MJCF
GRIPPER_ROOT_BODY = "base"


def frame_cloud(
    frame: CameraFrame, T_base_cam: FloatArray, *, stride: int = 1, max_depth: float = 3.0
) -> F32:
    """(N, 6) float32: xyz in the base frame (m) and rgb in [0, 1] of every valid depth pixel (every ``stride``)."""
    depth = frame.depth[::stride, ::stride]
    rgb = frame.rgb[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0) & (depth < max_depth))
    z = depth[v, u].astype(np.float64)
    K = frame.K
    x = ((u * stride) - K[0, 2]) / K[0, 0] * z
    y = ((v * stride) - K[1, 2]) / K[1, 1] * z
    p = np.stack([x, y, z], axis=1) @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]
    return np.concatenate([p, rgb[v, u] / 255.0], axis=1).astype(np.float32)


def observation_clouds(observation: Observation, *, stride: int = 1) -> dict[CameraRole, F32]:
    """Each camera's cloud in the base frame, through the extrinsics the observation carries."""
    return {
        r: frame_cloud(f, observation.T_base_cam[r], stride=stride) for r, f in observation.frames.items()
    }


class RobotModel:
    """Surface points of the Panda + 2F-85 (the twin's MJCF) at given joint positions, gripper open, with
    the mesh's normal at each (what point-to-plane ICP fits a camera cloud to).

    Only kinematics is used (no physics), so it serves the real robot too.
    """

    def __init__(self, *, spacing: float = 0.002, seed: int = 0) -> None:
        import mujoco

        from robot.sim.scene import SceneConfig, build_spec

        self._mujoco = mujoco
        self.model = build_spec(SceneConfig()).compile()
        self.data = mujoco.MjData(self.model)
        from robot.sim.scene import ARM_JOINTS

        self.arm_qadr = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        rng = np.random.default_rng(seed)
        m = self.model
        gripper_root = m.body(GRIPPER_ROOT_BODY).id
        robot_root = m.body("link0").id if _has_body(m, "link0") else 1

        def under(body: int, root: int) -> bool:
            while body != 0:
                if body == root:
                    return True
                body = m.body_parentid[body]
            return False

        # geom id, local points, local unit normals, on the gripper
        self._geoms: list[tuple[int, F32, F32, bool]] = []
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            if not (under(b, robot_root) or under(b, gripper_root)):
                continue
            if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            pts, normals = _sample_mesh(m, int(m.geom_dataid[g]), spacing, rng)
            self._geoms.append((g, pts, normals, under(b, gripper_root)))

    def surface(self, q_arm: npt.ArrayLike, *, gripper_only: bool = False) -> tuple[FloatArray, FloatArray]:
        """(N, 3) surface points and their (N, 3) unit normals, base frame, at joint positions ``q_arm``."""
        mj = self._mujoco
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[self.arm_qadr] = np.asarray(q_arm, dtype=np.float64)
        mj.mj_kinematics(self.model, self.data)
        pts, nrm = [], []
        for g, local, local_n, on_gripper in self._geoms:
            if gripper_only and not on_gripper:
                continue
            R = self.data.geom_xmat[g].reshape(3, 3)
            pts.append(local @ R.T + self.data.geom_xpos[g])
            nrm.append(local_n @ R.T)
        return np.concatenate(pts).astype(np.float64), np.concatenate(nrm).astype(np.float64)

    def points(self, q_arm: npt.ArrayLike, *, gripper_only: bool = False) -> FloatArray:
        """(N, 3) surface points in the base frame at joint positions ``q_arm`` (gripper open)."""
        return self.surface(q_arm, gripper_only=gripper_only)[0]

    def split(self, q_arm: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(gripper points, all robot points) in the base frame."""
        return self.points(q_arm, gripper_only=True), self.points(q_arm)


def _has_body(model, name: str) -> bool:
    try:
        model.body(name)
        return True
    except KeyError:
        return False


def _sample_mesh(model, mesh_id: int, spacing: float, rng: np.random.Generator) -> tuple[F32, F32]:
    """Points on a mesh's surface (geom frame) at about one per ``spacing**2`` of area, plus its vertices,
    and a unit normal at each (its face's; a vertex takes one of its faces')."""
    va, vn = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    fa, fn = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
    verts = model.mesh_vert[va : va + vn].astype(np.float64)
    faces = model.mesh_face[fa : fa + fn]
    tri = verts[faces]  # (F, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    face_n = cross / np.maximum(2.0 * area, 1e-300)[:, None]
    vert_n = np.zeros_like(verts)
    vert_n[faces.ravel()] = np.repeat(face_n, 3, axis=0)  # a vertex of no face keeps a zero normal
    n = max(1, int(area.sum() / spacing**2))
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return (
        np.concatenate([verts, pts]).astype(np.float32),
        np.concatenate([vert_n, face_n[pick]]).astype(np.float32),
    )


@dataclasses.dataclass(frozen=True)
class GripperAgreement:
    """Attributes:
    n_points: cloud points within ``radius`` of the gripper model.
    median_mm: their median distance to the robot model's surface (mm).
    p90_mm: the 90th percentile (mm).
    """

    n_points: int
    median_mm: float
    p90_mm: float


def gripper_agreement(
    cloud_xyz: npt.ArrayLike, gripper_points: FloatArray, robot_points: FloatArray, *, radius: float = 0.03
) -> GripperAgreement:
    """Distances from the cloud points near the gripper model to the robot model's surface."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(cloud_xyz, dtype=np.float64)[:, :3]
    d_grip, _ = cKDTree(gripper_points).query(xyz, distance_upper_bound=radius)
    near = xyz[np.isfinite(d_grip)]
    if len(near) == 0:
        return GripperAgreement(0, float("nan"), float("nan"))
    d, _ = cKDTree(robot_points).query(near)
    return GripperAgreement(len(near), 1000.0 * float(np.median(d)), 1000.0 * float(np.percentile(d, 90)))


@dataclasses.dataclass(frozen=True)
class CloudAgreement:
    """Attributes:
    n_overlap: source points within ``max_distance`` of the target cloud.
    median_mm: their median nearest-neighbour distance (mm).
    icp_translation_mm, icp_rotation_deg: the rigid correction ICP finds from source to target.
    """

    n_overlap: int
    median_mm: float
    icp_translation_mm: float
    icp_rotation_deg: float


#: fewest target points for normals to be estimated (open3d fits a plane to up to this many neighbours)
NORMAL_NEIGHBOURS = 30


def icp(
    source: FloatArray,
    target: FloatArray,
    *,
    target_normals: FloatArray | None = None,
    max_distance: float = 0.02,
    iterations: int = 30,
    point_to_plane: bool = True,
) -> FloatArray:
    """The rigid ``T`` (base frame) that open3d's ICP finds to move ``source`` onto ``target`` (both (N, 3)).
    See :func:`icp_with_normals`, which also returns the target normals it used."""
    return icp_with_normals(
        source,
        target,
        target_normals=target_normals,
        max_distance=max_distance,
        iterations=iterations,
        point_to_plane=point_to_plane,
    )[0]


def icp_with_normals(
    source: FloatArray,
    target: FloatArray,
    *,
    target_normals: FloatArray | None = None,
    max_distance: float = 0.02,
    iterations: int = 30,
    point_to_plane: bool = True,
) -> tuple[FloatArray, FloatArray | None]:
    """(``T``, the (N, 3) target normals the fit used, None for point-to-point): open3d's ICP moving
    ``source`` onto ``target`` (both (N, 3), base frame).

    Point-to-plane (``point_to_plane``, the default) uses ``target_normals`` where given (the robot model's
    mesh normals) and otherwise estimates them from the target's ``NORMAL_NEIGHBOURS`` nearest points (within
    ``max_distance``); with fewer target points than that, or with ``point_to_plane=False``, it is
    point-to-point. Pairs further apart than ``max_distance`` are not correspondences, and a Tukey loss of
    half that scale down-weights the far ones that are (what the worst-tenth trim of a hand-made ICP did).
    """
    from robot.cloud_io import require_open3d, to_open3d

    o3d = require_open3d()
    reg = o3d.pipelines.registration
    src = to_open3d(np.asarray(source, dtype=np.float64)[:, :3])
    tgt_xyz = np.asarray(target, dtype=np.float64)[:, :3]
    tgt = to_open3d(tgt_xyz, normals=target_normals)
    if point_to_plane and target_normals is None and len(tgt_xyz) >= NORMAL_NEIGHBOURS:
        search = o3d.geometry.KDTreeSearchParamHybrid(radius=max_distance, max_nn=NORMAL_NEIGHBOURS)
        tgt.estimate_normals(search)
    plane = point_to_plane and tgt.has_normals()
    kernel = reg.TukeyLoss(k=max_distance / 2)
    estimation = (
        reg.TransformationEstimationPointToPlane(kernel)
        if plane
        else reg.TransformationEstimationPointToPoint(False)
    )
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=iterations)
    result = reg.registration_icp(src, tgt, max_distance, np.eye(4), estimation, criteria)
    normals = np.asarray(tgt.normals, dtype=np.float64).copy() if plane else None
    return np.array(result.transformation, dtype=np.float64), normals


def cloud_agreement(
    source_xyz: npt.ArrayLike,
    target_xyz: npt.ArrayLike,
    *,
    max_distance: float = 0.02,
    iterations: int = 30,
    max_points: int = 20000,
    seed: int = 0,
) -> CloudAgreement:
    """How well two clouds of the same static scene (base frame) overlap, and the ICP correction between them."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    src = np.asarray(source_xyz, dtype=np.float64)[:, :3]
    tgt = np.asarray(target_xyz, dtype=np.float64)[:, :3]
    if len(src) > max_points:
        src = src[rng.choice(len(src), max_points, replace=False)]
    tree = cKDTree(tgt)
    d, _ = tree.query(src, distance_upper_bound=max_distance)
    ok = np.isfinite(d)
    if ok.sum() < 10:
        return CloudAgreement(int(ok.sum()), float("nan"), float("nan"), float("nan"))
    median = 1000.0 * float(np.median(d[ok]))
    T = icp(src, tgt, max_distance=max_distance, iterations=iterations)
    return CloudAgreement(
        int(ok.sum()),
        median,
        1000.0 * float(np.linalg.norm(T[:3, 3])),
        float(np.rad2deg(Rotation.from_matrix(T[:3, :3]).magnitude())),
    )


@dataclasses.dataclass(frozen=True)
class VerifyThresholds:
    """When a calibration fails verification (half the 5 mm / 0.5 deg it is held to, so an error of that size
    fails with margin; the true twin calibrations measure 0.1-0.3 mm and 0.01-0.06 deg).

    Attributes:
        max_translation_mm: the largest error a check may imply (mm) ...
        max_rotation_deg: ... and the largest rotation (deg).
        min_robot_points: fewest cloud points on the robot for the robot-model check.
        min_board_corners: fewest board corners in each camera for the board check.
    """

    max_translation_mm: float = 2.5
    max_rotation_deg: float = 0.25
    min_robot_points: int = 500
    min_board_corners: int = 10

    def describe(self) -> str:
        return f"limits {self.max_translation_mm:g} mm / {self.max_rotation_deg:g} deg"


@dataclasses.dataclass(frozen=True)
class ExtrinsicCheck:
    """One check's figure: the error it implies.

    Attributes:
        name: ``robot model`` (one camera's cloud ICP-fitted to the robot model: the camera's extrinsic error),
            ``board`` (the board seen by both cameras: where each puts it), ``clouds`` (the wrist cloud
            ICP-fitted to the third-person cloud and the robot model: the wrist extrinsic error that implies).
        n: points (or corners) it used.
        translation_mm, rotation_deg: the implied error: at the camera (robot model, clouds) or between the
            two cameras' board poses, at the board's centre (board).
        note: what the figure misses, if anything.
    """

    name: str
    n: int
    translation_mm: float
    rotation_deg: float
    note: str = ""

    def within(self, t: VerifyThresholds) -> bool:
        return self.translation_mm <= t.max_translation_mm and self.rotation_deg <= t.max_rotation_deg

    def describe(self) -> str:
        what = {
            "robot model": "cloud vs robot model: ICP implies an extrinsic error of",
            "board": "the board seen by both cameras: their poses of it differ by",
            "clouds": "wrist vs third-person cloud + robot model: ICP implies a wrist error of",
        }[self.name]
        said = f"{what} {self.translation_mm:.2f} mm / {self.rotation_deg:.3f} deg ({self.n} points)"
        return f"{said}; {self.note}" if self.note else said


def _error_at_camera(C: FloatArray, role: CameraRole, T_parent_cam: FloatArray, T_base_flange: FloatArray):
    """(mm, deg) of the extrinsic correction that the base-frame cloud correction ``C`` stands for."""
    if role is CameraRole.THIRD_PERSON:
        corrected = C @ T_parent_cam
    else:  # the wrist cloud moves with T_base_flange @ T_flange_cam
        corrected = invert_pose(T_base_flange) @ C @ T_base_flange @ T_parent_cam
    dp, dr = pose_error(corrected, T_parent_cam)
    return 1000.0 * dp, float(np.rad2deg(dr))


def robot_check(
    cloud_xyz: npt.ArrayLike,
    robot_points: FloatArray,
    *,
    role: CameraRole,
    T_parent_cam: FloatArray,
    T_base_flange: FloatArray,
    radius: float = 0.03,
    min_height: float = 0.01,
    tree=None,
    robot_normals: FloatArray | None = None,
) -> ExtrinsicCheck:
    """The camera's cloud points on the robot (within ``radius`` of the model, above the table top) fitted
    to the robot model by ICP: the fit is the extrinsic error, whatever part of the arm is in view.

    ``tree``: a ``scipy.spatial.cKDTree`` of ``robot_points`` to reuse; ``robot_normals``: the model's
    (N, 3) surface normals (:meth:`RobotModel.surface`), for point-to-plane ICP without estimating them."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(cloud_xyz, dtype=np.float64)[:, :3]
    tree = tree if tree is not None else cKDTree(robot_points)
    d, _ = tree.query(xyz, distance_upper_bound=radius)
    near = xyz[np.isfinite(d) & (xyz[:, 2] > min_height)]  # the table under link0 is not the robot
    if len(near) < 10:
        return ExtrinsicCheck("robot model", len(near), float("nan"), float("nan"))
    C = icp(near, robot_points, target_normals=robot_normals, max_distance=radius, iterations=40)
    t, r = _error_at_camera(C, role, T_parent_cam, T_base_flange)
    return ExtrinsicCheck("robot model", len(near), t, r)


def board_check(
    T_base_board_third_person: FloatArray, T_base_board_wrist: FloatArray, centre: npt.ArrayLike, n: int
) -> ExtrinsicCheck:
    """The board's pose through each camera (``T_base_cam @ T_cam_board``): how far apart at its centre."""
    c = np.append(np.asarray(centre, float), 1.0)
    dp = float(np.linalg.norm((T_base_board_third_person @ c)[:3] - (T_base_board_wrist @ c)[:3]))
    _, dr = pose_error(T_base_board_third_person, T_base_board_wrist)
    return ExtrinsicCheck("board", n, 1000.0 * dp, float(np.rad2deg(dr)))


#: a motion that moves the matched points along their normals by less than this fraction of its size (RMS)
#: is one the scene does not fix (see :func:`observable_motions`)
MIN_INFORMATION = 0.04


@dataclasses.dataclass(frozen=True)
class Observability:
    """Which small rigid motions of a cloud its point-to-plane fit can tell.

    Attributes:
        centre: (3,) the points' centroid, which the motions turn about.
        scale: the RMS distance (m) of the points from ``centre``: a rotation of ``w`` rad is compared with a
            translation of ``w * scale`` m, about the distance it moves a point.
        information: (6,) per direction, the mean squared motion along the normals that a unit motion makes
            (ascending: 0 for a motion the scene cannot see, 1 for one straight along every normal).
        directions: (6, 6) the matching unit twists (columns: rotation * scale, then translation).
        observable: (6,) bool: ``information >= MIN_INFORMATION``.
    """

    centre: FloatArray
    scale: float
    information: FloatArray
    directions: FloatArray
    observable: npt.NDArray[np.bool_]

    def project(self, C: FloatArray, *, about: npt.ArrayLike | None = None) -> FloatArray:
        """A small base-frame correction ``C`` (4x4) less its part in the directions the scene does not fix.

        What is left depends on the point the motions are told about (a tilt about a camera above a plane
        is a tilt about the plane's centre plus a slide along it): ``about`` (e.g. the camera's centre, so
        that a camera's own turn stays a turn) or, by default, :attr:`centre`."""
        from scipy.spatial.transform import Rotation

        a = self.centre if about is None else np.asarray(about, dtype=np.float64)
        x = np.concatenate(
            [Rotation.from_matrix(C[:3, :3]).as_rotvec() * self.scale, C[:3, :3] @ a + C[:3, 3] - a]
        )
        null = self.directions[:, ~self.observable].copy()
        if null.size:
            # each direction's motion at ``a``: t_a = t_centre + w x (a - centre)
            null[3:] += np.cross(null[:3].T / self.scale, a - self.centre).T
            Q, _ = np.linalg.qr(null)
            x = x - Q @ (Q.T @ x)
        R = Rotation.from_rotvec(x[:3] / self.scale).as_matrix()
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R, a + x[3:] - R @ a
        return out

    def unobserved(self) -> list[str]:
        """The motions the scene does not fix, in words (base frame), e.g. ``rotation about (0.00, 0.00,
        1.00)``."""
        words = []
        for k in np.flatnonzero(~self.observable):
            v = self.directions[:, k]
            rot, tr = v[:3], v[3:]
            kind, axis = (
                ("rotation about", rot)
                if np.linalg.norm(rot) >= np.linalg.norm(tr)
                else ("translation along", tr)
            )
            axis = axis / np.linalg.norm(axis)
            axis = np.round(axis * np.sign(axis[np.argmax(np.abs(axis))]), 2) + 0.0  # no "-0.00"
            words.append(f"{kind} ({axis[0]:.2f}, {axis[1]:.2f}, {axis[2]:.2f})")
        return words


def observable_motions(
    points: npt.ArrayLike, normals: npt.ArrayLike, *, min_information: float = MIN_INFORMATION
) -> Observability:
    """Which motions a point-to-plane fit of ``points`` (each matched to a target point with unit
    ``normals``) can tell (Gelfand et al., "Geometrically stable sampling for the ICP algorithm", 2003).

    A motion (rotation ``w`` about the centroid ``c``, translation ``t``) changes point i's distance to its
    plane by ``((p_i - c) x n_i) . w + n_i . t``; the eigenvectors of the mean outer product of those rows,
    the rotation scaled by the points' RMS distance from ``c``, are the directions, their eigenvalues the
    information. A plane fixes its height and its two tilts, nothing else: a turn about its normal or a slide
    along it leaves every point on it, and ICP's answer there is whatever the clutter, the occlusion edges
    and the normals' noise pull it to."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    n = np.asarray(normals, dtype=np.float64)[:, :3]
    c = p.mean(axis=0)
    r = p - c
    scale = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    A = np.concatenate([np.cross(r, n) / scale, n], axis=1)
    info, V = np.linalg.eigh(A.T @ A / len(A))
    return Observability(c, scale, info, V, info >= min_information)


def clouds_check(
    wrist_xyz: npt.ArrayLike,
    reference_xyz: npt.ArrayLike,
    *,
    T_flange_cam: FloatArray,
    T_base_flange: FloatArray,
    max_distance: float = 0.02,
    max_points: int = 30000,
    seed: int = 0,
) -> ExtrinsicCheck:
    """The whole wrist cloud ICP-fitted to the reference (the third-person cloud and the robot model), as
    the error at the wrist camera that the fit implies, in the directions the scene fixes only.

    A scene that is mostly the table plane fixes the camera's height and tilt but not a turn about the
    table's normal or a slide along it: there ICP's figure is no measurement (the true calibrations read
    0.07-0.38 deg of yaw at 1280x720, all of it about the optical axis of a wrist camera looking down). The
    correction is therefore projected onto the directions :func:`observable_motions` finds, and the note says
    what was left to the board check."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    src = np.asarray(wrist_xyz, dtype=np.float64)[:, :3]
    if len(src) > max_points:
        src = src[rng.choice(len(src), max_points, replace=False)]
    tgt = np.asarray(reference_xyz, dtype=np.float64)[:, :3]
    tree = cKDTree(tgt)
    d, _ = tree.query(src, distance_upper_bound=max_distance)
    n = int(np.isfinite(d).sum())
    if n < 100:
        return ExtrinsicCheck("clouds", n, float("nan"), float("nan"))
    C, normals = icp_with_normals(src, tgt, max_distance=max_distance, iterations=40)
    note = ""
    if normals is not None:
        moved = src @ C[:3, :3].T + C[:3, 3]
        d, j = tree.query(moved, distance_upper_bound=max_distance)
        ok = np.isfinite(d)
        seen = observable_motions(moved[ok], normals[j[ok]])
        C = seen.project(C, about=(T_base_flange @ T_flange_cam)[:3, 3])
        if not seen.observable.all():
            note = (
                "the scene does not fix "
                + ", ".join(seen.unobserved())
                + " (base frame): left out here, the board check covers it"
            )
    t, r = _error_at_camera(C, CameraRole.WRIST, T_flange_cam, T_base_flange)
    return ExtrinsicCheck("clouds", n, t, r, note=note)


@dataclasses.dataclass(frozen=True)
class Verdict:
    """PASS or FAIL for one camera, and why."""

    role: CameraRole
    passed: bool
    reasons: tuple[str, ...]

    def line(self) -> str:
        head = f"{self.role.value}: {'PASS' if self.passed else 'FAIL'}"
        return head + "".join(f"\n    {r}" for r in self.reasons)


@dataclasses.dataclass(frozen=True)
class VerifyReport:
    """Attributes:
    gripper: per camera role, its cloud's agreement with the gripper model.
    cross: the wrist cloud's agreement with the third-person cloud (None unless both cameras are there).
    robot: per camera role, its cloud fitted to the robot model.
    board: the board seen by both cameras (None when one of them did not see it, or with one camera).
    clouds: the wrist cloud fitted to the third-person cloud and the robot model (None with one camera).
    thresholds: the limits of the verdicts.
    board_note: why there is no board figure, when there is none.
    """

    gripper: dict[CameraRole, GripperAgreement]
    cross: CloudAgreement | None
    robot: dict[CameraRole, ExtrinsicCheck] = dataclasses.field(default_factory=dict)
    board: ExtrinsicCheck | None = None
    clouds: ExtrinsicCheck | None = None
    thresholds: VerifyThresholds = dataclasses.field(default_factory=VerifyThresholds)
    board_note: str = ""

    def verdicts(self) -> dict[CameraRole, Verdict]:
        """Per camera: PASS when every check that can tell its error is within the thresholds.

        The third-person camera is judged by its fit to the robot model (the arm is the one absolute reference
        both setups share). The wrist camera sees too little of the robot (the fingertips) for that, so it is
        judged against the third-person camera once that one passed: the board seen by both (which also
        catches errors along the table plane) and the ICP fit of the whole clouds.
        """
        t = self.thresholds
        lim = t.describe()
        out: dict[CameraRole, Verdict] = {}
        tp_ok = False
        if CameraRole.THIRD_PERSON in self.gripper:
            check = self.robot.get(CameraRole.THIRD_PERSON)
            if check is None or check.n < t.min_robot_points:
                n = 0 if check is None else check.n
                reasons = (
                    (
                        f"not verified: {n} of its cloud points lie on the robot (< {t.min_robot_points}); "
                        "put the arm where the camera sees it"
                    ),
                )
            else:
                tp_ok = check.within(t)
                reasons = (f"{check.describe()} ({lim})",)
            out[CameraRole.THIRD_PERSON] = Verdict(CameraRole.THIRD_PERSON, tp_ok, reasons)
        if CameraRole.WRIST in self.gripper:
            reasons_w: list[str] = []
            ok = True
            if CameraRole.THIRD_PERSON not in self.gripper:
                ok = False
                reasons_w.append(
                    "not verified: it is checked against the third-person camera, which is not there"
                )
            elif not tp_ok:
                ok = False
                reasons_w.append(
                    "not verified: it is checked against the third-person camera, which did not pass"
                )
            for check in (self.board, self.clouds):
                if check is not None and np.isfinite(check.translation_mm):
                    ok = ok and check.within(t)
                    reasons_w.append(f"{check.describe()} ({lim})")
            if self.board is None:
                ok = False
                reasons_w.append(
                    "not verified along the table plane: "
                    + (self.board_note or "the board was not seen by both cameras")
                    + "; lay the board flat where both cameras see it"
                )
            out[CameraRole.WRIST] = Verdict(CameraRole.WRIST, ok, tuple(reasons_w))
        return out

    @property
    def passed(self) -> bool:
        return all(v.passed for v in self.verdicts().values())

    def lines(self) -> list[str]:
        out = []
        for role, g in self.gripper.items():
            out.append(
                f"{role.value:>12s} cloud vs gripper model: {g.n_points:6d} points, median {g.median_mm:6.2f} mm, "
                f"p90 {g.p90_mm:6.2f} mm"
            )
        if self.cross is not None:
            c = self.cross
            out.append(
                f"wrist vs third_person clouds: {c.n_overlap:6d} points overlap, median {c.median_mm:6.2f} mm; "
                f"ICP correction {c.icp_translation_mm:.2f} mm / {c.icp_rotation_deg:.3f} deg"
            )
        return out


def detect_board_in(
    observation: Observation, board
) -> tuple[dict[CameraRole, FloatArray], int, str]:  # board: calibration.board.BoardConfig
    """The board's pose in the base frame through each camera that sees it, the fewest corners, and a note."""
    from calibration.detect import BoardDetector

    detector = BoardDetector(board)
    poses: dict[CameraRole, FloatArray] = {}
    notes, counts = [], []
    for role, frame in observation.frames.items():
        det = detector.detect(frame.rgb, frame.K)
        if det.ok and det.T_cam_board is not None:
            poses[role] = observation.T_base_cam[role] @ det.T_cam_board
            counts.append(det.n_corners)
        else:
            notes.append(f"the {role.value} camera does not see the board ({det.reason})")
    return poses, min(counts) if counts else 0, "; ".join(notes)


def verify_observation(
    observation: Observation,
    model: RobotModel,
    *,
    stride: int = 1,
    radius: float = 0.03,
    board=None,  # calibration.board.BoardConfig: also compare the board's pose through both cameras
    thresholds: VerifyThresholds | None = None,
) -> tuple[VerifyReport, dict[CameraRole, F32]]:
    """Every figure for one observation (the extrinsics it carries are the ones checked)."""
    from scipy.spatial import cKDTree

    thresholds = thresholds or VerifyThresholds()
    clouds = observation_clouds(observation, stride=stride)
    grip, robot_pts = model.split(observation.robot.joint_positions)
    robot_normals = model.surface(observation.robot.joint_positions)[1]
    gripper = {r: gripper_agreement(c, grip, robot_pts, radius=radius) for r, c in clouds.items()}
    tree = cKDTree(robot_pts)
    T_bf = observation.robot.T_base_flange
    T_parent = {
        r: observation.T_base_cam[r]
        if r is CameraRole.THIRD_PERSON
        else invert_pose(T_bf) @ observation.T_base_cam[r]
        for r in clouds
    }
    robot = {
        r: robot_check(
            c,
            robot_pts,
            role=r,
            T_parent_cam=T_parent[r],
            T_base_flange=T_bf,
            radius=radius,
            tree=tree,
            robot_normals=robot_normals,
        )
        for r, c in clouds.items()
    }
    cross = clouds_fit = None
    board_fig, board_note = None, ""
    if CameraRole.WRIST in clouds and CameraRole.THIRD_PERSON in clouds:
        # the robot's own points are not the static scene the two views share: leave them out
        static = {
            r: c[~np.isfinite(tree.query(c[:, :3], distance_upper_bound=0.02)[0])] for r, c in clouds.items()
        }
        cross = cloud_agreement(static[CameraRole.WRIST], static[CameraRole.THIRD_PERSON])
        clouds_fit = clouds_check(
            clouds[CameraRole.WRIST],
            np.concatenate([clouds[CameraRole.THIRD_PERSON][:, :3], robot_pts]),
            T_flange_cam=T_parent[CameraRole.WRIST],
            T_base_flange=T_bf,
        )
        if board is not None:
            poses, corners, board_note = detect_board_in(observation, board)
            if len(poses) == 2 and corners >= thresholds.min_board_corners:
                w, h = board.size
                board_fig = board_check(
                    poses[CameraRole.THIRD_PERSON], poses[CameraRole.WRIST], [w / 2, h / 2, 0.0], corners
                )
            elif len(poses) == 2:
                board_note = f"only {corners} board corners in one camera (< {thresholds.min_board_corners})"
        else:
            board_note = "no board was given to look for"
    report = VerifyReport(gripper, cross, robot, board_fig, clouds_fit, thresholds, board_note)
    return report, clouds


def show(
    clouds: Mapping[CameraRole, F32], robot_points: FloatArray, *, host: str = "127.0.0.1", port: int = 8080
):  # -> viser.ViserServer
    """Serve the fused cloud over the robot model (grey) in viser; returns the server (keep it alive)."""
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.scene.add_point_cloud(
        "/robot_model", robot_points.astype(np.float32), np.array([0.6, 0.6, 0.65]), point_size=0.002
    )
    for role, cloud in clouds.items():
        server.scene.add_point_cloud(f"/cloud/{role.value}", cloud[:, :3], cloud[:, 3:6], point_size=0.003)
    return server
