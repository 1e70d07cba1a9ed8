"""A first run's one-time costs: the drawn warm-up hand, what warming up compiles, the compile watch."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hhpe.models._numba import kernel, watch_compiles
from hhpe.pipeline.segment import HandLocator
from hhpe.pipeline.warmup import WARMUP_DEPTH_MM, ahead_signatures, warmup_frame


def test_the_drawn_hand_is_found_where_it_was_drawn():
    """The localiser takes the drawn hand, and its centre back-projects to where it was drawn:
    on the optical axis's column, at the palm's depth (the fingers are 10 mm nearer)."""
    depth, k = warmup_frame()
    assert depth.dtype == np.uint16 and depth.shape == (k.height, k.width)
    assert set(np.unique(depth)) == {0, int(WARMUP_DEPTH_MM) - 10, int(WARMUP_DEPTH_MM)}
    centre = HandLocator().locate(depth, k)
    assert centre is not None
    assert abs(centre[0]) < 15.0                       # the fingers fan out almost symmetrically
    assert WARMUP_DEPTH_MM - 12 <= centre[2] <= WARMUP_DEPTH_MM


# A fresh process: its dispatchers hold no compiled signature until it calls them. Warming up on
# the drawn hand must give each kernel every signature real frames then call.
_PROBE = """
import json, sys
from numba.core.registry import CPUDispatcher
from hhpe.models._numba import watch_compiles
from hhpe.pipeline.estimator import ModelSet, create_estimator
from hhpe.pipeline.warmup import warm_up
from hhpe.replay.sources import open_source

def signatures():
    return {f"{name}.{k}": [str(s) for s in obj.signatures] for name, mod in list(sys.modules.items())
            if name.startswith("hhpe") for k, obj in vars(mod).items()
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == name}

src = open_source("replay:nyu")
frames = [src[i] for i in (0, 60, 120)]
out = {}
for variant in sys.argv[1:]:
    est = create_estimator(variant, ModelSet(), hand=src.hand)
    warm_up(est)
    before = signatures()
    with watch_compiles() as compiled:
        statuses = [est(f.depth_mm, f.intrinsics).status for f in frames]
    out[variant] = {"before": before, "after": signatures(), "compiled": [c[0] for c in compiled],
                    "statuses": statuses}
print(json.dumps(out))
"""


@pytest.mark.subprocess
def test_warming_up_compiles_every_kernel_real_frames_call():
    p = subprocess.run([sys.executable, "-c", _PROBE, "hier_sa", "hybr_hier_sa"], capture_output=True, text=True,
                       timeout=1800)
    assert p.returncode == 0, p.stderr
    for variant, r in json.loads(p.stdout.splitlines()[-1]).items():
        assert r["statuses"] == ["ok"] * 3, variant           # the frames went through every stage
        assert r["compiled"] == [], variant
        assert r["after"] == r["before"], variant             # no kernel gained a signature
        warmed = {k for k, sigs in r["before"].items() if sigs}
        assert {"hhpe.pipeline.segment._blobs", "hhpe.pipeline.segment._choose", "hhpe.pipeline.segment.crop_cube",
                "hhpe.pipeline.attention.attend", "hhpe.pipeline.attention.pyramid"} <= warmed, variant
        assert ("hhpe.pipeline.pso.run_layer" in warmed) == (variant == "hybr_hier_sa"), variant
        assert all(len(sigs) == 1 for sigs in r["before"].values() if sigs), variant   # one specialisation each
        for dispatcher, types in ahead_signatures(localiser=True):   # compile_ahead's: the types these calls make
            f = dispatcher.py_func
            assert r["before"][f"{f.__module__}.{f.__name__}"] == [str(types)], (variant, f.__name__)


# A fresh numba cache: compile_ahead (the second process's part of a first run), then the stream's
# warm-up, which must find every kernel after the localiser's in the cache.
_AHEAD_PROBE = """
import json
from hhpe.models._numba import watch_compiles
from hhpe.pipeline.estimator import create_estimator
from hhpe.pipeline.warmup import compile_ahead, warm_up
with watch_compiles() as ahead:
    compile_ahead(localiser=True)
with watch_compiles() as compiled:
    warm_up(create_estimator("hier_sa"))
