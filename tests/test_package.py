"""Packaging: one package hhpe, nothing generic at the top of site-packages."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_subpackages_import_under_hhpe():
    for name in ("hhpe.device", "hhpe.pipeline", "hhpe.models", "hhpe.replay"):
        assert importlib.import_module(name).__name__ == name


@pytest.mark.packaging
@pytest.mark.subprocess
def test_plain_install_puts_only_hhpe_in_site_packages(tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--target", str(target), str(ROOT)], check=True, timeout=300,
                   env={**os.environ, "PIP_NO_INPUT": "1"})
    tops = {p.name for p in target.iterdir() if not p.name.endswith((".dist-info", ".egg-info"))}
    assert tops <= {"hhpe", "bin"}, tops
    assert {p.name for p in (target / "hhpe").iterdir()} >= {"device", "pipeline", "models", "replay"}
    # Importable from elsewhere, with the source tree out of the way.
    p = subprocess.run([sys.executable, "-c", "import hhpe.replay.sources as s, hhpe.models.hand as h; "
                        "print(s.__file__); print(len(s.registered_schemes()))"],
                       cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(target)},
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines()[0].startswith(str(target))


@pytest.mark.subprocess
def test_run_time_never_imports_torch():
    code = ("import sys; import hhpe.pipeline.estimator, hhpe.pipeline.eval, hhpe.pipeline.segment, "
            "hhpe.pipeline.attention, hhpe.replay.synthetic; e = hhpe.pipeline.estimator.create_estimator('hier_sa'); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
