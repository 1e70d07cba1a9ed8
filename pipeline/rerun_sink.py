"""The Rerun sink: logs depth, point cloud, skeleton, latency and accuracy per frame.

``--rerun`` choices (:func:`open_rerun`):

- ``spawn`` or ``spawn:PORT``: start a Rerun viewer on this machine, listening on
  127.0.0.1:PORT (default 9876), or use the one already listening there, and stream to it; an
  error at once without a display, and within seconds if the viewer cannot start.
- ``serve`` or ``serve:PORT``: serve the recording over gRPC on 127.0.0.1 (default port 9876);
  open it with ``rerun --connect rerun+http://127.0.0.1:PORT/proxy``.
- ``save:PATH``: write an .rrd file (``rerun PATH`` opens it).
- ``connect`` or ``connect:URL``: stream to a viewer that is already running (default
  ``rerun+http://127.0.0.1:9876/proxy``). If nothing listens there, the stream goes on without
  Rerun (a warning says so): Rerun's own client would block 5 s on connect and again at exit.
- ``off``: no Rerun.

:func:`default_rerun_spec` picks ``spawn`` when a display exists and a file otherwise.

Entity tree (world units are metres: the depth image has ``meter=1000``; the hand entities
sit under a static ``Transform3D(scale=0.001)`` so their values stay in mm):

    world                       ViewCoordinates.RDF (static); AnnotationContext: the hand
                                skeleton (class 0, keypoints = hhpe.models.hand.JOINT_NAMES,
                                connections = BONES) (static)
    world/camera                Pinhole of the depth image, camera_xyz RDF (static while the
                                intrinsics stay the same)
    world/camera/depth          DepthImage, uint16 mm, meter=1000
    world/camera/joints         Points2D (u, v) px of the joints, keypoint ids: the 2D skeleton
    world/hand                  Transform3D(scale=0.001) (static)
    world/hand/joints           Points3D, mm, camera frame, keypoint ids: the 3D skeleton
    world/hand/points           Points3D, mm: the hand's point cloud
    latency/<stage>             Scalars, ms (one series per stage, "total" included)
    pso/<name>                  Scalars: PSO energy
    accuracy/error_mm           Scalars: mean joint error against ground truth, mm
    status                      TextLog when the frame status changes (and device messages)

Timelines: ``frame`` (the source's frame index) and ``capture_time`` (the capture timestamp).
Joints or points that a frame does not have are cleared, so a stale skeleton never lingers.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from hhpe.models.camera import Intrinsics
from hhpe.models.hand import BONES, JOINT_NAMES
from hhpe.replay.errors import HhpeError

DEFAULT_GRPC_PORT = 9876
DEFAULT_CONNECT_URL = f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
#: How long to wait for a TCP connection to a ``connect:`` viewer before giving up on it, s.
CONNECT_PROBE_S = 0.5
#: How long ``spawn`` waits for the new viewer to listen, s.
SPAWN_WAIT_S = 10.0
#: How long a spawned viewer must stay up after it starts listening before we connect, s.
SPAWN_GRACE_S = 0.5
#: How long close() waits for data to reach its sink, s.
FLUSH_TIMEOUT_S = 2.0
HAND_CLASS_ID = 0

WORLD = "world"
CAMERA = "world/camera"
DEPTH = "world/camera/depth"
JOINTS_2D = "world/camera/joints"
HAND = "world/hand"
JOINTS_3D = "world/hand/joints"
POINTS = "world/hand/points"
LATENCY = "latency"
PSO = "pso"
ERROR = "accuracy/error_mm"
STATUS = "status"


class RerunSinkError(HhpeError):
    """A malformed ``--rerun`` value, or a Rerun target that cannot be opened."""


@dataclass(frozen=True)
class RerunTarget:
    """A parsed ``--rerun`` value: ``kind`` is spawn, serve, save, connect or off."""

    kind: str
    path: Path | None = None
    port: int | None = None
    url: str | None = None

    def describe(self) -> str:
        """Where the data goes, in words, for the user."""
        if self.kind == "save":
            return f"Rerun: writing {self.path} (open it with: rerun {self.path})"
        if self.kind == "serve":
            return (f"Rerun: serving on 127.0.0.1:{self.port} "
                    f"(open it with: rerun --connect rerun+http://127.0.0.1:{self.port}/proxy)")
        if self.kind == "connect":
            return f"Rerun: streaming to the viewer at {self.url}"
        if self.kind == "spawn":
            return f"Rerun: streaming to the viewer on 127.0.0.1:{self.port}"
        return "Rerun: off"


def parse_rerun_spec(spec: str) -> RerunTarget:
    """``spawn[:PORT] | serve[:PORT] | save:PATH | connect[:URL] | off`` → :class:`RerunTarget`.

    Raises :class:`RerunSinkError` for anything else.
    """
    kind, sep, arg = spec.partition(":")
    if kind == "off" and not sep:
        return RerunTarget(kind)
    if kind == "save":
        if not arg:
            raise RerunSinkError(f"--rerun {spec}: give the file as save:PATH")
        return RerunTarget("save", path=Path(arg))
    if kind in ("serve", "spawn"):
        if not sep:
            return RerunTarget(kind, port=DEFAULT_GRPC_PORT)
        if not arg.isdigit() or not 0 < int(arg) < 65536:
            raise RerunSinkError(f"--rerun {spec}: the port must be 1..65535")
        return RerunTarget(kind, port=int(arg))
    if kind == "connect":
        url = arg or DEFAULT_CONNECT_URL
        parsed = urlparse(url)
        if parsed.scheme not in ("rerun", "rerun+http", "rerun+https", "http", "https") or not parsed.hostname:
            raise RerunSinkError(f"--rerun {spec}: expected connect:rerun+http://HOST:PORT/proxy")
        return RerunTarget("connect", url=url)
    raise RerunSinkError(f"--rerun {spec!r}: expected spawn[:PORT], serve[:PORT], save:PATH, connect[:URL] or off")


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """True when a graphical display is available ($DISPLAY or $WAYLAND_DISPLAY)."""
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def default_rerun_spec(env: Mapping[str, str] | None = None, *, directory: str | Path = ".",
                       stem: str = "hhpe") -> str:
    """The ``--rerun`` default: ``spawn`` with a display, else ``save:DIR/STEM-YYYYmmdd-HHMMSS.rrd``
    (in the current directory unless ``directory`` says otherwise)."""
    if has_display(env):
        return "spawn"
    return f"save:{Path(directory) / time.strftime(f'{stem}-%Y%m%d-%H%M%S.rrd')}"


def _reachable(url: str, timeout_s: float) -> bool:
    parsed = urlparse(url)
    port = parsed.port or DEFAULT_GRPC_PORT
    try:
        with socket.create_connection((parsed.hostname, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def annotation_context() -> Any:
    """The hand skeleton as a Rerun ``AnnotationContext`` (class 0; keypoints = our joints)."""
    import rerun as rr

    return rr.AnnotationContext([rr.ClassDescription(
        info=rr.AnnotationInfo(id=HAND_CLASS_ID, label="hand"),
        keypoint_annotations=[rr.AnnotationInfo(id=k, label=name) for k, name in enumerate(JOINT_NAMES)],
        keypoint_connections=list(BONES),
    )])


def default_blueprint() -> Any:
    """3D view of the world, the depth view with the 2D joints, and the latency plots."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=WORLD, name="3D"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=CAMERA, name="depth"),
                rrb.TimeSeriesView(origin=LATENCY, name="latency (ms)"),
                rrb.TimeSeriesView(origin="accuracy", name="error (mm)"),
                rrb.TimeSeriesView(origin=PSO, name="PSO energy"),
                row_shares=[3, 2, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunSink:
    """Logs frames to a Rerun recording stream (see the module docstring for what and where).

    Args:
        recording: an open ``rr.RecordingStream`` whose sinks are already set.
        target: what it is connected to (for :meth:`describe`).
        depth_every: log the depth image every N-th frame (it is the costly part); 1 = every frame.

    Use from one thread. Raises nothing while logging; :meth:`close` bounds its wait.
    """

    def __init__(self, recording: Any, *, target: RerunTarget, depth_every: int = 1) -> None:
        import rerun as rr

        if depth_every < 1:
            raise ValueError(f"depth_every must be >= 1, got {depth_every}")
        self._rr = rr
        self.rec = recording
        self.target = target
        self.depth_every = depth_every
        self.frames_logged = 0
        self._intrinsics: Intrinsics | None = None
        self._last_status: str | None = None
        self._series: set[str] = set()
        self._had_joints = False
        self._had_points = False
        self._closed = False
        self.rec.log(WORLD, rr.ViewCoordinates.RDF, static=True)
        self.rec.log(WORLD, annotation_context(), static=True)
        self.rec.log(HAND, rr.Transform3D(scale=0.001), static=True)

    def describe(self) -> str:
        return self.target.describe()

    def _log_pinhole(self, k: Intrinsics) -> None:
        # Static: logged once, and again only when the intrinsics change (the new one replaces it).
        self.rec.log(CAMERA, self._rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy],
                                              width=k.width, height=k.height,
                                              camera_xyz=self._rr.ViewCoordinates.RDF), static=True)
        self._intrinsics = k

    def _log_series(self, entity: str, name: str, value: float) -> None:
        if entity not in self._series:
            self.rec.log(entity, self._rr.SeriesLines(names=name), static=True)
            self._series.add(entity)
        self.rec.log(entity, self._rr.Scalars(value))

    def log_frame(self, *, frame_index: int, capture_ns: int, depth_mm: np.ndarray | None, intrinsics: Intrinsics,
                  joints_mm: np.ndarray | None, status: str, latency_ms: Mapping[str, float],
                  points_mm: np.ndarray | None = None, pso_energy: Mapping[str, float] | None = None,
                  error_mm: float | None = None) -> None:
        """Log one frame.

        Args:
            frame_index: the ``frame`` timeline value.
            capture_ns: capture time, ns (the ``capture_time`` timeline, as nanoseconds since the epoch
                of the source's clock).
            depth_mm: (H, W) uint16 depth, mm; None to skip the image this frame.
            intrinsics: pinhole intrinsics of ``depth_mm``.
            joints_mm: (21, 3) joints, mm, camera frame (NaN rows are not drawn); None: no hand.
            status: ``ok``, ``degraded`` or ``no_hand`` (logged to ``status`` when it changes).
            latency_ms: stage → ms (``total`` included).
            points_mm: (N, 3) the hand's point cloud, mm, camera frame.
            pso_energy: name → PSO energy (e.g. per layer).
            error_mm: mean joint error against ground truth, mm.
        """
        rr = self._rr
        rec = self.rec
        rec.set_time("frame", sequence=int(frame_index))
        rec.set_time("capture_time", timestamp=np.datetime64(int(capture_ns), "ns"))
        if intrinsics != self._intrinsics:
            self._log_pinhole(intrinsics)
        if depth_mm is not None and self.frames_logged % self.depth_every == 0:
            rec.log(DEPTH, rr.DepthImage(depth_mm, meter=1000.0))
        self._log_joints(joints_mm, intrinsics)
        if points_mm is not None and len(points_mm):
            rec.log(POINTS, rr.Points3D(np.asarray(points_mm, dtype=np.float32).reshape(-1, 3), radii=1.0))
            self._had_points = True
        elif self._had_points:
            rec.log(POINTS, rr.Clear(recursive=False))
            self._had_points = False
        for stage, ms in latency_ms.items():
            self._log_series(f"{LATENCY}/{stage}", stage, float(ms))
        for name, energy in (pso_energy or {}).items():
            self._log_series(f"{PSO}/{name}", name, float(energy))
        if error_mm is not None and math.isfinite(error_mm):
            self._log_series(ERROR, "error (mm)", float(error_mm))
        if status != self._last_status:
            rec.log(STATUS, rr.TextLog(f"status: {status}", level="INFO" if status == "ok" else "WARN"))
            self._last_status = status
        self.frames_logged += 1

    def _log_joints(self, joints_mm: np.ndarray | None, intrinsics: Intrinsics) -> None:
        rr = self._rr
        if joints_mm is None:
            if self._had_joints:
                self.rec.log(JOINTS_3D, rr.Clear(recursive=False))
                self.rec.log(JOINTS_2D, rr.Clear(recursive=False))
                self._had_joints = False
            return
        joints = np.asarray(joints_mm, dtype=np.float32)
        valid = np.isfinite(joints).all(axis=1)
        ids = np.flatnonzero(valid)
        self.rec.log(JOINTS_3D, rr.Points3D(joints[valid], class_ids=HAND_CLASS_ID, keypoint_ids=ids, radii=4.0))
        uv = intrinsics.project(joints[valid])[:, :2]
        self.rec.log(JOINTS_2D, rr.Points2D(uv, class_ids=HAND_CLASS_ID, keypoint_ids=ids, radii=3.0))
        self._had_joints = True

    def log_message(self, text: str, *, level: str = "INFO") -> None:
        """A line on the ``status`` log (device reconnects and the like), at the current time."""
        self.rec.log(STATUS, self._rr.TextLog(text, level=level))

    def close(self) -> None:
        """Flush (waiting at most ``FLUSH_TIMEOUT_S``) and disconnect. Idempotent; never raises for
        a viewer that went away."""
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as e:  # the viewer went away mid-stream: what it did not get is lost
            warnings.warn(f"Rerun: could not deliver everything ({e})", RuntimeWarning, stacklevel=2)
        self.rec.disconnect()

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_rerun(spec: str, *, app_id: str = "hhpe", recording_id: str | None = None,
               depth_every: int = 1) -> RerunSink | None:
    """Open the Rerun sink that ``--rerun SPEC`` asks for (see the module docstring).

    Returns:
        A :class:`RerunSink`, or None for ``off`` and for a ``connect:`` viewer that nobody runs
        (a :class:`RuntimeWarning` says so).

    Raises:
        RerunSinkError: a malformed spec, a ``save:`` file in a directory that does not exist,
            a ``serve`` port that cannot be bound, or a viewer that cannot be spawned.
    """
    target = parse_rerun_spec(spec)
    if target.kind == "off":
        return None
    if target.kind == "connect" and not _reachable(target.url, CONNECT_PROBE_S):
        warnings.warn(f"Rerun: nothing listens at {target.url}; going on without Rerun "
                      f"(start a viewer with `rerun` first)", RuntimeWarning, stacklevel=2)
        return None
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    blueprint = default_blueprint()
    try:
        if target.kind == "save":
            if not target.path.parent.is_dir():
                raise RerunSinkError(f"--rerun {spec}: directory {target.path.parent} does not exist")
            rec.save(target.path, default_blueprint=blueprint)
        elif target.kind == "serve":
            _check_port_free(target.port, spec)
            rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=target.port), default_blueprint=blueprint)
        elif target.kind == "connect":
            rec.connect_grpc(target.url, default_blueprint=blueprint)
        else:
            _spawn_viewer(rec, blueprint, spec, target.port)
    except (RuntimeError, OSError) as e:
        raise RerunSinkError(f"--rerun {spec}: {e}") from None
    return RerunSink(rec, target=target, depth_every=depth_every)


