"""Shared fixtures: a private cache for the bundled clip, so every run renders it from scratch."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory: pytest.TempPathFactory):
    old = os.environ.get("HHPE_CACHE_DIR")
    os.environ["HHPE_CACHE_DIR"] = str(tmp_path_factory.mktemp("hhpe-cache"))
    os.environ.pop("HHPE_NYU_ROOT", None)
    yield
    if old is None:
        os.environ.pop("HHPE_CACHE_DIR", None)
    else:
        os.environ["HHPE_CACHE_DIR"] = old
