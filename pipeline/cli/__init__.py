"""The commands of :mod:`hhpe.pipeline`, one module each (``hhpe-stream``: :mod:`.stream`,
``hhpe-record``/``hhpe-listen``: :mod:`.record`, ``hhpe-replay``: :mod:`.replay`, ``hhpe-bench`` and
its subcommands: :mod:`.bench`, ``hhpe-eval``: :mod:`.eval`, ``hhpe-keys``: :mod:`.keys`; the
``--config FILE.toml`` recipes: :mod:`.recipe`), and what they share: each reports
hhpe's typed errors once, in one line, exit code 2, and shows the library's progress (the
``hhpe`` logger) on stderr. The library modules hold no argparse and no ``main``."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from hhpe.replay.errors import HhpeError, SettingError


class _StderrHandler(logging.Handler):
    """Each record's message, as it is, on the current ``sys.stderr`` (looked up at each record),
    ended by the record's ``end`` (default a newline: ``""`` for a progress bar's ``\r`` line)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(record.getMessage() + getattr(record, "end", "\n"))
            sys.stderr.flush()
        except Exception:   # a closed stderr: logging's own way to report it
            self.handleError(record)


def configure_logging() -> None:
    """Show what the library logs (``logging.getLogger("hhpe")``, INFO and above) on stderr,
    one message per line as the commands always printed it. Idempotent."""
    log = logging.getLogger("hhpe")
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        log.addHandler(_StderrHandler())
    log.setLevel(logging.INFO)


#: Unit suffixes a flag may leave out of the setting it sets (``--wait-subscriber``: ``wait_subscriber_s``).
_UNITS = ("_s", "_ms", "_mm")


def error_text(e: HhpeError, parser: argparse.ArgumentParser) -> str:
    """``e`` for a user of ``parser``'s command: a :class:`SettingError` names the flag that sets it."""
    if isinstance(e, SettingError):
        names = {e.setting} | {e.setting[: -len(u)] for u in _UNITS if e.setting.endswith(u)}
        for action in parser._actions:
            longs = [o for o in action.option_strings if o.startswith("--")]
            if action.dest in names and longs:
                return e.with_name(longs[0])
    return str(e)


def run_cli(main: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser,
            argv: Sequence[str] | None) -> int:
    """Parse ``argv``, run ``main`` with the library's progress shown; an HhpeError is reported
    once, in one line (exit code 2)."""
    args = parser.parse_args(argv)
    configure_logging()
    try:
        return main(args)
    except HhpeError as e:
        print(f"{parser.prog}: error: {error_text(e, parser)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130

