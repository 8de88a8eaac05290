"""The viser web viewer: live point clouds, the robot, the predicted action chunk, controls.

``viewer.server.LiveViewer`` is the viewer; ``viewer.queue.LatestQueue`` the drop-stale hand-off from the
control loop; ``viewer.robot_model.RobotModel`` the Panda + 2F-85 drawn from the twin's MJCF;
``viewer.browser`` drives headless Chromium for tests; ``viewer.replay.ReplayViewer`` plays recorded episodes
(``fp3 view``). Names are imported lazily, so ``import viewer`` does
not load viser.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "LiveViewer": "viewer.server",
    "ViewerConfig": "viewer.server",
    "ViewerFrame": "viewer.server",
    "ViewerStatus": "viewer.server",
    "ViewerCommand": "viewer.server",
    "ChunkView": "viewer.server",
    "ReplayViewer": "viewer.replay",
    "EpisodeEntry": "viewer.replay",
    "EpisodeStep": "viewer.replay",
    "StepCamera": "viewer.replay",
    "LatestQueue": "viewer.queue",
    "RobotModel": "viewer.robot_model",
    "HeadlessBrowser": "viewer.browser",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'viewer' has no attribute {name!r}")
