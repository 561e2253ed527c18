"""Command-line parsing shared by the project's CLIs: draccus dataclass configs, LeRobot's flag style.

`parse` does what LeRobot's `lerobot.configs.parser.wrap` does for one config class (a value draccus
cannot decode becomes one error line, not a traceback) on an explicit argument list, so a CLI with
subcommands can pick the config class from its first word and tests can call `main(argv)`. Flags of
the project's earlier argparse CLIs are refused with the flag that replaced them.
"""

import dataclasses
import sys
from collections.abc import Sequence
from typing import TypeVar

import draccus
from draccus.utils import DecodingError, ParsingError

T = TypeVar("T")

# Flags of LeRobot's CLIs that earlier project CLIs spelled otherwise.
RENAMED_FLAGS = {
    "--out": "--output_dir",
    "--checkpoint": "--policy.path",
    "--dataset_root": "--dataset.root",
}


@dataclasses.dataclass
class PolicyPathConfig:
    """`--policy.path`: a trained checkpoint (a `pretrained_model` folder), as in `lerobot-eval`."""

    path: str | None = None


@dataclasses.dataclass
class DatasetConfig:
    """`--dataset.repo_id` / `--dataset.root`: a LeRobotDataset, as in `lerobot-train`."""

    repo_id: str | None = None
    root: str | None = None


@dataclasses.dataclass
class DatasetRootConfig:
    """`--dataset.root`: a LeRobotDataset folder (its repo_id is read from it or not needed)."""

    root: str | None = None


class CLIError(SystemExit):
    """Exit with one line `<prog>: error: <message>` (a SystemExit: no traceback)."""

    def __init__(self, prog: str, message: str):
        super().__init__(f"{prog}: error: {message}")


def renamed_flag_error(args: Sequence[str], config_class: type, renamed: dict[str, str]) -> str | None:
    """The message for the first flag of `args` in an earlier CLI's form, or None.

    Forms refused: a flag in `renamed` (old name -> new flag), a bare boolean flag (`--x` where draccus
    takes `--x=true`), and a comma-separated list where draccus takes `[a,b]`."""
    fields = _leaf_fields(config_class)
    for i, arg in enumerate(args):
        if not arg.startswith("--"):
            continue
        name, has_value, value = arg.partition("=")
        if name in renamed:
            return f"`{name}` is now `{renamed[name]}`"
        if not has_value:  # `--key value`, which argparse (and so draccus) also takes
            following = args[i + 1] if i + 1 < len(args) else None
            has_value, value = following is not None and not following.startswith("--"), following or ""
        kind = fields.get(name[2:])
        if kind == "bool" and not has_value:
            return f"`{name}` is now `{name}=true`"
        if kind == "sequence" and has_value and not value.lstrip().startswith("["):
            return f"`{name}={value}` is now `{name}=[{value}]`"
    return None


def parse(config_class: type[T], args: Sequence[str], prog: str, renamed: dict[str, str] | None = None) -> T:
    """`args` parsed into `config_class` by draccus; an old flag or a value draccus cannot decode exits
    with one line naming the problem."""
    renamed = RENAMED_FLAGS if renamed is None else renamed
    message = renamed_flag_error(args, config_class, renamed)
    if message is not None:
        raise CLIError(prog, message)
    try:
        return draccus.parse(config_class=config_class, args=list(args))
    except ParsingError as err:
        raise CLIError(prog, parsing_error_message(err)) from None


def parsing_error_message(err: ParsingError) -> str:
    """One line for a draccus error: a config's own check (a ValueError its `__post_init__` raised, e.g.
    an env config's) where there is one, else draccus' message, which names the field it could not decode."""
    link = err
    while isinstance(link, ParsingError):
        cause = link.__cause__
        if isinstance(cause, ValueError) and not isinstance(link, DecodingError):
            return " ".join(str(cause).split())
        link = cause
    return " ".join(str(err).split())


def argv(args: Sequence[str] | None) -> list[str]:
    return list(sys.argv[1:] if args is None else args)


def _leaf_fields(config_class: type, prefix: str = "") -> dict[str, str]:
    """Dotted field names of a dataclass config -> "bool", "sequence" or "other"."""
    out = {}
    for f in dataclasses.fields(config_class):
        kind = f.type if not isinstance(f.type, str) else None
        if dataclasses.is_dataclass(kind):
            out |= _leaf_fields(kind, f"{prefix}{f.name}.")
            continue
        text = str(f.type)
        if f.type is bool or text == "bool":
            out[prefix + f.name] = "bool"
        elif text.startswith(("list[", "tuple[")) or "list[" in text or "tuple[" in text:
            out[prefix + f.name] = "sequence"
        else:
            out[prefix + f.name] = "other"
    return out
