"""The command-line entry points, run as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: Every test here runs hhpe-replay in a process of its own.
pytestmark = pytest.mark.subprocess


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from hhpe.pipeline.cli.replay import replay_main; "
                           "sys.exit(replay_main(sys.argv[1:]))", *args],
                          capture_output=True, text=True, timeout=120)


def test_replay_default_plays_the_bundled_clip():
    p = run("--frames", "12", "--every", "5", "--json")
    assert p.returncode == 0, p.stderr
    assert "bundled synthetic clip" in p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 12 and summary["labelled"] == 12
    assert p.stdout.count("frame ") == 3


def test_replay_synthetic_source():
    p = run("--source", "synthetic:oak?frames=4&seed=1", "--every", "0")
    assert p.returncode == 0, p.stderr
    assert "read 4 frames (4 labelled)" in p.stdout


def test_bad_sources_give_one_line_errors(tmp_path):
    for uri, what in (("nosuch:x", "unknown source"), (f"replay:{tmp_path / 'missing'}", "not found"),
                      ("synthetic?frames=0", "frames")):
        p = run("--source", uri)
        assert p.returncode == 2
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("hhpe-replay: error:"), p.stderr
        assert what in lines[0] and "Traceback" not in p.stderr
