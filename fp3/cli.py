"""The ``fp3`` command line: ``fp3 <command> [options]``; ``fp3 <command> --help`` for a command's options.

Each command lives in ``fp3/commands/<name>.py`` as a dataclass ``Config`` (parsed by tyro) and a
``main(config) -> int``. Only the chosen command's module is imported, so ``fp3 --help`` is instant and a
command's heavy dependencies load only when it runs.

Errors: the project's own error types (and file, JSON, TOML and safetensors errors, which name what they could
not read) mean the user gave something that cannot work; they print as one line, ``fp3 <command>: <message>``,
with exit status 2. ``--debug`` (anywhere on the line, or ``FP3_DEBUG=1``) shows their traceback instead. Any
other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

import tyro

#: command name -> (module under fp3.commands, one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run the shipped trained checkpoint on the twin's clean_table, with the viewer"),
    "collect": ("collect", "record demonstrations across a plan's scenes (Quest 2, browser or scripted)"),
    "calibrate": ("calibrate", "calibrate the cameras with a ChArUco board"),
    "convert": ("convert", "convert raw episodes (ours or DROID's) into FP3 point-cloud training files"),
    "train": ("train", "pre-train FP3 (or train it from scratch) on converted episodes, one GPU or many"),
    "finetune": ("finetune", "LoRA-fine-tune a pre-trained FP3 on a few demos"),
    "run": ("run", "run a policy in closed loop on the twin or the robot, with the live viewer"),
    "eval": ("eval", "score a checkpoint (or the scripted expert, the hold floor) by the paper's protocol"),
    "view": (
        "view",
        "browse recorded episodes, converted files or eval rollouts in the viewer (timeline, 15 Hz)",
    ),
    "check-hardware": ("check_hardware", "check a site config's robot and cameras, report, save a cloud"),
    "info": ("info", "print a model config's parameter count, by component"),
    "convert-checkpoint": (
        "convert_checkpoint",
        "convert a released FP3 or Uni3D checkpoint into our format",
    ),
    "export": (
        "export",
        "write a plain checkpoint from a training run (--merge-lora folds LoRA adapters in)",
    ),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: fp3 <command> [options]", "", "commands:"]
    lines += [f"  {name.ljust(width)}  {desc}" for name, (_, desc) in COMMANDS.items()]
    lines += ["", "`fp3 <command> --help` lists a command's options."]
    return "\n".join(lines)


#: exit status of a user error (bad option, unreadable or missing file), as for a usage error
USER_ERROR = 2

#: (module, class) of the error types that mean bad input rather than a bug. Looked up in ``sys.modules``
#: only: an exception of a class exists only once its module is imported, so the handler imports nothing.
USER_ERRORS: tuple[tuple[str, str], ...] = (
    ("fp3.data.errors", "DataError"),
    ("fp3.training.errors", "TrainingError"),
    ("fp3.model.checkpoint", "CheckpointError"),
    ("fp3.model.config", "ConfigError"),
    ("fp3.model.language", "LanguageModelError"),
    ("fp3.model.release_layout", "KeyMapError"),
    ("fp3.runner.policies", "PolicyUnavailableError"),
    ("fp3.checkpoints", "ShippedCheckpointMissing"),
    ("calibration.errors", "CalibrationError"),
    ("robot.errors", "RobotError"),
    ("viewer.browser", "BrowserError"),
    ("builtins", "UnicodeDecodeError"),  # a binary file given where a text one (JSON, TOML) belongs
    ("json", "JSONDecodeError"),
    ("tomllib", "TOMLDecodeError"),
    ("tomli", "TOMLDecodeError"),
    ("safetensors._safetensors_rust", "SafetensorError"),
    ("safetensors", "SafetensorError"),
)


def is_user_error(exc: BaseException) -> bool:
    """True for an exception that reports bad input (see :data:`USER_ERRORS`); OSError counts (a path)."""
    if isinstance(exc, OSError):
        return True
    for module, name in USER_ERRORS:
        cls = getattr(sys.modules.get(module), name, None)
        if isinstance(cls, type) and isinstance(exc, cls):
            return True
    return False


def one_line(exc: BaseException) -> str:
    """The message of an error on one line (one without a message gets its type's name)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:cut] or os.environ.get("FP3_DEBUG", "") not in ("", "0")
    argv = [a for a in argv[:cut] if a != "--debug"] + argv[cut:]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"fp3: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    module = importlib.import_module(f"fp3.commands.{COMMANDS[name][0]}")
    try:
        config = tyro.cli(module.Config, args=rest, prog=f"fp3 {name}", description=module.__doc__)
    except (ValueError, TypeError) as e:
        # raised by a config's own checks (__post_init__) while tyro builds it: the options are at fault
        if debug:
            raise
        print(f"fp3 {name}: {one_line(e)}", file=sys.stderr)
        return USER_ERROR
    try:
        return int(module.main(config) or 0)
    except KeyboardInterrupt:
        print(f"fp3 {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if debug or not is_user_error(e):
            raise
        print(f"fp3 {name}: {one_line(e)}", file=sys.stderr)
        return USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
