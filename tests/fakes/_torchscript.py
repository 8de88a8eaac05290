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


def script(param_dict: dict[str, torch.Tensor]) -> torch.jit.ScriptModule:
    """What ``update_current_policy`` does first, every call: ``torch.jit.script(ParamDictContainer(param_dict))``
    (raises as TorchScript does for what it cannot script)."""
    return torch.jit.script(ParamDictContainer(param_dict))


def load_params(blob: bytes) -> dict[str, torch.Tensor]:
    """What the server's libtorch does with the streamed bytes (``param_dict_load``): load the module, call it."""
    return dict(torch.jit.load(io.BytesIO(blob))())
