"""``python -m hhpe.pipeline.cli.warmup VARIANT MODELS HAND``: compile VARIANT's numba kernels
into the cache and mark them (hhpe.pipeline.warmup), then exit: the stream's second process on
a first run of a PSO variant. MODELS: a model folder, or empty for the shipped models."""

from __future__ import annotations

import sys


def warmup_main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3:
        print("usage: python -m hhpe.pipeline.cli.warmup VARIANT MODELS HAND", file=sys.stderr)
        return 2
    variant, models, hand = args
    from hhpe.pipeline.estimator import ModelSet, create_estimator
    from hhpe.pipeline.warmup import mark_compiled, warm_up

    warm_up(create_estimator(variant, ModelSet(models or None), hand=hand))
    mark_compiled(variant)
    return 0


if __name__ == "__main__":
    sys.exit(warmup_main())
