"""Stand-in for the ``pyzed`` package (the ZED SDK's Python API); the API lives in :mod:`fakes.pyzed.sl`."""
