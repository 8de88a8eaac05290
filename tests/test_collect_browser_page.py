"""``fp3 collect --robot sim --teleop browser`` with a real page: headless Chromium shows the gizmo on the
flange, and the page's Success button ends and labels the demo that the CLI records."""

from __future__ import annotations

import io
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from browser_geometry import project_to_page

PLAN = """
task = "browser_page"
instruction = "touch the gizmo"
demos_per_scene = 1
max_seconds = 60.0

[[scenes]]
scene_id = "page"
object_id = "red_ball"
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.mark.browser
@pytest.mark.slow
def test_page_shows_the_gizmo_and_its_success_button_labels_the_demo(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    from PIL import Image

    from fp3.cli import main as cli
    from fp3.data.raw import RawEpisode
    from robot.episode import find_episodes
    from viewer import server as viewer_server
    from viewer.browser import HeadlessBrowser, find_chromium

    if find_chromium() is None:
        pytest.skip("chromium is not installed (scripts/test.sh installs it)")
    viewers: list = []
    start = viewer_server.LiveViewer.start

    def capture(self):  # the CLI's viewer, for this test's eyes
        viewers.append(self)
        return start(self)

    monkeypatch.setattr(viewer_server.LiveViewer, "start", capture)
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    root = tmp_path / "data"
    found: dict = {}
    errors: list[BaseException] = []

    def operator() -> None:
        try:
            _until(lambda: viewers and viewers[0].server is not None, 60, "the viewer")
            viewer = viewers[0]
            teleop = viewer._teleop
            _until(lambda: viewer.teleop_syncs >= 1, 60, "the gizmo on the flange")
            with HeadlessBrowser(viewer.url, width=1280, height=800) as browser:
                _until(lambda: viewer.server.get_clients(), 60, "the page to connect")
                (client,) = viewer.server.get_clients().values()
                browser.wait_for("document.querySelectorAll('canvas').length > 0")
                found["buttons"] = browser.wait_for(
                    "(() => { const t = [...document.querySelectorAll('button')].map(b => b.textContent.trim());"
                    " return t.includes('Discard') ? t : null; })()"
                )
                found["labels"] = [
                    x for x in ("Move", "Gripper") if x in str(browser.evaluate("document.body.innerText"))
                ]
                # clouds off for the pictures (the display clouds change every tick); the gizmo on, then off
                for box in viewer._camera_boxes.values():
                    box.value = False
                widgets = viewer.teleop_widgets
                time.sleep(2.0)
                on = np.asarray(Image.open(io.BytesIO(browser.screenshot())).convert("RGB")).astype(int)
                widgets.gizmo.visible = False
                time.sleep(1.5)
                off = np.asarray(Image.open(io.BytesIO(browser.screenshot())).convert("RGB")).astype(int)
                widgets.gizmo.visible = True
                if os.environ.get("FP3_VIEWER_SHOTS"):  # keep the screenshots for a look
                    Image.fromarray(on.astype(np.uint8)).save(
                        Path(os.environ["FP3_VIEWER_SHOTS"], "gizmo_on.png")
                    )
                    Image.fromarray(off.astype(np.uint8)).save(
                        Path(os.environ["FP3_VIEWER_SHOTS"], "gizmo_off.png")
                    )
                found["shots"] = (on, off)
                found["gizmo_xyz"] = np.asarray(widgets.gizmo.position, dtype=float).copy()
                found["flange"] = teleop.gizmo_pose()
                found["camera"] = (
                    np.asarray(client.camera.position, float),
                    np.asarray(client.camera.look_at, float),
                    float(client.camera.fov),
                )
                found["box"] = project_to_page(
                    found["gizmo_xyz"]
                    + 0.35
                    * np.array(
                        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
                    ),
                    client,
                    on.shape[1],
                    on.shape[0],
                )
                found["clouds_applied"] = viewer.clouds_applied
                browser.click_button("Success")
                _until(lambda: teleop.episode_end() is not None, 20, "the Success press to reach the server")
                found["end"] = teleop.episode_end()
        except BaseException as e:  # noqa: BLE001 - reported by the test
            errors.append(e)
            if viewers and viewers[0]._teleop is not None:
                viewers[0]._teleop.discard()  # let the CLI finish

    driver = threading.Thread(target=operator)
    driver.start()
    try:
        rc = cli(
            [
                "collect",
                "--robot",
                "sim",
                "--teleop",
                "browser",
                "--plan",
                str(plan),
                "--root",
                str(root),
                "--yes",
                "--width",
                "96",
                "--height",
                "54",
                "--viewer-port",
                str(free_port()),
                "--max-attempts-per-scene",
                "1",
                "--operator",
                "Page Operator",
            ]
        )
    finally:
        driver.join(timeout=120)
    if errors:
        raise errors[0]
    out = capsys.readouterr().out
    assert rc == 0
    assert "viewer: http://127.0.0.1:" in out and "plan complete" in out
    assert {"Move", "Gripper"} <= set(found["labels"])
    assert {"Gizmo to gripper", "Success", "Failure", "Discard", "EMERGENCY STOP"} <= set(found["buttons"])
    assert "Start" not in found["buttons"] and "Pause" not in found["buttons"]
    assert found["end"] is True and found["clouds_applied"] > 0
    (path,) = find_episodes(root, include_failure=True)
    assert "success" in path.parts
    with RawEpisode(path) as ep:
        assert (
            ep.success is True and ep.attrs["fp3_teleop"] == "browser" and ep.attrs["user"] == "Page Operator"
        )
        assert ep.length > 10
    # the gizmo sat on the flange, and the page drew it there
    np.testing.assert_allclose(found["gizmo_xyz"], found["flange"][:3, 3], atol=1e-6)
    on, off = found["shots"]
    h, w = on.shape[:2]
    uv = found["box"]
    u0, v0 = np.clip(np.floor(uv.min(0)).astype(int), 0, [w, h])
    u1, v1 = np.clip(np.ceil(uv.max(0)).astype(int), 0, [w, h])
    changed = np.abs(on - off).sum(-1) > 60
    changed[:, w - 360 :] = False  # the control panel (its readouts change every tick)
    inside = changed[v0:v1, u0:u1].sum()
    assert inside > 300, f"the gizmo changed only {inside} pixels around the flange"
    assert changed.sum() - inside < 0.1 * inside, "pixels changed away from the gizmo"
