"""Lighter visual meshes for the twin's renders.

The Menagerie Panda and 2F-85 visual meshes hold about 200k triangles; on a software GL (llvmpipe, as on
every machine without a GPU) drawing them is most of a render's cost. Vertex clustering on a grid of
``cell`` metres keeps the silhouette and colours (each sub-mesh keeps its material) with a fraction of the
triangles. Collision meshes are never touched, so the physics is unchanged.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import numpy.typing as npt

from robot.assets import panda_xml_path

#: geom group of the Menagerie models' visual geoms
VISUAL_GROUP = 2


def cluster_decimate(
    vertices: npt.NDArray[np.float64], faces: npt.NDArray[np.int32], cell: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]:
    """Merge the vertices that fall in the same ``cell``-sized grid cell; drop faces that collapse."""
    keys = np.floor(vertices / cell).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, vertices)
    merged /= counts[:, None]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(len(merged), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return merged[used], remap[f].astype(np.int32)


@functools.cache
def decimated_visual_meshes(cell: float) -> dict[int, tuple[str, tuple[np.ndarray, np.ndarray]]]:
    """Per visual mesh index: its name and (vertices in the asset's frame, faces) after clustering.

    Cached per process; indices are those of gym-hil's panda.xml, which the twin's spec starts from.
    """
    model = mujoco.MjSpec.from_file(str(panda_xml_path())).compile()
    visual_meshes = {
        int(model.geom_dataid[g])
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and model.geom_group[g] == VISUAL_GROUP
    }
    out = {}
    for mesh_id in sorted(visual_meshes):
        v0, nv = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        f0, nf = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        vertices = model.mesh_vert[v0 : v0 + nv].astype(np.float64)
        faces = model.mesh_face[f0 : f0 + nf].astype(np.int64)
        # The compiler moved the vertices to the mesh's inertial frame; move them back to the asset's frame
        # so the geoms that use the mesh keep their placement.
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, model.mesh_quat[mesh_id])
        vertices = vertices @ R.reshape(3, 3).T + model.mesh_pos[mesh_id]
        if nf > 200:
            small_vertices, small_faces = cluster_decimate(vertices, faces, cell)
            if len(small_vertices) >= 8 and len(small_faces) >= 8:
                vertices, faces = small_vertices, small_faces
        out[mesh_id] = (model.mesh(mesh_id).name, (vertices, faces))
    return out


@functools.cache
def original_body_inertias() -> dict[str, tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """Per body of panda.xml: (mass, ipos, iquat, diagonal inertia) as compiled from the full meshes."""
    model = mujoco.MjSpec.from_file(str(panda_xml_path())).compile()
    return {
        model.body(b).name: (
            float(model.body_mass[b]),
            model.body_ipos[b].copy(),
            model.body_iquat[b].copy(),
            model.body_inertia[b].copy(),
        )
        for b in range(1, model.nbody)
    }


def use_decimated_visual_meshes(spec: mujoco.MjSpec, cell: float) -> None:
    """Replace the spec's visual meshes by their clustered versions (in place).

    Bodies whose inertia MuJoCo infers from their geoms (the gripper's mount) get the inertia computed from
    the full meshes, so the dynamics do not depend on the render meshes.
    """
    for name, (mass, ipos, iquat, inertia) in original_body_inertias().items():
        body = spec.body(name)
        if body.explicitinertial:
            continue
        body.explicitinertial = True
        body.mass = mass
        body.ipos = ipos.tolist()
        body.iquat = iquat.tolist()
        body.inertia = inertia.tolist()
    for index, (name, (vertices, faces)) in decimated_visual_meshes(cell).items():
        mesh = spec.meshes[index]
        mesh.name = name  # unnamed meshes take their file's name, which is about to go
        mesh.file = ""
        mesh.scale = [1.0, 1.0, 1.0]
        mesh.uservert = vertices.reshape(-1).tolist()
        mesh.userface = faces.reshape(-1).tolist()
        # Clustering can leave thin parts with no volume; visual geoms carry no inertia anyway.
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
