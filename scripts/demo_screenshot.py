"""Take the README's screenshot: run ``fp3 demo`` with the viewer and photograph the page mid-episode.

Run: python scripts/demo_screenshot.py [--out docs/demo.png] [--after 8] [--episodes 1]

Starts ``fp3 demo`` on a free loopback port, opens the printed URL in Debian's headless Chromium
(viewer/browser.py), waits ``--after`` seconds into the episode, and writes the PNG.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "docs" / "demo.png"))
    parser.add_argument("--after", type=float, default=8.0, help="seconds after the browser connects")
    parser.add_argument("--episodes", type=int, default=1)
    args = parser.parse_args()

    from viewer.browser import HeadlessBrowser

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fp3.cli",
            "demo",
            "--episodes",
            str(args.episodes),
            "--port",
            str(port),
            "--wait-for-browser",
            "60",
            "--linger",
            "0",
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")),
    )
    assert demo.stdout is not None
    url = None
    for line in demo.stdout:
        print(line, end="")
        m = re.search(r"open (http://127\.0\.0\.1:\d+)", line)
        if m:
            url = m.group(1)
            break
    if url is None:
        print("the demo printed no viewer URL", file=sys.stderr)
        return 1
    try:
        with HeadlessBrowser(url, width=1280, height=800) as browser:
            time.sleep(args.after)
            Path(args.out).write_bytes(browser.screenshot())
            print(f"written: {args.out}")
            for line in demo.stdout:
                print(line, end="")
    finally:
        demo.wait(timeout=300)
    return demo.returncode


if __name__ == "__main__":
    raise SystemExit(main())
