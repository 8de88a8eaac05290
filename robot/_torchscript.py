"""What the Polymetis client does to every joint update, checked once at connect.

``RobotInterface.update_current_policy`` (fairo robot_interface.py) sends each update as
``torch.jit.script(ParamDictContainer(param_dict))`` saved with ``torch.jit.save``; the NUC's libtorch loads it.
This module (without ``from __future__ import annotations``: TorchScript reads the annotations as objects) makes
the same kind of archive and reads the file format version it was written with.
"""

import io
import zipfile

import torch

#: The newest TorchScript file format the NUC's libtorch reads. Polymetis at the fairo commit DROID pins builds
#: against pytorch 1.13.1 (polymetis/environment.yml), whose reader supports at least format 9
#: (caffe2/serialize/versions.h kMaxSupportedFileFormatVersion, 9 since torch 1.11).
SERVER_MAX_FILE_FORMAT = 9


class _ParamDict(torch.nn.Module):
    param_dict: dict[str, torch.Tensor]

    def __init__(self, param_dict: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.param_dict = param_dict

    def forward(self) -> dict[str, torch.Tensor]:
        return self.param_dict


def update_file_format() -> int:
    """Script and save a joint update as the Polymetis client does; the archive's file format version."""
    scripted = torch.jit.script(_ParamDict({"joint_pos_desired": torch.zeros(7)}))
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer)
    with zipfile.ZipFile(io.BytesIO(buffer.getvalue())) as archive:
        name = next(n for n in archive.namelist() if n.endswith("/version") and n.count("/") == 1)
        return int(archive.read(name).decode().strip())
