"""A first run's one-time costs: compiling the numba kernels an estimator uses, before its first frame.

numba compiles a kernel on its first call and keeps it in its on-disk cache; a fresh install
(an empty cache) compiles every kernel the first frame needs (docs/benchmarks.md, "Cold start",
has what each costs). :func:`warm_up` runs an estimator once on :func:`warmup_frame`, a drawn
hand that every stage takes (the localiser finds it, the cascade and the PSO run on it), so the
kernels compile (or load from the cache) before the stream starts, whatever the source: a camera
whose first frames have no hand compiles nothing mid-stream. The kernels are typed by the
estimator's own arrays, so what compiles here is exactly what real frames call (tested).
"""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.replay.errors import HhpeError

#: The warm-up frame's camera (NYU's Kinect, 640×480) and the hand's distance, mm.
WARMUP_INTRINSICS = Intrinsics(fx=588.0, fy=588.0, cx=320.0, cy=240.0, width=640, height=480)
WARMUP_DEPTH_MM = 450.0
_PALM_RADIUS_MM = 40.0
_FINGER_LENGTH_MM = 75.0
_FINGER_WIDTH_MM = 17.0
#: The fingers' directions, degrees from straight up (the thumb the first, to the side).
_FINGER_ANGLES_DEG = (-75.0, -30.0, -10.0, 10.0, 30.0)


def warmup_frame() -> tuple[np.ndarray, Intrinsics]:
    """A depth frame (480, 640) uint16 mm of a hand-like shape facing the camera at
    ``WARMUP_DEPTH_MM``: a palm disc and five fingers, nothing behind it (0: no depth)."""
    k = WARMUP_INTRINSICS
    depth = np.zeros(k.shape, dtype=np.uint16)
    px = k.fx / WARMUP_DEPTH_MM   # pixels per mm at the hand's depth
    cu, cv = k.cx, k.cy + 40.0
    z = int(WARMUP_DEPTH_MM)
    cv2.circle(depth, (round(cu), round(cv)), round(_PALM_RADIUS_MM * px), z, thickness=-1)
    for angle in _FINGER_ANGLES_DEG:
        a = math.radians(angle)
        du, dv = math.sin(a), -math.cos(a)
        base = (cu + du * _PALM_RADIUS_MM * 0.8 * px, cv + dv * _PALM_RADIUS_MM * 0.8 * px)
        tip = (base[0] + du * _FINGER_LENGTH_MM * px, base[1] + dv * _FINGER_LENGTH_MM * px)
        cv2.line(depth, (round(base[0]), round(base[1])), (round(tip[0]), round(tip[1])), z - 10,
                 thickness=round(_FINGER_WIDTH_MM * px))
    return depth, k


def warm_up(estimator) -> None:
    """Run ``estimator`` (any callable the stream takes) once on :func:`warmup_frame`: its kernels
    compile or load now. Then its ``reset()``, where it has one: the drawn hand teaches it nothing."""
    depth, k = warmup_frame()
    try:
        estimator(depth, k)
    except HhpeError:   # a variant that refuses the drawn hand has compiled what it reached
        pass
    reset = getattr(estimator, "reset", None)
    if reset is not None:
        reset()


# -- a first run's kernels, compiled by two processes at once ------------------------------------
#
# On a fresh install the stream compiles the localiser's kernels (``hhpe.pipeline.segment``, about
# three quarters of Hier_SA's compile) before the cascade's. Meanwhile a second process (the
# bundled clip's renderer once its first frames are out, the PSO's compiler otherwise) compiles
# the cascade's kernels into numba's cache from the other end, the last one called first
# (:func:`compile_ahead`); the stream, coming to them in call order, loads from the cache what that
# process has done and compiles the rest itself (both compile the kernel they meet on, with its
# callees: hhpe-bench's kernel log, docs/benchmarks.md). The PSO's compiler, which starts beside
# the stream, first compiles the localiser's second kernel while the stream compiles its first.

#: The kernels a hierarchical variant's first frame (AHEAD_VARIANTS) calls after the localiser's,
#: with the types its estimator calls them with, in the reverse of their call order (their
#: callees, ``attention._warp_plane`` and ``attention._pool2``, compile inside them).
#: tests/test_warmup.py checks them against what :func:`warm_up` compiles.
AHEAD = (
    ("hhpe.pipeline.attention", "kinematic_context",
     "(float64[:, :, ::1], float64, float64[:, ::1], float32[:, ::1])"),
    ("hhpe.pipeline.attention", "pyramid",
     "(float32[:, :, :, ::1], float32[:, :, :, ::1], float32[:, :, :, ::1])"),
    ("hhpe.pipeline.attention", "from_attended",
     "(float64[:, :, ::1], float64, float64[:, ::1], float32[:, ::1], float64[:, ::1])"),
    ("hhpe.pipeline.attention", "attend",
     "(float32[:, :, :, ::1], float64, float64[:, ::1], float64, float64, float64[:, :, ::1], "
     "float32[:, :, :, ::1], int64)"),
    ("hhpe.pipeline.segment", "crop_cube",
     "(uint16[:, ::1], float64, float64, float64, float64, float64[::1], float64, float32[:, ::1])"),
)
#: The localiser's second kernel (``segment._choose``, with its callees ``_filled_ratio`` and
#: ``_arm_end`` half the localiser's compile), with the types HandLocator calls it with: what a
#: second process that starts beside the stream compiles first, while the stream compiles the
#: first (``segment._blobs``).
LOCALISER_AHEAD = (
    ("hhpe.pipeline.segment", "_choose",
     "(uint16[:, ::1], float64, float64, float64, float64, float64, float64, int64, float64, int64, float64, "
     "float64, float64, float64, float64, float64, float64, float64, boolean, float64[::1], float64, float64, "
     "float64, int64, int32[:, ::1], int32[:, ::1], int64[:, ::1], float64[:, ::1], int8[::1], float64[::1], "
     "float64[::1])"),
)
#: The variants whose first frame calls the AHEAD kernels (None: the stream's default, one of them).
#: Named rather than found among the estimator's classes: the stream asks before it starts the
#: clip's renderer, and importing the estimator (onnxruntime) would hold the renderer back; the
#: test checks them against the HierSA subclasses.
AHEAD_VARIANTS = ("hier_sa", "hybr_hier_sa")


