"""Shared fixtures: a private cache for the bundled clip, so every run renders it from scratch, and
registrations of test sources and variants that end with the test."""

from __future__ import annotations

import os
import sys

import pytest

# Keep the test modules' assertion-rewritten bytecode (and hhpe's) between runs even where
# PYTHONDONTWRITEBYTECODE is set (as on the development machine): rewriting every test module
# again took about 6 of a fast run's seconds. __pycache__ beside the sources holds numba's cache
# anyway, and git ignores it.
sys.dont_write_bytecode = False


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory: pytest.TempPathFactory):
    old = os.environ.get("HHPE_CACHE_DIR")
    os.environ["HHPE_CACHE_DIR"] = str(tmp_path_factory.mktemp("hhpe-cache"))
    os.environ.pop("HHPE_NYU_ROOT", None)
    # The default variant's PSO kernels compiled (or loaded from numba's cache) and marked in this
    # private cache once, as a user's first run leaves them: every stream a test starts then runs
    # the variant it asks for from its first frame (tests/test_warmup.py takes the interim path).
    from hhpe.pipeline.estimator import create_estimator
    from hhpe.pipeline.warmup import mark_compiled, warm_up

    warm_up(create_estimator("hybr_hier_sa"))
    mark_compiled("hybr_hier_sa")
    yield
    if old is None:
        os.environ.pop("HHPE_CACHE_DIR", None)
    else:
        os.environ["HHPE_CACHE_DIR"] = old


class _Registrations:
    """Sources and estimator variants a test registers, through the real ``register_source`` and
    ``register_estimator``; the ``registered`` fixture removes them when the test ends."""

    def __init__(self) -> None:
        self._added: list[tuple[dict, str]] = []

    def source(self, scheme: str, factory) -> None:
        from hhpe.replay import sources

        assert scheme not in sources.registered_schemes(), f"source scheme {scheme!r} is already registered"
        sources.register_source(scheme)(factory)
        self._added.append((sources._REGISTRY, scheme))

    def estimator(self, name: str, factory) -> None:
        from hhpe.pipeline.estimator import ESTIMATORS, register_estimator

        assert name not in ESTIMATORS, f"estimator variant {name!r} is already registered"
        register_estimator(name)(factory)
        self._added.append((ESTIMATORS, name))

    def undo(self) -> None:
        for registry, key in reversed(self._added):
            del registry[key]
        self._added.clear()


@pytest.fixture
def registered():
    """Register test sources (``registered.source(scheme, factory)``) and estimator variants
    (``registered.estimator(name, factory)``) for one test only."""
    registrations = _Registrations()
    yield registrations
    registrations.undo()


def _test_registrations() -> set[str]:
    """Source schemes and estimator variants registered now that hhpe itself does not provide."""
    import sys

    out: set[str] = set()
    sources = sys.modules.get("hhpe.replay.sources")
    if sources is not None:
        out |= {f"source {s}" for s in set(sources._REGISTRY) - set(sources.BUILTIN_SCHEMES)}
    estimator = sys.modules.get("hhpe.pipeline.estimator")   # not imported just to look
    if estimator is not None:
        out |= {f"variant {n}" for n, f in estimator.ESTIMATORS.items() if not f.__module__.startswith("hhpe.")}
    return out


@pytest.fixture(autouse=True)
def _registrations_do_not_outlive_their_test():
    """No test starts with, or leaves behind, a source or variant a test registered (module-level
    registrations included): each goes through the ``registered`` fixture."""
    assert not _test_registrations(), f"registered outside a test: {sorted(_test_registrations())}"
    yield
    assert not _test_registrations(), f"left registered by this test: {sorted(_test_registrations())}"
