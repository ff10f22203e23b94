"""Command-line flags generated from the configuration dataclasses.

A dataclass field becomes a flag when its metadata has ``help``; the default,
type and choices come from the field itself, so each default is written once
(in the dataclass) and ``--help`` shows it. Metadata keys:

* ``help``: the flag's help text (required for a flag).
* ``flags``: the option strings (default ``--<field-name>``, underscores as
  dashes); a True-by-default bool is switched off by its flag (``--no-orm``).
* ``type``: the element type where the default cannot tell (a None default).
* ``nargs``: for tuple fields (default ``+``).
* ``choices``: allowed values.
* ``min`` / ``max``: the smallest / largest allowed value (numbers; for
  tuples, every element); ``positive``: True for "> 0" (floats).

Flags default to ``argparse.SUPPRESS``: the parsed namespace holds only what
was given, so a caller can tell an explicit value from a default (a resumed run
keeps its saved settings unless a flag overrides them).
"""

from __future__ import annotations

import argparse
import sys

from .errors import one_line
from .fields import default_of, flag_fields, range_rules


class _Help(argparse.Action):
    """``-h``: the help with only the ``essentials`` flags; ``--help-all``
    (``essentials`` None): with every flag."""

    def __init__(self, option_strings, dest, essentials=None, help=None):
        super().__init__(option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                         nargs=0, help=help)
        self.essentials = essentials

    def __call__(self, parser, namespace, values, option_string=None):
        if self.essentials is not None:
            for action in parser._actions:
                if action.option_strings and action.dest not in self.essentials \
                        and not isinstance(action, _Help):
                    action.help = argparse.SUPPRESS
        parser.print_help()
        parser.exit()


def parser_with_help(essentials, **kwargs) -> argparse.ArgumentParser:
    """An ArgumentParser whose ``--help`` fits a terminal: the ``essentials``
    (field or dest names) only, ``--help-all`` for every flag."""
    parser = argparse.ArgumentParser(add_help=False, usage="%(prog)s [flags]",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     **kwargs)
    group = parser.add_argument_group("help")
    group.add_argument("-h", "--help", action=_Help, essentials=set(essentials),
                       help="the essential flags (this list)")
    group.add_argument("--help-all", action=_Help, help="every flag, grouped")
    return parser


def add_config_arguments(parser: argparse.ArgumentParser, cls, title: str | None = None) -> None:
    """Add a flag for every flag field of dataclass ``cls`` (see the module docstring)."""
    group = parser.add_argument_group(title or cls.__name__)
    for field in flag_fields(cls):
        meta = field.metadata
        default = default_of(field)
        flags = meta.get("flags", (f"--{field.name.replace('_', '-')}",))
        kwargs = {"dest": field.name, "default": argparse.SUPPRESS}
        shown = (" ".join(map(str, default)) or "none") if isinstance(default, tuple) else default
        help_text = meta["help"] if default is None else f"{meta['help']} (default: {shown})"
        if not isinstance(default, bool) and "choices" not in meta:
            kwargs["metavar"] = flags[0].lstrip("-").upper().replace("-", "_")
            if isinstance(default, tuple) and meta.get("nargs") not in (None, "+", "*"):
                kwargs["metavar"] = tuple(kwargs["metavar"] for _ in range(meta["nargs"]))
        if isinstance(default, bool):
            kwargs["action"] = "store_false" if default else "store_true"
            help_text = meta["help"]
        elif isinstance(default, tuple):
            kwargs["nargs"] = meta.get("nargs", "+")
            kwargs["type"] = meta.get("type", type(default[0]) if default else str)
        else:
            kwargs["type"] = meta.get("type", type(default) if default is not None else str)
        if "choices" in meta:
            kwargs["choices"] = meta["choices"]
        group.add_argument(*flags, help=help_text, **kwargs)


def check_config_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace, cls) -> None:
    """``parser.error`` for a given flag of ``cls`` outside its ``min`` / ``max`` or not
    ``positive``."""
    for field in flag_fields(cls):
        if field.name not in vars(args):
            continue
        value = getattr(args, field.name)
        flag = field.metadata.get("flags", (f"--{field.name.replace('_', '-')}",))[0]
        values = value if isinstance(value, (list, tuple)) else [value]
        for rule, holds in range_rules(field.metadata):
            if not all(holds(v) for v in values):
                parser.error(f"{flag} {rule}, got {' '.join(map(str, values))}")


def given_values(args: argparse.Namespace, cls) -> dict:
    """``{field: value}`` of the flags of ``cls`` given on the command line
    (lists turned into tuples, as the dataclasses hold them)."""
    given = {}
    for field in flag_fields(cls):
        if field.name in vars(args):
            value = getattr(args, field.name)
            given[field.name] = tuple(value) if isinstance(value, list) else value
    return given


def error_exit(problem) -> int:
    """Print ``problem`` (a message or an exception) as a CLI's one-line error
    on stderr; returns the exit code 2."""
    text = one_line(problem) if isinstance(problem, BaseException) else problem
    print(f"error: {text}", file=sys.stderr)
    return 2


def plain_warnings() -> None:
    """Show Python warnings as one ``warning: ...`` line (the CLIs' form),
    without the source line Python prints by default."""
    import warnings

    warnings.formatwarning = lambda message, *args, **kwargs: f"warning: {message}\n"
