"""The TorchScript archives of joint updates: checked once at connect, and made once per tick without scripting.

``RobotInterface.update_current_policy`` (fairo robot_interface.py) sends each update as
``torch.jit.script(ParamDictContainer(param_dict))`` saved with ``torch.jit.save`` and streamed in chunks to the
server's ``UpdateController``, whose libtorch loads it and calls it for the parameters (``param_dict_load``). The
scripting is 8-20 ms of Python per call on a workstation CPU (holding the GIL), the save 0.1-0.3 ms.
:class:`UpdateScripter` scripts the container once and then only replaces its ``param_dict`` before each save:
the archive is the same, byte for byte, as a freshly scripted container's (tests/test_franka.py checks it).
This module has no ``from __future__ import annotations``: TorchScript reads the annotations as objects.
"""

import io
import threading
import zipfile

import torch

#: The newest TorchScript file format the NUC's libtorch reads. Polymetis at the fairo commit DROID pins builds
#: against pytorch 1.13.1 (polymetis/environment.yml), whose reader supports at least format 9
#: (caffe2/serialize/versions.h kMaxSupportedFileFormatVersion, 9 since torch 1.11).
SERVER_MAX_FILE_FORMAT = 9


class ParamDictContainer(torch.nn.Module):
    """fairo robot_interface.py's container: TorchScript scripts modules, not dictionaries."""

    param_dict: dict[str, torch.Tensor]

    def __init__(self, param_dict: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.param_dict = param_dict

    def forward(self) -> dict[str, torch.Tensor]:
        return self.param_dict


def update_file_format() -> int:
    """Script and save a joint update as the Polymetis client does; the archive's file format version."""
    scripted = torch.jit.script(ParamDictContainer({"joint_pos_desired": torch.zeros(7)}))
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer)
    with zipfile.ZipFile(io.BytesIO(buffer.getvalue())) as archive:
        name = next(n for n in archive.namelist() if n.endswith("/version") and n.count("/") == 1)
        return int(archive.read(name).decode().strip())


class UpdateScripter:
    """A ``ParamDictContainer`` scripted once, whose parameters are replaced per update (thread-safe).

    Use :meth:`send` with the client's own ``_get_msg_generator`` (which ``torch.jit.save``s the module at once) and
    ``grpc_connection.UpdateController``: that is ``update_current_policy`` without its per-call scripting.
    """

    def __init__(self) -> None:
        self._module = torch.jit.script(ParamDictContainer({"joint_pos_desired": torch.zeros(7)}))
        self._lock = threading.Lock()

    def send(self, param_dict: dict[str, torch.Tensor], get_msg_generator, update_controller):  # noqa: ANN001, ANN201
        """``update_controller(get_msg_generator(module)())`` with ``module.param_dict = param_dict``: the
        archive is saved under the lock, so a concurrent update cannot change it before it is serialised."""
        with self._lock:
            self._module.param_dict = param_dict
            msg_generator = get_msg_generator(self._module)
        return update_controller(msg_generator())
