"""The TorchScript part of the fake Polymetis client (no ``from __future__ import annotations`` here: TorchScript
reads these annotations as objects)."""

import io

import torch


class ParamDictContainer(torch.nn.Module):
    """fairo robot_interface.py's container that lets TorchScript script a parameter dictionary."""

    param_dict: dict[str, torch.Tensor]

    def __init__(self, param_dict: dict[str, torch.Tensor]) -> None:
        super().__init__()
        self.param_dict = param_dict

    def forward(self) -> dict[str, torch.Tensor]:
        return self.param_dict


def script_and_save(param_dict: dict[str, torch.Tensor]) -> bytes:
    """The bytes ``update_current_policy`` streams: ``torch.jit.script(ParamDictContainer(...))``, ``jit.save``d."""
    scripted = torch.jit.script(ParamDictContainer(param_dict))
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer)
    return buffer.getvalue()


def load_params(blob: bytes) -> dict[str, torch.Tensor]:
    """What the server's libtorch does with them (``param_dict_load``): load the module and call it."""
    return dict(torch.jit.load(io.BytesIO(blob))())
