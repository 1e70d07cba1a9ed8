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

What a person inspecting hand tracking sees (:func:`default_blueprint`, checked by opening a
recording in the viewer; docs/rerun.md has a screenshot and how to take one):

- **hand (3D)**: the hand's cube and nothing else: the estimated skeleton (bones as thick lines,
  one colour per finger, the colours of :mod:`hhpe.pipeline.overlay`), the hand's own points
  inside the cube, the ground truth as a thin white skeleton when the frames have labels. The
  view shows only these and the cube's dim edges, so the viewer frames the cube (and keeps
  framing it as the hand moves, until you move the eye). The whole depth cloud is there but
  hidden (tick it in the blueprint panel). Joint names are not drawn; each joint's keypoint id
  is named by the annotation context, for the viewer's hover and selection.
- **depth (2D)**: the depth image, in grey around the hand's depth, with the 2D skeleton over it.
- **latency**: ``total`` against its budget; a second plot splits ``total`` into its stages.
- **PSO energy** and **error (mm)** against ground truth; the **status** log.

Entity tree (world units are metres: the depth image has ``meter=1000``; the hand entities
sit under a static ``Transform3D(scale=0.001)`` so their values stay in mm):

    world                       ViewCoordinates.RDF (static); AnnotationContext: class 0 "hand",
                                keypoints = hhpe.models.hand.JOINT_NAMES (static)
    world/camera                Pinhole of the depth image, camera_xyz RDF (static while the
                                intrinsics stay the same)
    world/camera/depth          DepthImage, uint16 mm, meter=1000, grey over the hand's depth
    world/camera/bones          LineStrips2D, px: the estimated bones, one colour per finger
    world/camera/joints         Points2D (u, v) px of the joints, keypoint ids
    world/camera/truth          LineStrips2D, px: the true bones (frames with labels)
    world/hand                  Transform3D(scale=0.001) (static)
    world/hand/bones            LineStrips3D, mm, camera frame: the estimated bones (BONES order,
                                those with both joints), one colour per finger
    world/hand/joints           Points3D, mm, camera frame, keypoint ids
    world/hand/truth            LineStrips3D, mm: the true bones (frames with labels)
    world/hand/points           Points3D, mm: the hand's point cloud (inside its cube)
    world/hand/cube             Boxes3D, mm: the cube the estimator crops around the hand
    latency/total               Scalars, ms: frame hand-over to ZeroMQ
    latency/budget              Scalars, ms: the end-to-end budget
    latency/stages              Scalars, ms, one series per group of ``STAGE_GROUPS`` and
                                ``other`` (the rest of ``total``): they add up to ``total``
    pso/energy                  Scalars: the PSO energy of each layer (``PSO_SERIES``; a gap
                                where a frame has none)
    accuracy/error_mm           Scalars: mean joint error against ground truth, mm
    status                      TextLog when the frame status changes (and device messages)