def ahead_signatures(*, localiser: bool = False) -> list[tuple[object, tuple]]:
    """(dispatcher, argument types) of each AHEAD kernel, in AHEAD's order; with ``localiser``,
    LOCALISER_AHEAD's first."""
    import importlib

    from numba.core import sigutils

    # The types as a tuple, as a call makes them: numba's cache is keyed by them (a signature
    # string given to ``compile`` would be saved under the string, found by no call).
    return [(getattr(importlib.import_module(module), name), tuple(sigutils.normalize_signature(sig)[0]))
            for module, name, sig in (LOCALISER_AHEAD if localiser else ()) + AHEAD]


def compile_ahead(*, localiser: bool = False) -> None:
    """Compile the AHEAD kernels (or load them from numba's cache), in AHEAD's order; with
    ``localiser`` (a process that starts beside the stream, not one that joins it late as the
    clip's renderer does), the localiser's second kernel first."""
    for dispatcher, types in ahead_signatures(localiser=localiser):
        dispatcher.compile(types)


def ahead_for(variant: str | None) -> bool:
    """Whether a stream of ``variant`` (None: the default) calls the AHEAD kernels on its first frame."""
    return variant is None or variant.partition("?")[0] in AHEAD_VARIANTS


# -- a first run of a PSO variant: its kernels compile in a second process -----------------------
#
# The partial PSO and the whole-hand fit (hybr_hier_sa) compile for about a minute of CPU on a
# fresh install, several times what Hier_SA's kernels take. Rather than keep a new user waiting,
# the stream starts with INTERIM_VARIANT, on the same networks, while a second process (``python
# -m hhpe.pipeline.cli.warmup``) compiles the PSO variant into numba's cache; once that process is
# done, the stream loads the cached kernels and goes on with the variant asked for
# (docs/streaming.md, "A first run"). hhpe knows the kernels are compiled from a marker it writes
# after a warm-up, in its cache folder (it never reads numba's own index, which is a pickle).

#: What a stream runs while its PSO variant's kernels compile in a second process.
INTERIM_VARIANT = "hier_sa"
#: The sources of the kernels a PSO variant adds to Hier_SA's (numba recompiles when one changes).
_PSO_SOURCES = (("pipeline", "pso.py"), ("models", "kinematic_fit.py"), ("models", "hand_kernels.py"),
                ("models", "rotation_kernels.py"), ("models", "_numba.py"))


def _needs_pso(variant: str) -> bool:
    from hhpe.pipeline.estimator import ESTIMATORS, HybrHierSA

    cls = ESTIMATORS.get(variant.partition("?")[0])
    return cls is not None and issubclass(cls, HybrHierSA)


def compiled_marker() -> Path:
    """The file that says the PSO variants' kernels are in numba's cache, named by what numba's
    cache depends on: numba's and Python's versions, the cache's place, each source's size and time."""
    import numba

    from hhpe.replay.bundled import cache_root

    h = hashlib.sha256(f"{numba.__version__}|{sys.version}|{os.environ.get('NUMBA_CACHE_DIR', '')}".encode())
    for package, name in _PSO_SOURCES:
        st = os.stat(str(resources.files(f"hhpe.{package}") / name))
        h.update(f"|{package}/{name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return cache_root() / "kernels" / f"pso-{h.hexdigest()[:16]}.ok"


def mark_compiled(variant: str) -> None:
    """After a warm-up of ``variant``: a PSO variant's kernels are in the cache from now on."""
    if _needs_pso(variant):
        path = compiled_marker()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{variant}\n")


def interim_for(variant: str) -> str | None:
    """What a stream of ``variant`` runs until its kernels are compiled: INTERIM_VARIANT for a
    PSO variant whose kernels were never compiled for these sources, else None."""
    return INTERIM_VARIANT if _needs_pso(variant) and not compiled_marker().is_file() else None


def compiling_lock() -> Path:
    """The file a second process holds locked (``fcntl.flock``) while it compiles: one at a time."""
    return compiled_marker().parent / "compiling.lock"


def start_compiling(variant: str, models: str | None, hand: str) -> subprocess.Popen:
    """A second process that compiles ``variant``'s kernels into numba's cache and marks them
    (``python -m hhpe.pipeline.cli.warmup``), at a lower priority than the stream, in a session of
    its own: it outlives a stream that ends first (Ctrl-C included), so the next run has them.
    It exits at once when another such process holds :func:`compiling_lock`."""
    log = compiling_log()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as err:
        return subprocess.Popen([sys.executable, "-m", "hhpe.pipeline.cli.warmup", variant, models or "", hand],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True, preexec_fn=lambda: os.nice(10))


def compiling_log() -> Path:
    """Where the second process writes its messages (stderr)."""
    return compiled_marker().parent / "compiling.log"


def wait_compiled(timeout_s: float) -> bool:
    """Wait until no second process compiles (its lock is free); whether the kernels are marked."""
    import fcntl
    import time

    lock = compiling_lock()
    end = time.monotonic() + timeout_s
    if lock.is_file():
        with open(lock, "a") as f:
            while True:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > end:
                        return False
                    time.sleep(0.2)
    return compiled_marker().is_file()
