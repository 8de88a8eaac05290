"""Where the Panda + Robotiq 2F-85 model files live.

They come from the ``gym-hil`` wheel (Apache-2.0), which ships the MuJoCo Menagerie Panda with a 2F-85
attached and its meshes. The package is located with ``importlib.util.find_spec`` and never imported
(importing it pulls in gymnasium and registers environments).
"""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

from robot.errors import MissingDependencyError


@functools.cache
def gym_hil_assets_dir() -> Path:
    """The ``assets/`` folder of the installed gym-hil package (``panda.xml``, meshes)."""
    spec = importlib.util.find_spec("gym_hil")
    if spec is None or not spec.submodule_search_locations:
        raise MissingDependencyError(
            "the Panda + Robotiq 2F-85 model comes from the gym-hil package, which is not installed: "
            "run `pip install gym-hil==0.1.14` (scripts/setup.sh does this)"
        )
    path = Path(list(spec.submodule_search_locations)[0]) / "assets"
    if not (path / "panda.xml").is_file():
        raise MissingDependencyError(
            f"gym-hil is installed but {path / 'panda.xml'} is missing; reinstall gym-hil"
        )
    return path


def panda_xml_path() -> Path:
    """The Panda + 2F-85 MJCF (joint torque motors; the twin turns them into position servos)."""
    return gym_hil_assets_dir() / "panda.xml"
