"""What ``hhpe-stream`` runs (:class:`StreamConfig`), its errors, and the variant it picks."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from hhpe.models.hand import HAND_SIDES
from hhpe.pipeline.slot import DEFAULT_SPIN_MS
from hhpe.pipeline.smooth import OneEuroParams
from hhpe.replay.errors import HhpeError, SettingError

#: The default variant: the better one on measured data (README, "Results"): Hybr_Hier_SA, the
#: paper's full method (Hier_SA's networks, the partial PSO between the layers and our whole-hand
#: fit; docs/architecture.md). On a first run it starts as Hier_SA while its kernels compile in a
#: second process (hhpe.pipeline.warmup).
DEFAULT_VARIANT = "hybr_hier_sa"
#: What the CLI uses while ``DEFAULT_VARIANT`` has no models.
FALLBACK_VARIANT = "holi"
#: Frame rate assumed for a source that does not say (for the default budget and pacing).
FALLBACK_FPS = 30.0
HANDS = HAND_SIDES
#: Sources that are cameras: they pace themselves (never paced from their timestamps).
LIVE_SCHEMES = ("oak", "realsense")


def choose_variant(requested: str | None, models: str | None = None) -> tuple[str, str | None]:
    """(variant, notice): ``requested``, or the default variant, or its fallback (with a notice)
    while the default has no models (``models``: a model folder, None for the shipped ones)."""
    if requested is not None:
        return requested, None
    from hhpe.pipeline.estimator import ModelSet, available_variants

    if DEFAULT_VARIANT in available_variants(ModelSet(models)):
        return DEFAULT_VARIANT, None
    return FALLBACK_VARIANT, f"variant {DEFAULT_VARIANT} is not available (no models for it); using {FALLBACK_VARIANT}"


class StreamError(HhpeError):
    """A stream that cannot work (bad settings, an unwritable summary)."""


class StreamConfigError(StreamError, SettingError):
    """A :class:`StreamConfig` field with a value it cannot take (``setting``: the field's name)."""


@dataclass(frozen=True)
class StreamConfig:
    """What ``hhpe-stream`` runs. Times in ms unless named otherwise.

    Attributes:
        source: source URI (``hhpe.replay.sources``).
        variant: estimator variant (``hhpe.pipeline.estimator``); None: ``DEFAULT_VARIANT``, or
            ``FALLBACK_VARIANT`` while the models have none for it (``choose_variant``).
        models: model folder (None: the shipped models).
        fast: replays as fast as the estimator takes them (no pacing, nothing dropped).
        loop: replays start again at the end.
        preload: read every frame of a replay into memory first (:class:`PreloadedSource`).
        frames: stop after this many frames read (None: end of source).
        budget_ms: end-to-end budget (None: one frame period of the source).
        stage_budget_ms: per-stage budgets, stage name or fnmatch pattern → ms.
        hand: ``right`` or ``left``: the hand in view (the estimator mirrors it when its networks know
            the other); None: the source's hand where it knows it (``Source.hand``), else ``right``.
        smooth: One-Euro parameters, or None for no smoothing.
        zmq_bind: ZeroMQ endpoint; ``zmq_insecure`` allows a non-loopback one without CURVE.
        zmq_curve_key: the CURVE secret key (an ``hhpe-keys`` ``.key`` file or the Z85 text):
            messages encrypted, the server authenticated; None: plain.
        wait_subscriber_s: wait up to this long for a subscriber before starting, s.
        rerun: ``--rerun`` value (``hhpe.pipeline.rerun_sink``); ``off`` for none.
        rerun_depth_every: log the depth image every N-th frame.
        spin_ms: in real time, the estimator thread stays awake this long before the next frame
            is due (``DEFAULT_SPIN_MS``; 0: it sleeps until the frame comes).
        summary_json: write the run's summary as JSON there at the end (``SummaryJsonSink``); None: not.
    """

    source: str = "replay:nyu"
    variant: str | None = DEFAULT_VARIANT
    models: str | None = None
    fast: bool = False
    loop: bool = False
    preload: bool = False
    frames: int | None = None
    budget_ms: float | None = None
    stage_budget_ms: Mapping[str, float] = field(default_factory=dict)
    hand: str | None = None
    smooth: OneEuroParams | None = None
    zmq_bind: str = "tcp://127.0.0.1:5556"
    zmq_insecure: bool = False
    zmq_curve_key: str | None = None
    wait_subscriber_s: float = 0.0
    rerun: str = "off"
    rerun_depth_every: int = 1
    spin_ms: float = DEFAULT_SPIN_MS
    summary_json: str | None = None

    def __post_init__(self) -> None:
        if self.hand is not None and self.hand not in HANDS:
            raise StreamConfigError("hand", f"{{setting}} must be right or left, got {self.hand!r}")
        if self.frames is not None and self.frames < 1:
            raise StreamConfigError("frames", f"{{setting}} must be >= 1, got {self.frames}")
        if self.budget_ms is not None and not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise StreamConfigError("budget_ms", f"{{setting}} must be > 0, got {self.budget_ms}")
        if not (math.isfinite(self.wait_subscriber_s) and self.wait_subscriber_s >= 0):
            raise StreamConfigError("wait_subscriber_s", f"{{setting}} must be >= 0 s, got {self.wait_subscriber_s}")
        if self.rerun_depth_every < 1:
            raise StreamConfigError("rerun_depth_every", f"{{setting}} must be >= 1, got {self.rerun_depth_every}")
        if not (math.isfinite(self.spin_ms) and self.spin_ms >= 0):
            raise StreamConfigError("spin_ms", f"{{setting}} must be >= 0, got {self.spin_ms}")

