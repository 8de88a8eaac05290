"""Test doubles of the hardware SDKs (``polymetis``, ``pyzed.sl``). Test code only: the package never imports them.

Tests install them into ``sys.modules`` with the fixtures in :mod:`fakes.fixtures`; they open no socket at all
(the "servers" are in-process objects keyed by host and port), so nothing can leave 127.0.0.1.
"""
