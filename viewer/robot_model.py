"""The Panda + Robotiq 2F-85 drawn from the twin's own MJCF, posed from joint positions.

The meshes are the visual geoms (group 2) of the same MuJoCo model the twin simulates
(:func:`robot.sim.scene.build_spec`), so the real robot and the twin look the same in the viewer. Geoms are
merged per (body, colour) and thinned by vertex clustering, so the browser gets a few dozen small meshes once;
each frame only the body poses change.

The 2F-85's four-bar linkage is closed by equality constraints that plain forward kinematics ignores, so the
finger joints for a gripper position come from a table made once by letting the twin's own physics close the
gripper (:meth:`RobotModel.finger_table`).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np
import numpy.typing as npt

from robot.geometry import FloatArray

#: MuJoCo Menagerie puts visual geoms in group 2 and collision geoms in group 3.
VISUAL_GROUP = 2
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
ROBOT_ROOT_BODY = "link0"


@dataclasses.dataclass(frozen=True)
class BodyMesh:
    """One merged mesh in its body's frame.

    Attributes:
        body: the MuJoCo body name (a node name in the viewer).
        vertices: (V, 3) float32 metres in the body frame.
        faces: (F, 3) int32.
        rgb: colour, 0-255.
    """

    body: str
    vertices: npt.NDArray[np.float32]
    faces: npt.NDArray[np.int32]
    rgb: tuple[int, int, int]


class RobotModel:
    """Forward kinematics and visual meshes of the twin's Panda + 2F-85.

    Args:
        cluster_size: vertex-clustering cell (m) used to thin the meshes; 0 keeps every vertex.
    """

    def __init__(self, *, cluster_size: float = 0.004) -> None:
        from robot.sim.scene import SceneConfig, build_spec

        self.model = build_spec(SceneConfig()).compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_qadr = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        root = m.body(ROBOT_ROOT_BODY).id
        self.body_ids = [b for b in range(m.nbody) if _descends_from(m, b, root)]
        self._finger_joints = [
            j for j in range(m.njnt) if m.jnt_bodyid[j] in self.body_ids and m.joint(j).name not in ARM_JOINTS
        ]
        self._finger_qadr = np.array([m.jnt_qposadr[j] for j in self._finger_joints])
        self.cluster_size = cluster_size
        self._flange_site = m.site("flange").id

    @functools.cached_property
    def meshes(self) -> list[BodyMesh]:
        """The visual meshes, merged per (body, colour), in body frames."""
        m = self.model
        groups: dict[tuple[int, tuple[int, int, int]], list[tuple[np.ndarray, np.ndarray]]] = {}
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            if (
                b not in self.body_ids
                or m.geom_group[g] != VISUAL_GROUP
                or m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH
            ):
                continue
            mesh = int(m.geom_dataid[g])
            v0, nv = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
            f0, nf = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
            verts = m.mesh_vert[v0 : v0 + nv].astype(np.float64)
            faces = m.mesh_face[f0 : f0 + nf].astype(np.int64)
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, m.geom_quat[g])
            verts = verts @ R.reshape(3, 3).T + m.geom_pos[g]
            rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
            rgb = tuple(int(round(255 * c)) for c in rgba[:3])
            groups.setdefault((b, rgb), []).append((verts, faces))
        out = []
        for (b, rgb), parts in groups.items():
            verts, faces = _concat(parts)
            if self.cluster_size > 0:
                verts, faces = cluster_vertices(verts, faces, self.cluster_size)
            if len(faces):
                out.append(BodyMesh(m.body(b).name, verts.astype(np.float32), faces.astype(np.int32), rgb))  # type: ignore[arg-type]
        return out

    @functools.cached_property
    def finger_table(self) -> tuple[FloatArray, FloatArray]:
        """(gripper positions (K,), finger joint positions (K, J)): the closed linkage at K gripper openings.

        Made by stepping the twin's physics with the gripper actuator at each command until it settles.
        """
        from robot.sim.world import SimWorld

        world = SimWorld(self.model)
        levels = np.linspace(0.0, 1.0, 11)
        table = []
        for g in levels:
            world.reset()
            world.set_arm_targets(world.q_arm, float(g))
            world.advance(0.8)
            table.append(world.data.qpos[self._finger_qadr].copy())
        world.close()
        table = np.asarray(table)
        # Index the table by the gripper position the robot *reports* (driver angle / closed angle), which is
        # what a RobotState carries, not by the command.
        from robot.sim.scene import GRIPPER_DRIVER_CLOSED, GRIPPER_DRIVER_JOINT

        col = [self.model.joint(j).name for j in self._finger_joints].index(GRIPPER_DRIVER_JOINT)
        measured = np.clip(table[:, col] / GRIPPER_DRIVER_CLOSED, 0.0, 1.0)
        measured[0], measured[-1] = 0.0, 1.0
        return np.maximum.accumulate(measured), table

    def body_poses(self, q_arm: npt.ArrayLike, gripper_position: float) -> dict[str, FloatArray]:
        """Each robot body's pose (4x4, base frame) for arm joints ``q_arm`` (7, rad), gripper in [0, 1]."""
        q = np.asarray(q_arm, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_arm must be 7 finite joint positions (rad), got {q}")
        levels, table = self.finger_table
        g = float(np.clip(gripper_position, 0.0, 1.0))
        fingers = np.array([np.interp(g, levels, table[:, j]) for j in range(table.shape[1])])
        d = self.data
        d.qpos[:] = self.model.qpos0
        d.qpos[self._arm_qadr] = q
        d.qpos[self._finger_qadr] = fingers
        mujoco.mj_kinematics(self.model, d)
        out = {}
        for b in self.body_ids:
            T = np.eye(4)
            T[:3, :3] = d.xmat[b].reshape(3, 3)
            T[:3, 3] = d.xpos[b]
            out[self.model.body(b).name] = T
        return out

    def T_base_flange(self) -> FloatArray:
        """The flange pose of the configuration last given to :meth:`body_poses`."""
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self._flange_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self._flange_site]
        return T


def cluster_vertices(
    vertices: FloatArray, faces: npt.NDArray[np.int64], cell: float
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Thin a triangle mesh by merging the vertices in each ``cell``-sized voxel (m) into their mean.

    Faces that collapse (two corners in one cell) and duplicate faces are dropped. Good enough for display at
    the scale of the arm; not for collision.
    """
    keys = np.floor(vertices / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1 if len(inverse) else 0
    sums = np.zeros((n, 3))
    np.add.at(sums, inverse, vertices)
    counts = np.bincount(inverse, minlength=n)[:, None]
    new_verts = sums / np.maximum(counts, 1)
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    if len(f):
        f = np.unique(f, axis=0)
    return new_verts, f


def _concat(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, offset = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _descends_from(model: mujoco.MjModel, body: int, root: int) -> bool:
    while True:
        if body == root:
            return True
        if body == 0:
            return False
        body = int(model.body_parentid[body])
