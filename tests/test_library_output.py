"""Library code speaks through return values, typed errors and the ``hhpe`` logger: it never
prints, never names a command's flags in an error, and raises specific HhpeError subclasses.

The command-line parts are exempt: the ``cli`` modules (``cli.py``, ``*_cli.py``), the functions
pyproject.toml names as console scripts, and what a module's ``if __name__ == "__main__":``
block runs. Read from the source (an AST walk), so a new module is covered as soon as it exists.
"""

from __future__ import annotations

import ast
import logging
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"device": "hhpe.device", "pipeline": "hhpe.pipeline", "models": "hhpe.models", "replay": "hhpe.replay"}
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]*")


def _entry_points(root: Path) -> dict[str, set[str]]:
    """Module → the functions pyproject.toml makes console scripts of."""
    out: dict[str, set[str]] = {}
    for target in tomllib.loads((root / "pyproject.toml").read_text())["project"]["scripts"].values():
        module, _, function = target.partition(":")
        out.setdefault(module, set()).add(function)
    return out


def _is_main_block(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and "__main__" in ast.unparse(node.test) and "__name__" in ast.unparse(node.test)


def _offences(root: Path) -> list[str]:
    """Every print call, flag-naming raise and bare ``raise HhpeError`` in the library of ``root``."""
    entries = _entry_points(root)
    found = []
    for folder, package in PACKAGES.items():
        for path in sorted((root / folder).glob("*.py")):
            if path.stem == "cli" or path.stem.endswith("_cli"):
                continue
            tree = ast.parse(path.read_text(), filename=str(path))
            exempt = set(entries.get(f"{package}.{path.stem}", ()))
            for block in filter(_is_main_block, tree.body):   # what ``python -m`` runs
                exempt |= {n.func.id for n in ast.walk(block)
                           if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
            library = [n for n in tree.body if not _is_main_block(n)
                       and not (isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.name in exempt)]
            for top in library:
                for node in ast.walk(top):
                    where = f"{folder}/{path.name}:{getattr(node, 'lineno', '?')}"
                    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                        found.append(f"{where}: print(")
                    if isinstance(node, ast.Raise) and node.exc is not None:
                        exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                        if isinstance(exc, ast.Name) and exc.id == "HhpeError":
                            found.append(f"{where}: raise HhpeError (the base class; raise a specific one)")
                        text = " ".join(c.value for c in ast.walk(node.exc)
                                        if isinstance(c, ast.Constant) and isinstance(c.value, str))
                        if m := FLAG.search(text):
                            found.append(f"{where}: an error naming the flag {m.group()}")
    return found


def test_library_modules_never_print_name_flags_or_raise_the_bare_base_error():
    assert _offences(ROOT) == []


def test_the_scan_finds_what_it_looks_for(tmp_path):
    """A library module that prints, names a flag and raises the base class is caught on each;
    the same in a cli module, an entry point or a ``__main__`` block is not."""
    (tmp_path / "pyproject.toml").write_text('[project.scripts]\nhhpe-x = "hhpe.pipeline.x:x_main"\n')
    for folder in PACKAGES:
        (tmp_path / folder).mkdir()
    (tmp_path / "pipeline" / "x.py").write_text(
        "def f(n):\n"
        "    print('working')\n"
        "    raise HhpeError(f'--frames {n}: bad')\n"
        "def x_main():\n"
        "    print('ok'); raise SystemExit(tool())\n"
        "def tool():\n"
        "    print('fine'); raise ValueError('--frames')\n"
        "if __name__ == '__main__':\n"
        "    print(tool())\n")
    (tmp_path / "pipeline" / "x_cli.py").write_text("def main():\n    print('a command may print')\n")
    got = sorted(_offences(tmp_path))
    assert got == ["pipeline/x.py:2: print(", "pipeline/x.py:3: an error naming the flag --frames",
                   "pipeline/x.py:3: raise HhpeError (the base class; raise a specific one)"], got


def test_a_setting_error_names_the_setting_and_a_command_its_flag():
    import argparse

    from hhpe.pipeline.cli import error_text
    from hhpe.pipeline.stream import StreamConfig, StreamConfigError

    with pytest.raises(StreamConfigError) as e:
        StreamConfig(frames=0)
    assert str(e.value) == "frames must be >= 1, got 0" and e.value.setting == "frames"
    with pytest.raises(StreamConfigError) as w:
        StreamConfig(wait_subscriber_s=-1.0)
    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--frames", type=int)
    p.add_argument("--wait-subscriber", type=float)   # the unit left out of the flag
    assert error_text(e.value, p) == "--frames must be >= 1, got 0"
    assert error_text(w.value, p) == "--wait-subscriber must be >= 0 s, got -1.0"
    assert error_text(e.value, argparse.ArgumentParser()) == str(e.value)   # a command without the flag


def test_the_commands_show_the_librarys_progress_on_stderr_as_printed_lines(capsys):
    from hhpe.pipeline.cli import configure_logging

    hhpe = logging.getLogger("hhpe")
    saved = hhpe.handlers[:], hhpe.level
    hhpe.handlers.clear()          # as in a fresh process: no command has configured it yet
    hhpe.setLevel(logging.NOTSET)
    try:
        log = logging.getLogger("hhpe.models.train")
        log.info("a library alone is quiet")
        assert capsys.readouterr().err == ""
        configure_logging()
        configure_logging()   # idempotent: one line per message
        log.info("stage: epoch 1")
        log.info("\rbar 50%", extra={"end": ""})
        log.info("\rbar 100%", extra={"end": "\n"})
        log.debug("not shown")
        assert capsys.readouterr().err == "stage: epoch 1\n\rbar 50%\rbar 100%\n"
    finally:
        hhpe.handlers[:] = saved[0]
        hhpe.setLevel(saved[1])
