"""``synthetic[:PRESET]``: the renderer as a source of labelled frames, deterministic by seed.

Presets (camera, sensor, views, background):

- ``nyu``: NYU's Kinect (640×480), structured-light noise, NYU-like views, scene background.
- ``full``: as ``nyu`` with the full range of views (any orientation, as MSRC in the paper).
- ``oak``: OAK-D stereo depth (640×400), active-stereo noise, NYU-like views, background.
- ``icvl``: ICVL's 320×240 camera, structured-light-like noise, NYU-like views.
- ``clean``: NYU camera, ideal depth (no noise, no shadows), no background.
- ``nyu-test``, ``full-test``: the held-out test sets (``TEST_SETS``): fixed seeds, 2000
  independent frames of ``nyu`` and ``full``; only ``frames`` (fewer) may be given.
- ``shift-test``: the shifted test set: 2000 independent frames of ``nyu``'s views in the
  ``shift`` domain (``hhpe.replay.domain``: hands, sensors and distances from wider ranges than
  training, and a sensor family training never sees), its emitters on either side; it also
  takes ``sensor=FAMILY`` (only that family's frames' draws, for a breakdown).

Options: ``seed`` (default 0), ``frames`` (default 3000), ``mode`` (``sequence``: smooth
video-like motion between random keyframes every ``keyframe_every`` frames; ``iid``:
independent samples, for training), ``hand`` (``right``, the default, or ``left``: frame i of a
left-hand set is the exact mirror image of frame i of the right-hand one, sensor noise aside;
see ``hhpe.replay.sampler``), ``emitter`` (``fixed``, the default: the sensor's projector or
second camera on the preset's side; ``both``: on either side at random, each frame in ``iid``
mode, each sequence otherwise: a hand and its mirror image then see the same shadows, which the
run time's mirroring needs, and real cameras are mounted either way; ``other``: on the other
side from the preset's, what a mirrored frame shows the networks), ``domain`` (``classic``, the
default: the preset as it always was; ``wide``: a new hand, arm, sensor and background per frame
in ``iid`` mode, per sequence otherwise, from ``hhpe.replay.domain.WIDE``; ``shift``: the shifted
test set's distributions; every drawn parameter is in the frame's ``extras``; the domain's
distributions replace ``hand_scale``, the preset's sensor, scene and distances; its sensor
family's own side is the ``fixed`` emitter), ``sensor`` (with a domain: one family of
``hhpe.replay.domain.SENSOR_FAMILIES`` for every frame). The test sets take ``frames``,
``hand`` and ``emitter``.

Frame ``i`` depends only on (preset, seed, mode, i): random access is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hhpe.models.camera import ICVL_CAMERA, NYU_KINECT, Intrinsics, OAK_D_640x400
from hhpe.models.hand import DEFAULT_SHAPE, HAND_SIDES, HandShape, mirror_pose
from hhpe.models.hand_kernels import forward_kinematics_nb
from hhpe.models.rotation import quat_to_matrix
from hhpe.replay import domain as D
from hhpe.replay import render as R
from hhpe.replay import sampler as S
from hhpe.replay.errors import SourceError
from hhpe.replay.frame import Frame
from hhpe.replay.sources import IndexedSource, SourceSpec, register_source

#: Where a synthetic source's sensor has its emitter: the preset's side, either at random, or
#: the other side.
EMITTERS = ("fixed", "both", "other")


@dataclass(frozen=True)
class SyntheticConfig:
    """What a synthetic source renders."""

    name: str
    intrinsics: Intrinsics
    sensor: R.SensorModel
    regime: str = "nyu"
    scene: S.SceneConfig = S.DEFAULT_SCENE
    z_range: tuple[float, float] = (300.0, 900.0)
    hand_scale: tuple[float, float] = (1.0, 1.0)
    fps: float = 30.0


PRESETS: dict[str, SyntheticConfig] = {
    "nyu": SyntheticConfig("nyu", NYU_KINECT, R.KINECT),
    "full": SyntheticConfig("full", NYU_KINECT, R.KINECT, regime="full"),
    "oak": SyntheticConfig("oak", OAK_D_640x400, R.OAK_STEREO),
    "icvl": SyntheticConfig("icvl", ICVL_CAMERA, R.KINECT, z_range=(250.0, 600.0)),
    "clean": SyntheticConfig("clean", NYU_KINECT, R.IDEAL, scene=S.NO_SCENE),
}


#: Held-out test sets (Sec. 5.1 of the paper, on our renderer): preset, seed, frames. Their
#: seeds are disjoint from every training seed of hhpe-train (100, 200, 900, 901).
TEST_SETS: dict[str, tuple[str, int, int]] = {
    "nyu-test": ("nyu", 1001, 2000),   # NYU-like views, Kinect noise, scene background
    "full-test": ("full", 1002, 2000),  # the full range of views
    "shift-test": ("nyu", 1003, 2000),  # NYU-like views, the shift domain (TEST_SET_DOMAINS)
}
#: The test sets not in the classic domain, with their default emitter.
TEST_SET_DOMAINS: dict[str, tuple[str, str]] = {"shift-test": ("shift", "both")}


@dataclass(frozen=True)
class Sample:
    """Everything known about one synthetic frame."""

    frame: Frame
    pose: np.ndarray          # (52,) φ
    shape: HandShape
    labels: np.ndarray        # (H, W) uint8 part image (render.HAND_LABELS are the hand)
    arm: R.ArmShape = R.CLASSIC_ARM
    sensor: R.SensorModel | None = None   # the frame's sensor model


class SyntheticSource(IndexedSource):
    """Rendered frames. See the module docstring for presets and determinism."""

    notice: str | None = None

    def __init__(self, config: SyntheticConfig, *, seed: int = 0, frames: int = 3000,
                 mode: str = "sequence", keyframe_every: int = 30, hand: str = "right",
                 emitter: str = "fixed", domain: str = "classic", sensor: str | None = None) -> None:
        if domain not in D.DOMAIN_NAMES:
            raise SourceError(f"synthetic: domain must be one of {', '.join(D.DOMAIN_NAMES)}, got {domain!r}")
        self.domain = D.domain_of(domain)
        if sensor is not None:
            if self.domain is None:
                raise SourceError("synthetic: sensor=FAMILY needs a domain (wide, shift)")
            known = [f.name for f, _ in self.domain.sensors]
            if sensor not in known:
                raise SourceError(f"synthetic: domain {domain} has no sensor family {sensor!r}; known: "
                                  f"{', '.join(known)}")
        self.sensor_family = sensor
        if hand not in HAND_SIDES:
            raise SourceError(f"synthetic: hand must be 'right' or 'left', got {hand!r}")
        if emitter not in EMITTERS:
            raise SourceError(f"synthetic: emitter must be one of {', '.join(EMITTERS)}, got {emitter!r}")
        if mode not in ("sequence", "iid"):
            raise SourceError(f"synthetic: mode must be 'sequence' or 'iid', got {mode!r}")
        if frames < 1:
            raise SourceError(f"synthetic: frames must be >= 1, got {frames}")
        if keyframe_every < 1:
            raise SourceError(f"synthetic: keyframe_every must be >= 1, got {keyframe_every}")
        self.config = config
        self.seed = int(seed)
        self.frames = int(frames)
        self.mode = mode
        self.independent = mode == "iid"
        self.keyframe_every = keyframe_every
        self.hand = hand
        self._default_shape = DEFAULT_SHAPE.with_side(hand)
        self.name = f"synthetic:{config.name}"
        self.fps = config.fps
        self.intrinsics = config.intrinsics
        self.emitter = emitter
        # The preset's sensor and, for emitter=both, the same with its emitter on the other side
        # (for emitter=other, that one alone).
        other = replace(config.sensor, shadow_side=-config.sensor.shadow_side)
        self._renderers = [R.Renderer(config.intrinsics, other if emitter == "other" else config.sensor)]
        if emitter == "both" and config.sensor.shadow_side:
            self._renderers.append(R.Renderer(config.intrinsics, other))
        self._keyframes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._scene: R.Scene | None = None
        self._hand_draw: D.HandDraw | None = None
        self._sensor: R.SensorModel | None = None

    def __len__(self) -> int:
        return self.frames

    # -- sampling -----------------------------------------------------------------------------
    def _rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, *key])

    def _sample_shape(self, rng: np.random.Generator) -> HandShape:
        lo, hi = self.config.hand_scale
        return self._default_shape if lo == hi == 1.0 else self._default_shape.scaled(rng.uniform(lo, hi))

    def _sample_scene(self, rng: np.random.Generator, pose: np.ndarray, wrist: np.ndarray,
                      shape: HandShape | None = None) -> R.Scene:
        """The background, drawn for the left hand's view and mirrored for a right hand, so that
        the two hands' frames are exact mirror images (``hhpe.replay.sampler``)."""
        left = pose if self.hand == "left" else mirror_pose(pose)
        if self.domain is None:
            fd = quat_to_matrix(left[0:4]) @ S.arm_for_view(left[0:4], wrist, "left")[0]
            scene = S.sample_scene(rng, left[4:7], fd, self.intrinsics, self.config.scene)
        else:
            R0 = quat_to_matrix(left[0:4])
            fd = R0 @ S.arm_for_view(left[0:4], wrist, "left", self.domain.min_forearm_away)[0]
            palm = left[4:7] + R0 @ S.palm_centre_hand(shape.with_side("left"))
            scene = S.sample_scene(rng, left[4:7], fd, self.intrinsics, self.domain.scene, palm_mm=palm)
        return scene if self.hand == "left" else scene.mirrored()

    def _draw_pose(self, rng: np.random.Generator, shape: HandShape) -> tuple[np.ndarray, np.ndarray, str]:
        """A pose, the wrist's angles and the articulation's kind (``classic`` outside a domain)."""
        if self.domain is None:
            pose = S.sample_poses(rng, 1, self.intrinsics, regime=self.config.regime, z_range=self.config.z_range,
                                  shape=shape)[0]
            return pose, S.sample_wrist(rng, 1)[0], "classic"
        kinds: list[str] = []
        pose = S.sample_poses(rng, 1, self.intrinsics, regime=self.config.regime, z_range=self.domain.distance_mm,
                              shape=shape, articulation=self.domain.articulation, kinds=kinds, in_view=True)[0]
        return pose, S.sample_wrist(rng, 1, self.domain.wrist)[0], kinds[0] if kinds else self.domain.articulation

    def _keyframe(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._keyframes:
            pose, wrist, _ = self._draw_pose(self._rng(1, k), self._sequence_shape())
            self._keyframes[k] = (pose, wrist)
            if len(self._keyframes) > 8:
                self._keyframes.pop(next(iter(self._keyframes)))
        return self._keyframes[k]

    def _draw_hand(self, rng: np.random.Generator) -> D.HandDraw:
        if self.domain is None:
            return D.HandDraw(self._sample_shape(rng), R.CLASSIC_ARM, 1.0)
        return D.sample_hand(rng, self.domain.shape, self.hand)

    def _sequence_hand(self) -> D.HandDraw:
        if self._hand_draw is None:
            self._hand_draw = self._draw_hand(self._rng(0, 0))
        return self._hand_draw

    def _sequence_shape(self) -> HandShape:
        return self._sequence_hand().shape

    def _sequence_scene(self) -> R.Scene:
        if self._scene is None:
            pose, wrist = self._keyframe(0)
            self._scene = self._sample_scene(self._rng(2, 0), pose, wrist, self._sequence_shape())
        return self._scene

    def _domain_sensor(self, index: int) -> R.SensorModel:
        """A domain's sensor for frame ``index``: per frame in iid mode, per sequence otherwise."""
        if self.mode == "iid":
            return D.sample_sensor(self._rng(6, index), self.domain, self.emitter, self.sensor_family)
        if self._sensor is None:
            self._sensor = D.sample_sensor(self._rng(6, 0), self.domain, self.emitter, self.sensor_family)
        return self._sensor

    def _articulation(self, index: int) -> tuple[D.HandDraw, np.ndarray, np.ndarray, str, np.random.Generator | None]:
        """Frame ``index``'s hand, pose (52,), wrist angles and articulation kind; in ``iid`` mode
        also the frame's generator, whose next draws are the frame's scene (None in a sequence)."""
        if not 0 <= index < self.frames:
            raise IndexError(f"{self.name}: frame {index} out of range (0..{self.frames - 1})")
        if self.mode == "iid":
            rng = self._rng(3, index)
            drawn = self._draw_hand(rng)
            pose, wrist, kind = self._draw_pose(rng, drawn.shape)
            return drawn, pose, wrist, kind, rng
        k, r = divmod(index, self.keyframe_every)
        (pa, wa), (pb, wb) = self._keyframe(k), self._keyframe(k + 1)
        t = np.array([r / self.keyframe_every])
        pose = S.interpolate_keyframes(pa, pb, t)[0]
        s = float(S._smooth(t)[0])
        return self._sequence_hand(), pose, wa + s * (wb - wa), "classic", None

    def joints_mm(self, index: int) -> np.ndarray:
        """(21, 3) float32 frame ``index``'s joints, camera frame, mm: ``read(index).joints_mm``
        without rendering the frame (a writer of labels has them before the frames)."""
        drawn, pose, _, _, _ = self._articulation(index)
        return forward_kinematics_nb(np.asarray(pose, dtype=np.float64), drawn.shape).astype(np.float32)

    def sample(self, index: int) -> Sample:
        """Frame ``index`` with its pose, shape and part labels."""
        drawn, pose, wrist, kind, rng = self._articulation(index)
        shape = drawn.shape
        scene = self._sequence_scene() if rng is None else self._sample_scene(rng, pose, wrist, shape)
        min_away = S.MIN_FOREARM_AWAY if self.domain is None else self.domain.min_forearm_away
        forearm_hand, length = S.arm_for_view(pose[0:4], wrist, self.hand, min_away)
        elbow = pose[4:7] + quat_to_matrix(pose[0:4]) @ forearm_hand * R.FOREARM_LENGTH_MM * shape.scale
        arm = S.upper_arm(scene, elbow) if length == 1.0 and drawn.forearm_cut == 1.0 else np.zeros((0, 8))
        render_seed = int(np.random.SeedSequence([self.seed, 4, index]).generate_state(1)[0])
        extras = {"hand_scale": shape.scale, "hand": self.hand}
        if self.domain is None:
            side = 0 if len(self._renderers) == 1 else int(
                np.random.SeedSequence([self.seed, 5, index if self.mode == "iid" else 0]).generate_state(1)[0] & 1)
            renderer, sensor = self._renderers[side], self._renderers[side].sensor
            out = renderer.render(
                pose, shape=shape, forearm_dir_hand=forearm_hand, forearm_length=length, scene=scene,
                extra_prims=arm, extra_labels=np.full(len(arm), R.BODY, dtype=np.uint8),
                cache_scene=self.mode == "sequence", seed=render_seed)
        else:
            renderer, sensor = self._renderers[0], self._domain_sensor(index)
            out = renderer.render(
                pose, shape=shape, forearm_dir_hand=forearm_hand, forearm_length=length * drawn.forearm_cut,
                scene=scene, extra_prims=arm, extra_labels=np.full(len(arm), R.BODY, dtype=np.uint8),
                cache_scene=self.mode == "sequence", seed=render_seed, arm=drawn.arm, sensor=sensor)
            centre = self.intrinsics.project(pose[4:7] + quat_to_matrix(pose[0:4]) @ S.palm_centre_hand(shape))
            extras.update({
                "domain": self.domain.name, "shape": drawn.extras(), "sensor": D.sensor_extras(sensor),
                "articulation": kind, "wrist_rad": [float(w) for w in wrist],
                "forearm_length": float(length * drawn.forearm_cut), "palm_depth_mm": float(centre[2]),
                "scene": D.scene_extras(scene)})
        extras["emitter_side"] = sensor.shadow_side
        frame = Frame(
            depth_mm=out.depth_mm, intrinsics=self.intrinsics,
            capture_ns=round(index * 1e9 / self.fps), source=self.name, index=index,
            joints_mm=out.joints_mm, native_joints_mm=out.joints_mm, native_layout="hhpe21",
            label=f"{self.name}?seed={self.seed}&mode={self.mode} frame {index}",
            extras=extras,
        )
        return Sample(frame=frame, pose=pose, shape=shape, labels=out.labels, arm=drawn.arm, sensor=sensor)

    def read(self, index: int) -> Frame:
        return self.sample(index).frame


def open_synthetic(preset: str = "nyu", **kwargs) -> SyntheticSource:
    """A synthetic source by preset name; ``kwargs`` as ``SyntheticSource``."""
    if preset not in PRESETS:
        raise SourceError(f"unknown synthetic preset {preset!r}; known: {', '.join(PRESETS)}")
    return SyntheticSource(PRESETS[preset], **kwargs)


@register_source("synthetic")
def _from_spec(spec: SourceSpec) -> SyntheticSource:
    preset = spec.path or "nyu"
    if preset in TEST_SETS:
        domain, emitter = TEST_SET_DOMAINS.get(preset, ("classic", "fixed"))
        spec.check_options({"frames", "hand", "emitter"} | ({"sensor"} if domain != "classic" else set()))
        base, seed, n = TEST_SETS[preset]
        frames = spec.int_option("frames", n)
        if not 1 <= frames <= n:
            raise SourceError(f"{spec.uri}: the test set has {n} frames; frames must be 1..{n}")
        src = SyntheticSource(PRESETS[base], seed=seed, frames=frames, mode="iid", hand=spec.option("hand", "right"),
                              emitter=spec.option("emitter", emitter), domain=domain,
                              sensor=spec.options.get("sensor"))
        src.name = f"synthetic:{preset}"
        return src
    spec.check_options({"seed", "frames", "mode", "keyframe_every", "hand_scale", "hand", "emitter", "domain",
                        "sensor"})
    if preset not in PRESETS:
        raise SourceError(f"{spec.uri}: unknown synthetic preset {preset!r}; known: {', '.join(PRESETS)}")
    config = PRESETS[preset]
    domain = spec.option("domain", "classic")
    if "hand_scale" in spec.options:
        if domain != "classic":
            raise SourceError(f"{spec.uri}: hand_scale is the classic domain's; domain={domain} draws the whole "
                              "hand, its scale included")
        try:
            lo, _, hi = spec.options["hand_scale"].partition(",")
            config = replace(config, hand_scale=(float(lo), float(hi or lo)))
        except ValueError:
            raise SourceError(f"{spec.uri}: hand_scale must be 'LO,HI' or 'S'") from None
    return SyntheticSource(config, seed=spec.int_option("seed", 0), frames=spec.int_option("frames", 3000),
                           mode=spec.option("mode", "sequence"),
                           keyframe_every=spec.int_option("keyframe_every", 30), hand=spec.option("hand", "right"),
                           emitter=spec.option("emitter", "fixed"), domain=domain,
                           sensor=spec.options.get("sensor"))
