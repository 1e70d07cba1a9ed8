"""Helpers for tests that run real processes."""

from __future__ import annotations

import subprocess


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str, str]:
    """Wait up to ``timeout_s`` for ``proc`` (killing it after that); (exit code, stdout, stderr)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err
