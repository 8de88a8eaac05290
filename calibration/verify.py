"""Checking a calibration: how well the cameras' clouds agree with the robot model and with each other.

Two figures, both in millimetres, measurable on the real robot as well as in the twin:

- **gripper agreement**, per camera: the points of its cloud (base frame, through the calibrated
  extrinsics) that lie within ``radius`` of the gripper model are compared with the model's surface
  (sampled from the twin's MJCF of the Panda + 2F-85 at the measured joint positions); the median distance
  is about the depth noise when the extrinsics are right, and grows with their error.
- **cross-camera agreement**: the median distance from each point of the wrist cloud to the nearest
  point of the third-person cloud, over the points both see, and the rigid correction that a trimmed
  point-to-point ICP (scipy KD-tree) would apply between them (open3d is not needed).

:func:`show` puts the fused cloud over the robot model in a viser scene (127.0.0.1 by default).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from robot.geometry import FloatArray, make_pose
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
    """Surface points of the Panda + 2F-85 (the twin's MJCF) at given joint positions, gripper open.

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

        self._geoms: list[tuple[int, F32, bool]] = []  # geom id, local points, on the gripper
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            if not (under(b, robot_root) or under(b, gripper_root)):
                continue
            if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            pts = _sample_mesh(m, int(m.geom_dataid[g]), spacing, rng)
            self._geoms.append((g, pts, under(b, gripper_root)))

    def points(self, q_arm: npt.ArrayLike, *, gripper_only: bool = False) -> FloatArray:
        """(N, 3) surface points in the base frame at joint positions ``q_arm`` (gripper open)."""
        mj = self._mujoco
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[self.arm_qadr] = np.asarray(q_arm, dtype=np.float64)
        mj.mj_kinematics(self.model, self.data)
        out = []
        for g, local, on_gripper in self._geoms:
            if gripper_only and not on_gripper:
                continue
            R = self.data.geom_xmat[g].reshape(3, 3)
            out.append(local @ R.T + self.data.geom_xpos[g])
        return np.concatenate(out).astype(np.float64)

    def split(self, q_arm: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(gripper points, all robot points) in the base frame."""
        return self.points(q_arm, gripper_only=True), self.points(q_arm)


def _has_body(model, name: str) -> bool:
    try:
        model.body(name)
        return True
    except KeyError:
        return False


def _sample_mesh(model, mesh_id: int, spacing: float, rng: np.random.Generator) -> F32:
    """Points on a mesh's surface (geom frame) at about one per ``spacing**2`` of area, plus its vertices."""
    va, vn = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    fa, fn = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
    verts = model.mesh_vert[va : va + vn].astype(np.float64)
    faces = model.mesh_face[fa : fa + fn]
    tri = verts[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = max(1, int(area.sum() / spacing**2))
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return np.concatenate([verts, pts]).astype(np.float32)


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
    T = np.eye(4)
    moved = src.copy()
    for _ in range(iterations):
        d, idx = tree.query(moved, distance_upper_bound=max_distance)
        sel = np.isfinite(d)
        if sel.sum() < 10:
            break
        keep = d[sel] <= np.percentile(d[sel], 90)  # trimmed: the worst tenth are not correspondences
        a = moved[sel][keep]
        b = tgt[idx[sel][keep]]
        ca, cb = a.mean(0), b.mean(0)
        U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        step = make_pose(R, cb - R @ ca)
        moved = moved @ R.T + step[:3, 3]
        T = step @ T
        if np.linalg.norm(step[:3, 3]) < 1e-6:
            break
    return CloudAgreement(
        int(ok.sum()),
        median,
        1000.0 * float(np.linalg.norm(T[:3, 3])),
        float(np.rad2deg(Rotation.from_matrix(T[:3, :3]).magnitude())),
    )


@dataclasses.dataclass(frozen=True)
class VerifyReport:
    """Attributes:
    gripper: per camera role, its cloud's agreement with the gripper model.
    cross: the wrist cloud's agreement with the third-person cloud (None unless both cameras are there).
    """

    gripper: dict[CameraRole, GripperAgreement]
    cross: CloudAgreement | None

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


def verify_observation(
    observation: Observation, model: RobotModel, *, stride: int = 1, radius: float = 0.03
) -> tuple[VerifyReport, dict[CameraRole, F32]]:
    """Both figures for one observation (the extrinsics it carries are the ones checked)."""
    clouds = observation_clouds(observation, stride=stride)
    grip, robot_pts = model.split(observation.robot.joint_positions)
    gripper = {r: gripper_agreement(c, grip, robot_pts, radius=radius) for r, c in clouds.items()}
    cross = None
    if CameraRole.WRIST in clouds and CameraRole.THIRD_PERSON in clouds:
        # the robot's own points are not the static scene the two views share: leave them out
        from scipy.spatial import cKDTree

        tree = cKDTree(robot_pts)
        static = {
            r: c[~np.isfinite(tree.query(c[:, :3], distance_upper_bound=0.02)[0])] for r, c in clouds.items()
        }
        cross = cloud_agreement(static[CameraRole.WRIST], static[CameraRole.THIRD_PERSON])
    return VerifyReport(gripper, cross), clouds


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
