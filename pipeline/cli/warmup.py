"""``python -m hhpe.pipeline.cli.warmup VARIANT MODELS HAND``: compile VARIANT's numba kernels
into the cache and mark them (hhpe.pipeline.warmup), then exit: the stream's second process on
a first run of a PSO variant. It compiles the localiser's second kernel and the cascade's first
(``compile_ahead``), which the stream, compiling the localiser's first kernel meanwhile, then
loads. MODELS: a model folder, or empty for the shipped models."""

from __future__ import annotations

import sys


def warmup_main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3:
        print("usage: python -m hhpe.pipeline.cli.warmup VARIANT MODELS HAND", file=sys.stderr)
        return 2
    variant, models, hand = args
    import fcntl

    from hhpe.pipeline.estimator import ModelSet, create_estimator
    from hhpe.pipeline.warmup import compile_ahead, compiled_marker, compiling_lock, mark_compiled, warm_up

    lock = compiling_lock()
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return 0    # another process compiles them; the stream watches for the marker
        if not compiled_marker().is_file():
            try:   # the localiser's second kernel and the cascade's first, from the end the stream comes to last
                compile_ahead(localiser=True)
            except Exception as e:   # only a head start: the warm-up below compiles what is missing
                print(f"hhpe.pipeline.cli.warmup: compile_ahead failed ({type(e).__name__}: {e})", file=sys.stderr)
            warm_up(create_estimator(variant, ModelSet(models or None), hand=hand))
            mark_compiled(variant)
    return 0


if __name__ == "__main__":
    sys.exit(warmup_main())