Timelines: ``frame`` (the source's frame index) and ``capture_time`` (the capture timestamp).
What a frame does not have (no hand, no labels) is cleared, so a stale skeleton never lingers.
Style (colours, widths, series names, the depth colormap) is logged once, statically, or with
the data where it varies (the colour of each bone), so a recording reads the same in a viewer
without the blueprint; per frame there are no strings.
"""

from __future__ import annotations

import fnmatch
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
from hhpe.models.hand import BONES, JOINT_FINGER, JOINT_NAMES, N_LAYERS
from hhpe.pipeline.overlay import DEPTH_RANGE_MM, FINGER_BGR, TRUTH_BGR, joint_pixels
from hhpe.replay.errors import SettingError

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
BONES_2D = "world/camera/bones"
JOINTS_2D = "world/camera/joints"
TRUTH_2D = "world/camera/truth"
HAND = "world/hand"
BONES_3D = "world/hand/bones"
JOINTS_3D = "world/hand/joints"
TRUTH_3D = "world/hand/truth"
POINTS = "world/hand/points"
CUBE = "world/hand/cube"
LATENCY = "latency"
TOTAL = "latency/total"
BUDGET = "latency/budget"
STAGES = "latency/stages"
PSO = "pso"
PSO_ENERGY = "pso/energy"
ERROR = "accuracy/error_mm"
STATUS = "status"

#: The per-stage latency plot: each series is the sum of the ``latency_ms`` stages that match its
#: fnmatch patterns (0 for a stage a frame did not run); ``other`` is what ``total`` holds besides
#: (the estimator's own overhead, hand-offs), so the series add up to ``total``.
STAGE_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("wait", ("wait",)),
    ("mirror", ("mirror",)),
    ("segment", ("segment",)),
    ("crops", ("crops", "layer*.crops")),
    ("networks", ("layer*.onnx",)),
    ("pso", ("pso", "fit")),
    ("smooth", ("smooth",)),
)
STAGE_SERIES: tuple[str, ...] = (*(name for name, _ in STAGE_GROUPS), "other")
#: The PSO energy series: the names the stream gives each layer's energy.
PSO_SERIES: tuple[str, ...] = tuple(f"layer{layer}" for layer in range(N_LAYERS))
#: Series colours, RGB: distinct on the viewer's dark plot background (Tableau 10).
STAGE_RGB: tuple[tuple[int, int, int], ...] = (
    (186, 176, 172), (176, 122, 161), (78, 121, 167), (118, 183, 178),
    (242, 142, 43), (225, 87, 89), (237, 201, 72), (156, 117, 95),
)
TOTAL_RGB = (78, 160, 255)
BUDGET_RGB = (225, 60, 60)
PSO_RGB = STAGE_RGB[2:6]          # layer 0..3
ERROR_RGB = (242, 142, 43)


def rgba32(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB → (...,) uint32 0xRRGGBBAA, opaque: what Rerun stores. Given triplets,
    Rerun packs them on every log, a large part of what logging a skeleton costs."""
    c = np.asarray(rgb, dtype=np.uint32)
    return (c[..., 0] << 24) | (c[..., 1] << 16) | (c[..., 2] << 8) | np.uint32(0xFF)


#: Colour of each finger (0 the wrist, 1..5 thumb..pinky), RGB: the overlay pictures' colours.
FINGER_RGB = np.array(FINGER_BGR, dtype=np.uint8)[:, ::-1]
TRUTH_RGB = tuple(TRUTH_BGR[::-1])
_BONE_INDEX = np.array(BONES, dtype=np.int64)              # (20, 2) parent, child
#: Colour of each joint and of each bone (its finger's; the wrist's for the wrist), as :func:`rgba32`.
JOINT_RGBA = rgba32(FINGER_RGB[JOINT_FINGER])
BONE_RGBA = rgba32(FINGER_RGB[JOINT_FINGER[_BONE_INDEX[:, 1]]])
#: Radii on screen (UI points, whatever the zoom): bones thick enough to see over the points.
BONE_RADIUS_UI = 2.5
JOINT_RADIUS_UI = 4.0
TRUTH_RADIUS_UI = 1.0
POINT_RADIUS_UI = 1.2
CUBE_RADIUS_UI = 0.5
POINT_RGB = (150, 150, 150)
CUBE_RGB = (75, 75, 75)          # dim: its near edges cross the 3D view
#: Grey, so the fingers' colours stand out; its range is the hand's depth ± DEPTH_RANGE_MM.
DEPTH_COLORMAP = "Grayscale"


class RerunSinkError(SettingError):
    """A malformed Rerun target (the ``rerun`` setting), or one that cannot be opened."""

    def __init__(self, message: str) -> None:
        super().__init__("rerun", message)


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
            raise RerunSinkError(f"{{setting}} {spec}: give the file as save:PATH")
        return RerunTarget("save", path=Path(arg))
    if kind in ("serve", "spawn"):
        if not sep:
            return RerunTarget(kind, port=DEFAULT_GRPC_PORT)
        if not arg.isdigit() or not 0 < int(arg) < 65536:
            raise RerunSinkError(f"{{setting}} {spec}: the port must be 1..65535")
        return RerunTarget(kind, port=int(arg))
    if kind == "connect":
        url = arg or DEFAULT_CONNECT_URL
        parsed = urlparse(url)
        if parsed.scheme not in ("rerun", "rerun+http", "rerun+https", "http", "https") or not parsed.hostname:
            raise RerunSinkError(f"{{setting}} {spec}: expected connect:rerun+http://HOST:PORT/proxy")
        return RerunTarget("connect", url=url)
    raise RerunSinkError(f"{{setting}} {spec!r}: expected spawn[:PORT], serve[:PORT], save:PATH, connect[:URL] or off")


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
    """The hand as a Rerun ``AnnotationContext``: class 0 with our joints as keypoints, so hovering
    over a joint names it. No keypoint connections: the bones are logged themselves
    (``BONES_3D``), thick and coloured per finger, and connections would draw them again, thin."""
    import rerun as rr

    return rr.AnnotationContext([rr.ClassDescription(
        info=rr.AnnotationInfo(id=HAND_CLASS_ID, label="hand"),
        keypoint_annotations=[rr.AnnotationInfo(id=k, label=name) for k, name in enumerate(JOINT_NAMES)],
    )])


def default_blueprint() -> Any:
    """The layout of the module docstring: the hand in 3D and over the depth image on top; the two
    latency plots, the error and PSO energy, and the status log below."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(
                    origin=WORLD, name="hand (3D)",
                    # The 2D entities would be drawn on the camera's image plane, far from the hand.
                    contents=["+ /world/**", f"- /{CAMERA}/**", f"+ /{DEPTH}"],
                    # Off until ticked: the whole cloud buries the hand in its own points. The cube
                    # stays: the viewer frames what is visible, and the cube keeps the fingertips in.
                    overrides={DEPTH: rrb.EntityBehavior(visible=False)},
                    line_grid=rrb.LineGrid3D(visible=False)),
                rrb.Spatial2DView(origin=CAMERA, name="depth"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=LATENCY, contents=[f"+ /{TOTAL}", f"+ /{BUDGET}"],
                                   name="latency: total vs budget (ms)", plot_legend=rrb.Corner2D.LeftTop),
                rrb.TimeSeriesView(origin=STAGES, name="latency per stage (ms)", plot_legend=rrb.Corner2D.LeftTop),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="accuracy", name="error (mm)", plot_legend=rrb.PlotLegend(visible=False)),
                    rrb.TimeSeriesView(origin=PSO, name="PSO energy", plot_legend=rrb.Corner2D.LeftBottom),
                ),
                rrb.TextLogView(origin=STATUS, name="status", columns=rrb.TextLogColumns(
                    text_log_columns=[rrb.encodings.TextLogColumn(kind, visible=kind != "EntityPath")
                                      for kind in ("LogLevel", "Body", "EntityPath")])),
                column_shares=[3, 3, 2, 2],
            ),
            row_shares=[3, 2],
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
        self._shown: set[str] = set()          # entities holding data now (cleared when a frame has none)
        self._stage_group: dict[str, int | None] = {}
        self._closed = False
        rec = self.rec
        rec.log(WORLD, rr.ViewCoordinates.RDF, static=True)
        rec.log(WORLD, annotation_context(), static=True)
        rec.log(HAND, rr.Transform3D(scale=0.001), static=True)
        # What does not change from frame to frame, once. (Static components win over temporal ones
        # of the same name, so none of these is ever logged per frame.)
        bone, joint, truth = (rr.Radius.ui_points(r) for r in (BONE_RADIUS_UI, JOINT_RADIUS_UI, TRUTH_RADIUS_UI))
        for entity, style in (
                (DEPTH, rr.DepthImage.from_fields(meter=1000.0, colormap=DEPTH_COLORMAP)),
                (BONES_3D, rr.LineStrips3D.from_fields(radii=bone)),
                (JOINTS_3D, rr.Points3D.from_fields(radii=joint, class_ids=HAND_CLASS_ID, show_labels=False)),
                (TRUTH_3D, rr.LineStrips3D.from_fields(radii=truth, colors=TRUTH_RGB)),
                (BONES_2D, rr.LineStrips2D.from_fields(radii=bone, draw_order=20.0)),
                (JOINTS_2D, rr.Points2D.from_fields(radii=joint, class_ids=HAND_CLASS_ID, show_labels=False,
                                                    draw_order=30.0)),
                (TRUTH_2D, rr.LineStrips2D.from_fields(radii=truth, colors=TRUTH_RGB, draw_order=10.0)),
                (POINTS, rr.Points3D.from_fields(radii=rr.Radius.ui_points(POINT_RADIUS_UI), colors=POINT_RGB)),
                (CUBE, rr.Boxes3D.from_fields(colors=CUBE_RGB, radii=rr.Radius.ui_points(CUBE_RADIUS_UI))),
                (TOTAL, rr.SeriesLines(names="total", colors=TOTAL_RGB, widths=2.0)),
                (BUDGET, rr.SeriesLines(names="budget", colors=BUDGET_RGB, widths=1.5)),
                (STAGES, rr.SeriesLines(names=list(STAGE_SERIES), colors=list(STAGE_RGB),
                                        widths=[1.5] * len(STAGE_SERIES))),
                (PSO_ENERGY, rr.SeriesLines(names=list(PSO_SERIES), colors=list(PSO_RGB),
                                            widths=[1.5] * len(PSO_SERIES))),
                (ERROR, rr.SeriesLines(names="error (mm)", colors=ERROR_RGB, widths=1.5))):
            rec.log(entity, style, static=True)

    def describe(self) -> str:
        return self.target.describe()

    def _log_pinhole(self, k: Intrinsics) -> None:
        # Static: logged once, and again only when the intrinsics change (the new one replaces it).
        self.rec.log(CAMERA, self._rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy],
                                              width=k.width, height=k.height,
                                              camera_xyz=self._rr.ViewCoordinates.RDF), static=True)
        self._intrinsics = k

    def _show(self, entity: str, archetype: Any | None) -> None:
        """Log ``archetype`` to ``entity``, or clear what it shows (once) when None."""
        if archetype is not None:
            self.rec.log(entity, archetype)
            self._shown.add(entity)
        elif entity in self._shown:
            self.rec.log(entity, self._rr.Clear(recursive=False))
            self._shown.discard(entity)

    def log_frame(self, *, frame_index: int, capture_ns: int, depth_mm: np.ndarray | None, intrinsics: Intrinsics,
                  joints_mm: np.ndarray | None, status: str, latency_ms: Mapping[str, float],
                  budget_ms: float | None = None, points_mm: np.ndarray | None = None,
                  centre_mm: np.ndarray | None = None, cube_mm: float | None = None,
                  truth_mm: np.ndarray | None = None, pso_energy: Mapping[str, float] | None = None,
                  error_mm: float | None = None) -> None:
        """Log one frame.

        Args:
            frame_index: the ``frame`` timeline value.
            capture_ns: capture time, ns (the ``capture_time`` timeline, as nanoseconds since the epoch
                of the source's clock).
            depth_mm: (H, W) uint16 depth, mm; None to skip the image this frame.
            intrinsics: pinhole intrinsics of ``depth_mm``.
            joints_mm: (21, 3) joints, mm, camera frame (NaN rows and the bones touching them are not
                drawn); None: no hand.
            status: ``ok``, ``degraded`` or ``no_hand`` (logged to ``status`` when it changes).
            latency_ms: stage → ms (``total`` included), as in the stream's messages.
            budget_ms: the end-to-end budget, ms.
            points_mm: (N, 3) the hand's point cloud, mm, camera frame.
            centre_mm: (3,) the hand's centre, mm, camera frame: with ``cube_mm`` (the side of the
                estimator's crop cube, mm) the cube drawn (which the 3D view frames), and the grey
                range of the depth image (``DEPTH_RANGE_MM`` either side; a frame without a centre
                keeps the last one).
            truth_mm: (21, 3) the frame's labelled joints, mm, camera frame (NaN rows skipped).
            pso_energy: layer name (``PSO_SERIES``) → that layer's PSO energy; other names are not shown.
            error_mm: mean joint error against ground truth, mm.
        """
        rr = self._rr
        rec = self.rec
        rec.set_time("frame", sequence=int(frame_index))
        rec.set_time("capture_time", timestamp=np.datetime64(int(capture_ns), "ns"))
        if intrinsics != self._intrinsics:
            self._log_pinhole(intrinsics)
        has_centre = centre_mm is not None and bool(np.isfinite(centre_mm).all())
        if depth_mm is not None and self.frames_logged % self.depth_every == 0:
            z = float(centre_mm[2]) if has_centre else None
            rec.log(DEPTH, rr.DepthImage(depth_mm, depth_range=None if z is None else
                                         (z - DEPTH_RANGE_MM, z + DEPTH_RANGE_MM)))
        self._log_skeleton(joints_mm, intrinsics)
        self._log_truth(truth_mm, intrinsics)
        self._show(POINTS, rr.Points3D(np.asarray(points_mm, dtype=np.float32).reshape(-1, 3))
                   if points_mm is not None and len(points_mm) else None)
        self._show(CUBE, rr.Boxes3D(centers=np.asarray(centre_mm, np.float32), half_sizes=[cube_mm / 2.0] * 3)
                   if has_centre and cube_mm is not None else None)
        self._log_latency(latency_ms, budget_ms)
        if pso_energy:     # a fresh array each frame: Rerun may hold on to the buffer it is given
            rec.log(PSO_ENERGY, rr.Scalars(np.array([pso_energy.get(name, np.nan) for name in PSO_SERIES])))
        if error_mm is not None and math.isfinite(error_mm):
            rec.log(ERROR, rr.Scalars(float(error_mm)))
        if status != self._last_status:
            rec.log(STATUS, rr.TextLog(f"status: {status}", level="INFO" if status == "ok" else "WARN"))
            self._last_status = status
        self.frames_logged += 1

    def _log_latency(self, latency_ms: Mapping[str, float], budget_ms: float | None) -> None:
        rr = self._rr
        if budget_ms is not None:
            self.rec.log(BUDGET, rr.Scalars(float(budget_ms)))
        total = latency_ms.get("total")
        if total is None:
            return
        self.rec.log(TOTAL, rr.Scalars(float(total)))
        stages = np.zeros(len(STAGE_SERIES))
        for stage, ms in latency_ms.items():
            group = self._stage_group.get(stage, -1)
            if group == -1:                 # first sight of this stage name: find its group once
                group = self._stage_group[stage] = next(
                    (i for i, (_, patterns) in enumerate(STAGE_GROUPS)
                     if any(fnmatch.fnmatchcase(stage, p) for p in patterns)), None)
            if group is not None:
                stages[group] += ms
        stages[-1] = max(float(total) - stages[:-1].sum(), 0.0)
        self.rec.log(STAGES, rr.Scalars(stages))

    def _bones(self, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 2, D) the bones of ``joints`` (21, D) whose two joints are finite, and their (B,) colours."""
        segments = joints[_BONE_INDEX]
        ok = np.isfinite(segments).all(axis=(1, 2))
        return segments[ok], BONE_RGBA[ok]

    def _log_skeleton(self, joints_mm: np.ndarray | None, intrinsics: Intrinsics) -> None:
        rr = self._rr
        if joints_mm is None:
            for entity in (BONES_3D, JOINTS_3D, BONES_2D, JOINTS_2D):
                self._show(entity, None)
            return
        joints = np.asarray(joints_mm, dtype=np.float32)
        valid = np.isfinite(joints).all(axis=1)
        ids = np.flatnonzero(valid)
        segments, colours = self._bones(joints)
        self._show(BONES_3D, rr.LineStrips3D(segments, colors=colours))
        self._show(JOINTS_3D, rr.Points3D(joints[valid], keypoint_ids=ids, colors=JOINT_RGBA[valid]))
        uv = joint_pixels(intrinsics, joints).astype(np.float32)
        shown = np.isfinite(uv).all(axis=1)
        segments, colours = self._bones(uv)
        self._show(BONES_2D, rr.LineStrips2D(segments, colors=colours))
        self._show(JOINTS_2D, rr.Points2D(uv[shown], keypoint_ids=np.flatnonzero(shown), colors=JOINT_RGBA[shown]))

    def _log_truth(self, truth_mm: np.ndarray | None, intrinsics: Intrinsics) -> None:
        rr = self._rr
        if truth_mm is None:
            self._show(TRUTH_3D, None)
            self._show(TRUTH_2D, None)
            return
        truth = np.asarray(truth_mm, dtype=np.float32)
        segments, _ = self._bones(truth)
        self._show(TRUTH_3D, rr.LineStrips3D(segments))
        segments, _ = self._bones(joint_pixels(intrinsics, truth).astype(np.float32))
        self._show(TRUTH_2D, rr.LineStrips2D(segments))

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
                raise RerunSinkError(f"{{setting}} {spec}: directory {target.path.parent} does not exist")
            rec.save(target.path, default_blueprint=blueprint)
        elif target.kind == "serve":
            _check_port_free(target.port, spec)
            rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=target.port), default_blueprint=blueprint)
        elif target.kind == "connect":
            rec.connect_grpc(target.url, default_blueprint=blueprint)
        else:
            _spawn_viewer(rec, blueprint, spec, target.port)
    except (RuntimeError, OSError) as e:
        raise RerunSinkError(f"{{setting}} {spec}: {e}") from None
    return RerunSink(rec, target=target, depth_every=depth_every)


