"""The localiser on real sensor frames: 19 RealSense SR305 frames of a person holding up the right hand.

The frames and their marked palm centres live outside the repository, in ``shared/realdata`` of a
folder above it (``/work/shared`` next to the checkouts in ``/work``); the test is skipped where
there is none.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from hhpe.models.camera import Intrinsics
from hhpe.pipeline.segment import HandLocator

REPO = Path(__file__).resolve().parents[1]
SR305_INTRINSICS = Intrinsics(fx=476.007, fy=476.007, cx=313.683, cy=242.755, width=640, height=480)
#: The README of the data: a localiser that finds the hand puts its centre within this of the mark.
WITHIN_PX = 45.0


def realdata_dir(name: str) -> Path | None:
    """``shared/realdata/<name>`` in the repository's parent folder or one above it; None if absent."""
    for parent in REPO.parents:
        folder = parent / "shared" / "realdata" / name
        if folder.is_dir():
            return folder
    return None


SR305 = realdata_dir("realsense_sr305")
needs_sr305 = pytest.mark.skipif(SR305 is None, reason=f"no shared/realdata/realsense_sr305 above {REPO}")


def sr305_frames() -> list[tuple[str, np.ndarray, tuple[float, float]]]:
    """(frame name, depth mm uint16, marked palm pixel) in stream order, sequence by sequence."""
    marks = json.loads((SR305 / "hand_centres.json").read_text())
    out = []
    for m in marks:
        raw = cv2.imread(str(SR305 / m["frame"]), cv2.IMREAD_UNCHANGED)
        assert raw is not None and raw.dtype == np.uint16, m["frame"]
        out.append((m["frame"], np.rint(raw / 8.0).astype(np.uint16), tuple(m["hand_centre_uv"])))
    return out


def _distances(track: bool) -> dict[str, float]:
    loc = HandLocator()
    dist = {}
    sequence = None
    for name, depth, (mu, mv) in sr305_frames():
        if not track or name.split("/")[0] != sequence:
            loc.reset()
        sequence = name.split("/")[0]
        centre = loc.locate(depth, SR305_INTRINSICS)
        if centre is None:
            dist[name] = float("inf")
            continue
        u, v, _ = SR305_INTRINSICS.project(centre)
        dist[name] = float(np.hypot(u - mu, v - mv))
    return dist


@needs_sr305
@pytest.mark.parametrize("track", [False, True], ids=["each-frame-alone", "as-a-stream"])
def test_the_raised_hand_is_found_in_every_sr305_frame(track):
    # The body's edge (flying pixels, the other arm coming at the camera at the image corner) is
    # nearer than the hand in several frames; the hand is the blob that ends freely.
    dist = _distances(track)
    assert len(dist) == 19
    far = {k: round(d, 1) for k, d in dist.items() if not d <= WITHIN_PX}
    assert not far, f"centres further than {WITHIN_PX} px from the marked palm: {far}"


@needs_sr305
def test_a_folder_of_sr305_pngs_streams_every_frame_with_its_hand(tmp_path):
    """``hhpe-stream --source replay:png:…/20210326-231615?…`` as a user runs it: every frame is
    published to a real ZeroMQ subscriber, each header names the hand (the folder does not say,
    so the stream expects a right hand), and the raised hand is found in every frame."""
    from hhpe.pipeline.client import subscribe
    from hhpe.pipeline.stream import Stream, StreamConfig, run_stream

    k = SR305_INTRINSICS
    uri = (f"replay:png:{SR305 / '20210326-231615'}?unit_mm=0.125&fx={k.fx}&fy={k.fy}&cx={k.cx}&cy={k.cy}")
    endpoint = f"ipc://{tmp_path / 's'}" if len(str(tmp_path)) < 90 else "tcp://127.0.0.1:5599"
    stream = Stream(StreamConfig(source=uri, variant="hier_sa", fast=True, zmq_bind=endpoint, rerun="off",
                                 wait_subscriber_s=20.0))
    with subscribe(endpoint, timeout_s=20.0) as messages:
        summary = run_stream(stream)
        got = [next(messages) for _ in range(11)]
    assert summary["frames_in"] == summary["published"] == 11 and summary["hand"] == "right"
    assert [m.header["frame_index"] for m in got] == list(range(11))
    assert all(m.header["hand"] == "right" for m in got), [m.header.get("hand") for m in got]
    # A hand in every frame (``degraded`` only says a frame went over the latency budget).
    assert all(m.status in ("ok", "degraded") for m in got), [m.status for m in got]
    assert all(np.isfinite(m.joints).all() for m in got)
