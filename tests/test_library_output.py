"""Library code speaks through return values, typed errors and the ``hhpe`` logger: it never
prints, never names a command's flags in an error, and raises specific HhpeError subclasses.
Command code lives in the cli modules: each package's ``cli.py`` or ``cli/`` package
(``hhpe.pipeline.cli``, ``hhpe.models.cli``, ``hhpe.replay.cli``), where the console scripts point;
no library module imports argparse or defines a ``main``.

The cli modules are exempt, and so is a module's ``if __name__ == "__main__":`` block (what
``python -m`` runs). Read from the source (an AST walk), so a new module is covered as soon as it exists.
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


def is_cli_module(relative: Path) -> bool:
    """Whether the module at ``relative`` (to its package's folder) is command code: ``cli.py``, or
    anything in a ``cli/`` package."""
    return relative.parts[0] in ("cli", "cli.py")


def _is_main_block(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and "__main__" in ast.unparse(node.test) and "__name__" in ast.unparse(node.test)


def _library_modules(root: Path):
    """(folder/relative path, syntax tree) of every library module of ``root``: not a cli module."""
    for folder in PACKAGES:
        for path in sorted((root / folder).rglob("*.py")):
            relative = path.relative_to(root / folder)
            if not is_cli_module(relative):
                yield f"{folder}/{relative}", ast.parse(path.read_text(), filename=str(path))


def _offences(root: Path) -> list[str]:
    """Every print call, flag-naming raise, bare ``raise HhpeError``, argparse import and ``main``
    function in the library of ``root``."""
    found = []
    for name, tree in _library_modules(root):
        library = [n for n in tree.body if not _is_main_block(n)]
        for top in library:
            if isinstance(top, ast.FunctionDef | ast.AsyncFunctionDef) and (top.name == "main"
                                                                             or top.name.endswith("_main")):
                found.append(f"{name}:{top.lineno}: def {top.name} (a command: it belongs in a cli module)")
            for node in ast.walk(top):
                where = f"{name}:{getattr(node, 'lineno', '?')}"
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                    found.append(f"{where}: print(")
                modules = ([a.name for a in node.names] if isinstance(node, ast.Import)
                           else [node.module] if isinstance(node, ast.ImportFrom) else [])
                if "argparse" in modules:
                    found.append(f"{where}: imports argparse (command code belongs in a cli module)")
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


def test_every_console_script_is_a_function_of_a_cli_module():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    folders = {package: folder for folder, package in PACKAGES.items()}
    for command, target in scripts.items():
        module, _, function = target.partition(":")
        package = ".".join(module.split(".")[:2])
        relative = Path(*module.split(".")[2:])
        assert package in folders and is_cli_module(relative), f"{command} = {target}: not in a cli module"
        path = ROOT / folders[package] / relative
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        defined = {n.name for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef)}
        assert function in defined, f"{command} = {target}: no function {function} in {path}"


def test_the_scan_finds_what_it_looks_for(tmp_path):
    """A library module that prints, names a flag, raises the base class, parses a command line
    or defines a main is caught on each, in a subpackage too; the same in a cli module or a
    ``__main__`` block is not."""
    for folder in PACKAGES:
        (tmp_path / folder).mkdir()
    (tmp_path / "pipeline" / "x.py").write_text(
        "import argparse\n"
        "def f(n):\n"
        "    print('working')\n"
        "    raise HhpeError(f'--frames {n}: bad')\n"
        "def x_main():\n"
        "    return 0\n"
        "if __name__ == '__main__':\n"
        "    import argparse\n"
        "    print(f(1)); raise HhpeError('--frames')\n")
    (tmp_path / "models" / "sub").mkdir()
    (tmp_path / "models" / "sub" / "y.py").write_text("def main():\n    print('no')\n")
    command = "import argparse\ndef main():\n    print('a command may print'); raise HhpeError('--frames')\n"
    (tmp_path / "pipeline" / "cli").mkdir()
    (tmp_path / "pipeline" / "cli" / "x.py").write_text(command)
    (tmp_path / "replay" / "cli.py").write_text(command)
    got = sorted(_offences(tmp_path))
    assert got == ["models/sub/y.py:1: def main (a command: it belongs in a cli module)",
                   "models/sub/y.py:2: print(",
                   "pipeline/x.py:1: imports argparse (command code belongs in a cli module)",
                   "pipeline/x.py:3: print(", "pipeline/x.py:4: an error naming the flag --frames",
                   "pipeline/x.py:4: raise HhpeError (the base class; raise a specific one)",
                   "pipeline/x.py:5: def x_main (a command: it belongs in a cli module)"], got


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