def _spawn_viewer(rec: Any, blueprint: Any, spec: str, port: int) -> None:
    """Start a viewer bound to 127.0.0.1 (``rr.spawn``'s viewer listens on all interfaces) unless
    one already listens, and connect once it does: connecting first would block for seconds, and
    again at exit, when the viewer cannot start (no display). The viewer is the user's: it is
    started in its own session and outlives the stream."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if not _reachable(url, CONNECT_PROBE_S):
        if not has_display():
            raise RerunSinkError(f"{{setting}} {spec}: no display ($DISPLAY / $WAYLAND_DISPLAY) for a viewer; "
                                 f"use the target save:PATH or serve")
        _check_port_free(port, spec)
        try:
            viewer = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port", str(port)],
                                      stdin=subprocess.DEVNULL, start_new_session=True)
        except OSError as e:
            raise RerunSinkError(f"{{setting}} {spec}: cannot start the Rerun viewer ({e})") from None
        deadline = time.monotonic() + SPAWN_WAIT_S
        while not _reachable(url, CONNECT_PROBE_S):
            if viewer.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        # The viewer listens before it opens its window: one that cannot open it exits right after.
        time.sleep(SPAWN_GRACE_S)
        if viewer.poll() is not None or not _reachable(url, CONNECT_PROBE_S):
            raise RerunSinkError(f"{{setting}} {spec}: the Rerun viewer did not start (can it open a window?); "
                                 f"use the target save:PATH instead")
    rec.connect_grpc(url, default_blueprint=blueprint)


def _check_port_free(port: int, spec: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            raise RerunSinkError(f"{{setting}} {spec}: port {port} on 127.0.0.1 is taken ({e.strerror})") from None
