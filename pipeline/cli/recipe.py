"""Recipes: a command's options from a TOML file, ``--config FILE.toml`` (``hhpe-train``, ``hhpe-eval``).

A recipe is one flat TOML table. Its keys are the command's long option names without the
leading ``--``, spelled with ``-`` or ``_`` (``restart-lr`` or ``restart_lr``); its values have the
type the option takes on the command line:

- an option with ``type=int``: a TOML integer; ``type=float``: a TOML integer or float;
- any other option with a value (strings, paths, choices): a TOML string, checked as the command
  line checks it (a choice must be one of the choices);
- a flag (``--resume``, ``--no-context``): ``true`` or ``false`` (``false`` is the flag's default);
- a repeatable option (``--source``): a string or a list of strings.

Paths are used as written, relative to the working directory, as on the command line. Options
given on the command line override the file; a repeatable option given there replaces the file's
list. An unknown key, a value of the wrong type, a key given twice (``a-b`` and ``a_b``), a file
that is missing or not TOML: each is a :class:`ConfigError` naming the file and the key.

    p = argparse.ArgumentParser(prog="hhpe-x")
    ...
    add_config_option(p)
    args = parse_command_line(p, argv)   # the namespace, as if the file's options had been typed
"""

from __future__ import annotations

import argparse
import difflib
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hhpe.replay.errors import HhpeError

#: The option that names a recipe; it cannot itself appear in one.
CONFIG_OPTION = "--config"
#: Options that do something rather than set a value: no key of a recipe.
_NOT_SETTABLE = (argparse._HelpAction, argparse._VersionAction)


class ConfigError(HhpeError):
    """A recipe file that cannot be used: missing, not TOML, an unknown key or a value of the wrong type."""

    def __init__(self, path: str | Path, what: str) -> None:
        self.path = Path(path)
        super().__init__(f"{self.path}: {what}")


def add_config_option(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE.toml`` to ``parser`` (for ``--help``; :func:`parse_with_config` reads it)."""
    parser.add_argument(CONFIG_OPTION, type=Path, default=None, metavar="FILE.toml",
                        help="read options from a TOML file (keys: the long option names, values typed as "
                             "here); options on the command line override it")


def _toml_type(value: Any) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
            dict: "table"}.get(type(value), type(value).__name__)


def _long_name(action: argparse.Action) -> str:
    return max(action.option_strings, key=len)


def _scalar(path: Path, key: str, action: argparse.Action, value: Any) -> Any:
    """One value of ``action`` from TOML ``value``, typed and checked as the command line would."""
    option = _long_name(action)
    kind = action.type
    if kind is int:
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif kind is float:
        ok, want = isinstance(value, int | float) and not isinstance(value, bool), "a number"
    else:
        ok, want = isinstance(value, str), "a string"
    if not ok:
        raise ConfigError(path, f"{key} = {value!r}: {option} takes {want}, not a TOML {_toml_type(value)}")
    if kind is float:
        value = float(value)
    elif kind not in (None, int, str):
        try:
            value = kind(value)
        except (TypeError, ValueError, argparse.ArgumentTypeError) as e:
            raise ConfigError(path, f"{key} = {value!r}: not a valid {option} ({e})") from None
    if action.choices is not None and value not in action.choices:
        choices = ", ".join(repr(c) for c in action.choices)
        raise ConfigError(path, f"{key} = {value!r}: {option} takes one of {choices}")
    return value


def _value(path: Path, key: str, action: argparse.Action, value: Any) -> Any:
    """The namespace value of ``action`` that TOML ``value`` stands for."""
    option = _long_name(action)
    if action.nargs == 0:          # a flag: store_true, store_false, store_const
        if not isinstance(value, bool):
            raise ConfigError(path, f"{key} = {value!r}: {option} is a flag, true or false, "
                                    f"not a TOML {_toml_type(value)}")
        return action.const if value else action.default
    if isinstance(action, argparse._AppendAction):
        items = value if isinstance(value, list) else [value]
        return [_scalar(path, key, action, v) for v in items]
    if action.nargs in ("*", "+") or isinstance(action.nargs, int):
        if not isinstance(value, list):
            raise ConfigError(path, f"{key} = {value!r}: {option} takes a list, not a TOML {_toml_type(value)}")
        return [_scalar(path, key, action, v) for v in value]
    return _scalar(path, key, action, value)


def load_recipe(path: str | Path, parser: argparse.ArgumentParser) -> dict[str, tuple[argparse.Action, Any]]:
    """The options a recipe sets: {dest: (the parser's action, the typed value)}.

    Raises:
        ConfigError: the file is missing or not TOML, a key is no long option of ``parser`` (or is
            ``config``, ``help``), is given twice, or has a value of the wrong type.
    """
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "no such recipe file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(path, f"cannot read the recipe ({getattr(e, 'strerror', None) or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, f"not valid TOML ({e})") from None
    by_option = {s: a for a in parser._actions for s in a.option_strings
                 if s.startswith("--") and s != CONFIG_OPTION and not isinstance(a, _NOT_SETTABLE)}
    out: dict[str, tuple[argparse.Action, Any]] = {}
    seen: dict[str, str] = {}
    for key, value in table.items():
        option = "--" + key.replace("_", "-")
        action = by_option.get(option)
        if action is None:
            near = difflib.get_close_matches(option, by_option, n=1)
            hint = f"; did you mean {near[0][2:]!r}?" if near else f"; see {parser.prog} --help"
            raise ConfigError(path, f"unknown key {key!r}: {parser.prog} has no option {option}{hint}")
        if option in seen:
            raise ConfigError(path, f"key {key!r}: {option} is given twice ({seen[option]!r} and {key!r})")
        seen[option] = key
        out[action.dest] = (action, _value(path, key, action, value))
    return out


def parse_with_config(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse ``argv`` with ``parser`` (which has :func:`add_config_option`), the options of a
    ``--config`` recipe taking the place of defaults: the namespace is the one the same options
    typed on the command line give, without ``config``. A usage error of the command line itself
    exits as argparse does.

    Raises:
        ConfigError: see :func:`load_recipe`.
    """
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument(CONFIG_OPTION, type=Path, default=None)
    path = pre.parse_known_args(argv)[0].config
    given = {} if path is None else load_recipe(path, parser)
    repeated = {}
    for dest, (action, value) in given.items():
        action.required = False      # the recipe gives it
        if isinstance(action, argparse._AppendAction):
            repeated[dest] = (action, value)    # appended to on the command line: filled in after
        else:
            parser.set_defaults(**{dest: value})
    args = parser.parse_args(argv)
    for dest, (action, value) in repeated.items():
        if getattr(args, dest) is action.default:
            setattr(args, dest, value)
    del args.config
    return args


def parse_command_line(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> argparse.Namespace:
    """:func:`parse_with_config` for a command's ``main``: a :class:`ConfigError` is reported as
    argparse reports a usage error (``PROG: error: FILE: what``, exit code 2), before any work."""
    try:
        return parse_with_config(parser, argv)
    except ConfigError as e:
        parser.error(str(e))