print(json.dumps({"ahead": [c[0] for c in ahead], "hier_sa": [c[0] for c in compiled]}))
"""


@pytest.mark.subprocess
def test_after_compile_ahead_a_warm_up_compiles_only_the_localisers_first_kernel(tmp_path):
    """AHEAD and LOCALISER_AHEAD name the kernels with the types the estimator calls them with:
    once compile_ahead(localiser=True) has put them in an empty cache, warming up Hier_SA compiles
    the localiser's first kernel (``_blobs`` and its callee) and nothing else (that the PSO
    variant calls them with the same types: test_warming_up_compiles_every_kernel_real_frames_call)."""
    from hhpe.pipeline.warmup import AHEAD, LOCALISER_AHEAD

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    p = subprocess.run([sys.executable, "-c", _AHEAD_PROBE], capture_output=True, text=True, timeout=1800, env=env)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.splitlines()[-1])
    named = {f"{m}.{n}" for m, n, _ in LOCALISER_AHEAD + AHEAD}
    callees = {"hhpe.pipeline.segment._filled_ratio", "hhpe.pipeline.segment._arm_end",
               "hhpe.pipeline.attention._warp_plane", "hhpe.pipeline.attention._pool2"}
    assert named <= set(r["ahead"]) <= named | callees
    assert r["ahead"][:3] == ["hhpe.pipeline.segment._filled_ratio", "hhpe.pipeline.segment._arm_end",
                              "hhpe.pipeline.segment._choose"]   # the localiser's second kernel first
    assert sorted(r["hier_sa"]) == ["hhpe.pipeline.segment._blobs", "hhpe.pipeline.segment._solid_order"]


def test_the_ahead_variants_are_the_cascades():
    """compile_ahead runs for the variants built on Hier_SA's cascade (the default among them)."""
    from hhpe.pipeline.config import DEFAULT_VARIANT
    from hhpe.pipeline.estimator import ESTIMATORS, HierSA
    from hhpe.pipeline.warmup import AHEAD_VARIANTS, ahead_for

    assert set(AHEAD_VARIANTS) == {name for name, cls in ESTIMATORS.items() if issubclass(cls, HierSA)}
    assert ahead_for(None) and ahead_for(DEFAULT_VARIANT)
    assert ahead_for("hybr_hier_sa?crops=cnn") and not ahead_for("holi")


def test_the_compile_watch_tells_once_and_only_of_real_compilations():
    @kernel(cache=False)
    def twice(x):
        return 2 * x

    told = []
    with watch_compiles(on_first=told.append, prefix=__name__) as compiled:
        assert twice(2) == 4
        assert twice(3) == 6           # compiled already: nothing to tell
        assert twice(1.5) == 3.0       # a second signature compiles, but the user was told once
    assert told == [f"{__name__}.{twice.py_func.__qualname__}"]
    assert [c[0] for c in compiled] == told * 2 and all(wall > 0 and cpu > 0 for _, wall, cpu in compiled)
    with watch_compiles(on_first=told.append, prefix=__name__) as compiled:
        assert twice(4) == 8
    assert compiled == [] and len(told) == 1


@pytest.mark.subprocess
def test_a_first_run_of_the_pso_variant_starts_as_hier_sa_and_goes_on_with_it_once_compiled(tmp_path):
    """A cache where the PSO's kernels were never marked (a fresh install's): the stream's first
    poses come from the interim variant while a second process compiles (here: loads them from
    numba's cache, which the session filled), then from hybr_hier_sa; the summary counts the
    interim frames, the wire says which variant made each pose, and the kernels are marked for
    the next run."""
    import zmq

    from hhpe.pipeline.warmup import INTERIM_VARIANT, compiled_marker
    from hhpe.pipeline.wire import decode

    env = {**os.environ, "HHPE_CACHE_DIR": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    ep = f"ipc://{tmp_path}/s.sock"
    proc = subprocess.Popen([sys.executable, "-c", "from hhpe.pipeline.cli.stream import stream_main; "
                             "raise SystemExit(stream_main())", "--source", "synthetic:nyu-test?frames=30", "--loop",
                             "--frames", "100000", "--fast", "--rerun", "off", "--zmq-bind", ep,
                             "--wait-subscriber", "60", "--summary-json", str(tmp_path / "s.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"hhpe.joints")
    sub.setsockopt(zmq.RCVTIMEO, 500)
    sub.connect(ep)
    variants = []
    deadline = time.monotonic() + 240
    try:
        # Until 20 poses of the PSO variant came (the second process runs at a lower priority,
        # so on a busy machine it takes a while), then Ctrl-C.
        while variants.count("hybr_hier_sa") < 20 and time.monotonic() < deadline and proc.poll() is None:
            try:
                variants.append(decode(sub.recv_multipart()).header["variant"])
            except zmq.Again:
                pass
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close(0)
        ctx.term()
    assert proc.returncode == 130, err      # Ctrl-C's
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["variant"] == "hybr_hier_sa" and s["interim_variant"] == INTERIM_VARIANT
    assert 0 < s["interim_frames"] < s["published"], s
    assert "poses come from hier_sa" in err and "kernels are compiled" in err
    assert variants and variants[0] == INTERIM_VARIANT and variants[-1] == "hybr_hier_sa"
    first = variants.index("hybr_hier_sa")
    assert set(variants[first:]) == {"hybr_hier_sa"}         # no way back once switched
    os.environ["HHPE_CACHE_DIR"], old = str(tmp_path / "cache"), os.environ["HHPE_CACHE_DIR"]
    try:
        assert compiled_marker().is_file()
    finally:
        os.environ["HHPE_CACHE_DIR"] = old
