"""The one check of a user-given torch device: a bad name or a GPU this machine lacks is a one-line error, given
before anything is loaded (torch itself fails late, with a traceback, or with CUDA's assertion)."""

from __future__ import annotations

from fp3.model.config import ConfigError


class DeviceError(ConfigError):
    """A ``--device`` that is not a torch device name, or names a device this machine does not have."""


def check_device(device: str | None, *, option: str = "--device"):
    """``device`` as a ``torch.device`` that exists here (None or ``"auto"``: cuda when there is one, else cpu)."""
    import torch

    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise DeviceError(f"{option} {device}: not a torch device name (cpu, cuda, cuda:N, mps)") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"{option} {device}: no CUDA GPU is visible here (use --device cpu)")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise DeviceError(f"{option} {device}: this machine has {n} CUDA device(s), cuda:0..cuda:{n - 1}")
        return dev
    if dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise DeviceError(f"{option} {device}: MPS is not available here (use --device cpu)")
        return dev
    try:
        torch.empty(0, device=dev)
    except (RuntimeError, AssertionError, AttributeError) as e:
        raise DeviceError(f"{option} {device}: not usable here ({str(e).splitlines()[0]})") from None
    return dev
