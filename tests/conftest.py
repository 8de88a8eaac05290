"""Shared fixtures. Rendering is headless (EGL) in every test."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def twin():
    """One twin for the read-only tests of a session (tests reset it before use)."""
    from robot.sim import Twin

    with Twin() as t:
        yield t
