"""The ``fp3`` command line: ``fp3 <command> [options]``; ``fp3 <command> --help`` for a command's options.

Each command lives in ``fp3/commands/<name>.py`` as a dataclass ``Config`` (parsed by tyro) and a
``main(config) -> int``. Only the chosen command's module is imported, so ``fp3 --help`` is instant and a
command's heavy dependencies load only when it runs.
"""

from __future__ import annotations

import importlib
import logging
import sys

import tyro

#: command name -> (module under fp3.commands, one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run the MuJoCo twin of the DROID setup with a scripted motion (the first thing to try)"),
    "collect": ("collect", "record teleoperated demonstrations across scenes"),
    "calibrate": ("calibrate", "calibrate the cameras with a ChArUco board"),
    "convert": ("convert", "convert raw episodes (ours or DROID's) into FP3 point-cloud training files"),
    "train": ("train", "pre-train FP3 (or train from scratch)"),
    "finetune": ("finetune", "LoRA-fine-tune a pre-trained FP3 on a few demos"),
    "run": ("run", "run a policy in closed loop on the twin or the robot, with the live viewer"),
    "eval": ("eval", "score a checkpoint with the paper's protocol in the twin"),
    "check-hardware": ("check_hardware", "connect to the robot and cameras named in a site config and report"),
    "info": ("info", "print a model config's parameter count, by component"),
    "convert-checkpoint": ("convert_checkpoint", "convert a released FP3 or Uni3D checkpoint into our format"),
    "export": ("export", "write a plain checkpoint from a training run (--merge-lora folds LoRA adapters in)"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: fp3 <command> [options]", "", "commands:"]
    lines += [f"  {name.ljust(width)}  {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "`fp3 <command> --help` lists a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"fp3: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    module = importlib.import_module(f"fp3.commands.{COMMANDS[name][0]}")
    config = tyro.cli(module.Config, args=rest, prog=f"fp3 {name}", description=module.__doc__)
    return int(module.main(config) or 0)


if __name__ == "__main__":
    sys.exit(main())