def _spawn_viewer(rec: Any, blueprint: Any, spec: str, port: int) -> None:
    """Start a viewer bound to 127.0.0.1 (``rr.spawn``'s viewer listens on all interfaces) unless
    one already listens, and connect once it does: connecting first would block for seconds, and
    again at exit, when the viewer cannot start (no display). The viewer is the user's: it is
    started in its own session and outlives the stream."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if not _reachable(url, CONNECT_PROBE_S):
        if not has_display():
            raise RerunSinkError(f"--rerun {spec}: no display ($DISPLAY / $WAYLAND_DISPLAY) for a viewer; "
                                 f"use --rerun save:PATH or serve")
        _check_port_free(port, spec)
        try:
            viewer = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port", str(port)],
                                      stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as e:
            raise RerunSinkError(f"--rerun {spec}: cannot start the Rerun viewer ({e})") from None
        deadline = time.monotonic() + SPAWN_WAIT_S
        while not _reachable(url, CONNECT_PROBE_S):
            if viewer.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        # The viewer listens before it opens its window: one that cannot open it exits right after.
        time.sleep(SPAWN_GRACE_S)
        if viewer.poll() is not None or not _reachable(url, CONNECT_PROBE_S):
            raise RerunSinkError(f"--rerun {spec}: the Rerun viewer did not start (can it open a window?); "
                                 f"use --rerun save:PATH instead")
    rec.connect_grpc(url, default_blueprint=blueprint)


def _check_port_free(port: int, spec: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            raise RerunSinkError(f"--rerun {spec}: port {port} on 127.0.0.1 is taken ({e.strerror})") from None
