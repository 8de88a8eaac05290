"""What `fp3 calibrate verify` reads for calibrations 5 mm or 0.5 deg off, in the twin.

    python bench/calibration_verify.py [--width 640 --height 360] [--directions 3]

One observation as `verify --robot sim` makes it (the board on the table where the third-person camera sees
it, the wrist camera above it); the frames do not depend on the extrinsics checked, so each perturbation (5 mm
or 0.5 deg about a random axis, in the camera frame, on one camera) reuses them. Prints, per case, the verdict
per camera and the three figures (robot-model ICP, board seen by both, whole-cloud ICP: mm / deg); the last
line counts the cases verify got right (the truth passes both cameras; an error fails its camera).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from calibration.board import BoardConfig  # noqa: E402
from calibration.procedure import move_to, start_above_board  # noqa: E402
from calibration.twin_board import TableBoard, TwinBoardConfig  # noqa: E402
from calibration.verify import RobotModel, verify_observation  # noqa: E402
from fp3.commands.calibrate import _board_spot  # noqa: E402
from robot.geometry import make_pose  # noqa: E402
from robot.sim import Twin, TwinConfig  # noqa: E402
from robot.types import CameraRole  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--directions", type=int, default=3)
    args = ap.parse_args()
    W, H = args.width, args.height
    with Twin(TwinConfig(width=W, height=H)) as bare:
        (x, y), board = _board_spot(bare, BoardConfig())[0]
    print(f"board at ({x:.2f}, {y:.2f}): {board.describe()}")
    model = RobotModel()
    placement = TableBoard(config=TwinBoardConfig(board=board), centre=(x, y))
    with Twin(TwinConfig(width=W, height=H), edit_spec=placement.edit) as twin:
        truth = twin.true_mounts()
        with twin.env() as env:
            K = twin.cameras[1].K
            target = start_above_board(
                truth[CameraRole.WRIST].T_parent_cam, board_centre=[x, y, 0], K=K, board=board
            )
            move_to(env, target)
            obs = env.observe()
    rng = np.random.default_rng(0)

    def perturb(role, kind):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        if kind == "5 mm":
            E = make_pose(np.eye(3), 0.005 * v)
        else:
            E = make_pose(Rotation.from_rotvec(np.deg2rad(0.5) * v).as_matrix(), [0, 0, 0])
        T = dict(obs.T_base_cam)
        T[role] = T[role] @ E
        return dataclasses.replace(obs, T_base_cam=T)

    cases = [("truth", None, obs)]
    cases += [
        (f"{r.value} {k} #{i}", r, perturb(r, k))
        for r in CameraRole
        for k in ("5 mm", "0.5 deg")
        for i in range(args.directions)
    ]
    right = 0
    print(f"{'case':24s} {'third_person':>12s} {'wrist':>6s}  robot model     board           clouds")
    for name, role, o in cases:
        rep, _ = verify_observation(o, model, stride=1 if W <= 640 else 2, board=board)
        v = rep.verdicts()
        ok = all(x.passed for x in v.values()) if role is None else not v[role].passed
        right += ok

        def fig(c):
            return "   -" if c is None else f"{c.translation_mm:5.2f}/{c.rotation_deg:.3f}"

        print(
            f"{name:24s} {'PASS' if v[CameraRole.THIRD_PERSON].passed else 'FAIL':>12s} "
            f"{'PASS' if v[CameraRole.WRIST].passed else 'FAIL':>6s}  {fig(rep.robot[CameraRole.THIRD_PERSON]):14s}  "
            f"{fig(rep.board):14s}  {fig(rep.clouds)}"
        )
    print(f"verify right in {right} of {len(cases)} cases ({W}x{H})")


if __name__ == "__main__":
    main()
