"""A stream that says it is a terminal, for the progress line's tests (robot/progress.py draws only on one)."""

from __future__ import annotations

import io


class FakeTerminal(io.StringIO):
    """What was drawn is ``text`` (``getvalue()``); ``isatty()`` is True."""

    def isatty(self) -> bool:
        return True

    @property
    def text(self) -> str:
        return self.getvalue()

    @text.setter
    def text(self, value: str) -> None:  # ``term.text = ""`` forgets what was drawn so far
        self.seek(0)
        self.truncate()
        self.write(value)
