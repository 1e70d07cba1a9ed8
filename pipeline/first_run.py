"""A first run of the stream: the one line it prints while kernels compile, and the bundled clip
rendered (in a second process) while this one compiles."""

from __future__ import annotations

import signal
from collections.abc import Callable
from typing import Any

from hhpe.pipeline.config import StreamConfig, choose_variant


class FirstRun:
    """Tells the user (once per stream) what a first run does, and prepares the bundled clip."""

    def __init__(self, notify: Callable[[str], None]) -> None:
        self.notify = notify
        self._told = False

    def tell(self, what: str) -> None:
        """The one line a first run prints (once): what it does, and that it happens once."""
        if not self._told:
            self._told = True
            self.notify(f"first run: {what}: a one-time cost, later runs start in seconds")

    def compiling(self, variant: str, also: str = ""):
        """``watch_compiles`` that tells the user (once) when a kernel of ``variant`` compiles."""
        from hhpe.models._numba import cache_location, watch_compiles

        return watch_compiles(on_first=lambda kernel: self.tell(
            f"compiling the numba kernels of {variant}{also} (cached in {cache_location()})"))

    def prepare_bundled_clip(self, spec: Any, config: StreamConfig, *,
                             on_close: Callable[[Callable[[], object]], None]) -> Any:
        """``replay:nyu`` without a dataset plays hhpe's bundled clip, rendered on first use: a
        child process renders it while this one compiles the estimator's kernels (two cores, half
        the wait; after its first frames the child compiles the cascade's kernels from the other
        end), and the stream then follows the rendering from its first frames
        (docs/benchmarks.md, "Cold start"). ``on_close`` gets the wait for the child, for the stream
        to call as it closes (the clip is then whole for the next run). Returns the ``ModelSet`` it
        loaded for that (its ONNX sessions are made once), None when there was nothing to render."""
        if spec.scheme != "replay:nyu":
            return None   # (importing the NYU reader costs a camera's one-line error a quarter second)
        from hhpe.replay.nyu import plays_bundled_clip

        if not plays_bundled_clip(spec):
            return None
        from hhpe.pipeline.warmup import ahead_for
        from hhpe.replay.bundled import cache_root, start_rendering

        # After its first frames the child compiles the cascade's kernels, the last called first,
        # while this process compiles the localiser's (hhpe.pipeline.warmup.compile_ahead).
        child = start_rendering(after_urgent="hhpe.pipeline.warmup:compile_ahead" if ahead_for(config.variant)
                                else None)
        if child is None:
            return None
        try:
            from hhpe.pipeline.estimator import ModelSet, create_estimator
            from hhpe.pipeline.warmup import interim_for, mark_compiled, warm_up

            variant, _ = choose_variant(config.variant, config.models)
            variant = interim_for(variant) or variant   # a PSO variant not compiled yet: the stream's interim one
            models = ModelSet(config.models)
            clip = f"hhpe's bundled clip into {cache_root()}"
            with self.compiling(variant, also=f" while a second process renders {clip}"):
                warm_up(create_estimator(variant, models, hand=models.hand))
                mark_compiled(variant)
            self.tell(f"rendering {clip}")
            on_close(child.wait)
        except BaseException:
            child.send_signal(signal.SIGINT)   # it removes its half-rendered folder
            child.wait()
            raise
        return models
