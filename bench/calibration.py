"""Calibration accuracy on the twin against the number of views, at 1280x720 and 320x180.

    python bench/calibration.py [--views 24] [--subsets 5]

For each camera (third-person: eye-to-hand, board on the gripper; wrist: eye-in-hand, board on the table) the
procedure collects ``--views`` views once; the solver then runs on random subsets of n views and the error of
the result against the twin's true camera pose is taken (median over subsets). The baseline is DROID's solve
(Daniilidis, no refinement) on the same subsets. At 320x180 the DROID board (20 mm squares) is too small to
detect; coarser boards (7 x 5 squares of 40 mm; 5 x 4 of 60 mm with 4x4-bit markers) are tried there too.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from calibration.board import BoardConfig
from calibration.errors import CalibrationError
from calibration.procedure import SETUP_OF_ROLE, PoseSetConfig, collect, move_to, pose_set
from calibration.solve import SolveConfig, solve_hand_eye
from calibration.twin_board import GripperBoard, TableBoard, TwinBoardConfig
from robot import CameraRole
from robot.geometry import make_pose, pose_error
from robot.sim import Twin, TwinConfig

R_DOWN = np.diag([1.0, -1.0, -1.0])
START = {CameraRole.THIRD_PERSON: (0.60, 0.28, 0.50), CameraRole.WRIST: (0.50, 0.0, 0.42)}
COARSE = BoardConfig(squares_x=7, squares_y=5, square_length=0.04, marker_length=0.03)
#: the largest squares that still fit on a gripper-held board: 5 x 4 of 60 mm (300 x 240 mm), 4x4-bit markers
LARGE = BoardConfig(
    squares_x=5, squares_y=4, square_length=0.06, marker_length=0.045, dictionary="DICT_4X4_50"
)


def run_camera(role: CameraRole, width: int, height: int, board: BoardConfig, n_views: int, seed: int = 0):
    """Collect once; returns (pairs, K, seconds of collection, truth)."""
    tb = TwinBoardConfig(board=board)
    placement = GripperBoard(config=tb) if role is CameraRole.THIRD_PERSON else TableBoard(config=tb)
    with Twin(TwinConfig(width=width, height=height), edit_spec=placement.edit) as twin:
        with twin.env(roles=(role,)) as env:
            start = make_pose(R_DOWN, START[role])
            move_to(env, start)
            targets = pose_set(
                start, setup=SETUP_OF_ROLE[role], config=PoseSetConfig(n_views=n_views, seed=seed)
            )
            collected = collect(env, role, targets, board=board)
        truth = twin.true_T_base_cam(role) if role is CameraRole.THIRD_PERSON else twin.true_T_flange_cam()
    return collected.pairs(), collected.K, collected.seconds, truth


def errors(pairs, K, truth, role, n: int, subsets: int, config: SolveConfig):
    """Median (mm, deg) error over random n-view subsets, and the share of subsets solved and accepted."""
    rng = np.random.default_rng(0)
    out, accepted = [], 0
    for _ in range(subsets):
        idx = rng.choice(len(pairs), n, replace=False)
        try:
            r = solve_hand_eye([pairs[i] for i in idx], setup=SETUP_OF_ROLE[role], K=K, config=config)
        except CalibrationError:
            continue
        dp, dr = pose_error(r.X, truth)
        out.append((dp * 1000, np.rad2deg(dr)))
        accepted += r.accepted
    if not out:
        return float("nan"), float("nan"), 0.0
    a = np.array(out)
    return float(np.median(a[:, 0])), float(np.median(a[:, 1])), accepted / subsets


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--subsets", type=int, default=5)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    ours = SolveConfig()
    droid = SolveConfig(method="daniilidis", refine=False)
    headline = {}
    print(
        f"{'camera':<13s} {'res':>9s} {'board':>6s} {'views':>5s} {'ours mm':>8s} {'ours deg':>8s} "
        f"{'DROID mm':>8s} {'DROID deg':>9s} {'mm ratio':>8s} {'accepted':>8s}"
    )
    for width, height in ((1280, 720), (320, 180)):
        for role in (CameraRole.THIRD_PERSON, CameraRole.WRIST):
            boards = [("DROID", BoardConfig())] + (
                [("7x5/40", COARSE), ("5x4/60", LARGE)] if width == 320 else []
            )
            for name, board in boards:
                t0 = time.perf_counter()
                pairs, K, secs, truth = run_camera(role, width, height, board, args.views)
                ns = sorted(
                    {n for n in (10, 12, 16, 20) if n < len(pairs)}
                    | ({len(pairs)} if len(pairs) >= 10 else set())
                )
                if not ns:
                    print(
                        f"{role.value:<13s} {width}x{height:<4d} {name:>6s} {len(pairs):5d}  "
                        f"usable of {args.views} views: too few to solve (the board is too small in the image)"
                    )
                    continue
                for n in ns:
                    subsets = 1 if n == len(pairs) else args.subsets
                    t_mm, r_deg, acc = errors(pairs, K, truth, role, n, subsets, ours)
                    b_mm, b_deg, _ = errors(pairs, K, truth, role, n, subsets, droid)
                    print(
                        f"{role.value:<13s} {width}x{height:<4d} {name:>6s} {n:5d} {t_mm:8.3f} {r_deg:8.4f} "
                        f"{b_mm:8.3f} {b_deg:9.4f} {t_mm / b_mm:8.2f} {acc:8.0%}"
                    )
                    if width == 1280 and n == ns[-1]:
                        headline[role] = (t_mm, r_deg, n)
                print(
                    f"{'':13s} collection {secs:.1f} s for {args.views} views, total {time.perf_counter() - t0:.1f} s"
                )
    tp, wr = headline.get(CameraRole.THIRD_PERSON), headline.get(CameraRole.WRIST)
    if tp and wr:
        print(
            f"headline: twin 1280x720, {tp[2]} views: third_person {tp[0]:.2f} mm / {tp[1]:.3f} deg, "
            f"wrist {wr[0]:.2f} mm / {wr[1]:.3f} deg from the true pose (bar: 5 mm / 0.5 deg)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
