"""Writes ``tests/data/realsense_sw.bag``: a ROS 1 ``.bag`` as the RealSense SDK records it, for
tests/test_realsense.py, which imports this module for the expected values.

pyrealsense2 2.57 and later record ROS 2 ``.db3`` only (``rs.recorder`` refuses ``.bag``) but still
play ``.bag``, the format of the RealSense Viewer's recordings and of most files people have; so this
fixture was written once with an SDK that records ROS 1 (pyrealsense2 2.55.1):

    python -m venv /tmp/rs255 && /tmp/rs255/bin/pip install 'pyrealsense2==2.55.1.6486' numpy
    /tmp/rs255/bin/python tests/realsense_bag_fixture.py tests/data/realsense_sw.bag

The frames are :func:`counts` of the numbers in :data:`NUMBERS` (3 and 4 were "dropped"), from a
software device with the depth unit, intrinsics and timestamps below; the test recomputes them.
"""

from __future__ import annotations

import sys

import numpy as np

W, H = 64, 40
FX, FY, PPX, PPY = 441.25, 440.5, 31.75, 19.5
DEPTH_UNITS_M = 0.000125
FPS = 30
NUMBERS = (0, 1, 2, 5, 6)
T0_MS, PERIOD_MS = 1000.0, 33.25


def counts(number: int) -> np.ndarray:
    """The (H, W) uint16 z16 counts of frame ``number``; a few zeros (no depth) included."""
    c = ((np.arange(W * H, dtype=np.int64).reshape(H, W) * 7 + 11 * number) % 60000).astype(np.uint16)
    c[::9, ::5] = 0
    return c


def main(path: str) -> None:
    import pyrealsense2 as rs

    dev = rs.software_device()
    sensor = dev.add_sensor("Stereo Module")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, FX, FY, PPX, PPY
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = rs.stream.depth, 0, 0, W, H, FPS, 2, \
        rs.format.z16
    vs.intrinsics = intr
    profile = sensor.add_video_stream(vs).as_video_stream_profile()
    sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
    recorder = rs.recorder(path, dev)
    recorded = recorder.query_sensors()[0]
    recorded.open(profile)
    queue = rs.frame_queue(len(NUMBERS), keep_frames=True)
    recorded.start(queue)
    for n in NUMBERS:
        f = rs.software_video_frame()
        f.pixels, f.stride, f.bpp = counts(n), W * 2, 2
        f.timestamp, f.domain, f.frame_number = T0_MS + PERIOD_MS * n, rs.timestamp_domain.hardware_clock, n
        f.profile = profile
        sensor.on_video_frame(f)
    for _ in NUMBERS:
        assert queue.try_wait_for_frame(2000)[0]
    recorded.stop()
    recorded.close()
    recorder.pause()
    del recorder, recorded   # the file is complete once the recorder is released


if __name__ == "__main__":
    main(sys.argv[1])
