"""Camera calibration: ChArUco boards, eye-to-hand and eye-in-hand solves, the calibration store.

Modules (import the one you need; nothing heavy loads with the package):

- ``board``: the board definition (DROID's by default) and its printable PDF at exact scale.
- ``detect``: ChArUco detection, sub-pixel corners, the board pose by PnP, rejection of bad views.
- ``solve``: the hand-eye solves (OpenCV's closed forms, outlier rejection, joint refinement, 70/30 validation).
- ``procedure``: the arm moves itself through diverse poses and collects (flange pose, board pose) pairs.
- ``store``: one calibration file per site; ``robot.CameraMount`` objects for ``RobotEnv``.
- ``verify``: the clouds against the gripper model and each other; the viser view.
- ``twin_board``: the board rendered in the MuJoCo twin (on the gripper or on the table).
- ``errors``: the exceptions.

See docs/calibration.md.
"""
