"""Domains of the synthetic renderer: what a synthetic source draws its hands, arms, sensors,
scenes, poses and distances from (``synthetic:PRESET?domain=NAME``; docs/renderer.md).

- ``classic``: the presets as they always were (one hand shape scaled 0.9–1.1 in training, the
  preset's sensor, its scene and distances). No ``Domain`` object: the classic code path.
- ``wide`` (``WIDE``, for training): a new hand per frame (``ShapeDistribution``: scale, every
  bone, the palm, finger radii, forearm, wrist, sleeve), one of four sensor families per frame
  (``SENSOR_FAMILIES``: structured light, coded light, active stereo, time of flight) with its
  parameters drawn from their ranges, backgrounds with distractors at the hand's depth and
  occluders in front of it, the wide articulation distribution and the forearm at any angle,
  palm centres at 250–1000 mm.
- ``shift`` (``SHIFT``, the ``synthetic:shift-test`` set): wider still, to measure robustness to
  what training did not see: hand scales from the tails of the wide range and beyond, every
  shape and sensor range widened, distances 200–1200 mm, and a fifth sensor family that
  training never sees (``PASSIVE_STEREO``); its backgrounds are the wide domain's.

Everything a frame draws is in its ``extras`` (``frame_extras``), JSON-serialisable.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace

import numpy as np

from hhpe.models.hand import DEFAULT_BONE_MM, DEFAULT_RADIUS_MM, HandShape
from hhpe.replay import render as R
from hhpe.replay import sampler as S

#: The domains a synthetic source knows (``classic``: none of this module).
DOMAIN_NAMES = ("classic", "wide", "shift")


@dataclass(frozen=True)
class ShapeDistribution:
    """The hand and arm a frame draws, all uniform on the ranges given (mm at scale 1, factors).

    ``scale``: the global scale, one (lo, hi) range or several (``sampler.draw_uniform``);
    ``bone``: each of the 15 finger bones ±this (independently); ``palm``: the palm's width and
    length, each ±this; ``thickness``: the palm's thickness factor; ``radius``: the fingers'
    radii, the hand's factor ±this and each finger ±``finger_radius`` more, kept within
    ±``radius``; ``forearm_radius_mm``: at the wrist; ``taper_mm``: how much thicker the arm is at
    the elbow; ``wrist_width_mm`` / ``elbow_width_mm``: the flat forearm's half extra width
    (``render.ArmShape.width_mm``); a sleeve with ``p_sleeve``, from ``sleeve_from_mm`` along the
    forearm, ``sleeve_mm`` thick, with a cuff (``p_cuff``, ``cuff_mm``); the forearm cut off with
    ``p_cut`` at a fraction ``cut`` of its length."""

    scale: tuple = (0.75, 1.30)
    bone: float = 0.12
    palm: float = 0.12
    thickness: tuple[float, float] = (0.85, 1.20)
    radius: float = 0.20
    finger_radius: float = 0.05
    forearm_radius_mm: tuple[float, float] = (17.0, 25.0)
    taper_mm: tuple[float, float] = (2.0, 14.0)
    wrist_width_mm: tuple[float, float] = (0.0, 10.0)
    elbow_width_mm: tuple[float, float] = (0.0, 8.0)
    p_sleeve: float = 0.35
    sleeve_from_mm: tuple[float, float] = (10.0, 150.0)
    sleeve_mm: tuple[float, float] = (2.0, 25.0)
    p_cuff: float = 0.4
    cuff_mm: tuple[float, float] = (3.0, 12.0)
    p_cut: float = 0.25
    cut: tuple[float, float] = (0.15, 0.8)


@dataclass(frozen=True)
class SensorFamily:
    """A kind of depth sensor: its model (``base``) and the ranges (``SensorModel`` field, lo,
    hi) that each frame draws its parameters from, uniformly (integer fields: every integer in
    [lo, hi] alike)."""

    name: str
    base: R.SensorModel
    ranges: tuple[tuple[str, float, float], ...]

    def widened(self, factor: float) -> SensorFamily:
        """The same family with every range ``factor`` times as wide about its centre (kept
        where the parameter makes sense: probabilities in [0, 1], lengths and rates >= 0)."""
        out = []
        for name, lo, hi in self.ranges:
            c, h = 0.5 * (lo + hi), 0.5 * (hi - lo) * factor
            a, b = _FIELD_BOUNDS.get(name, (0.0, np.inf)) if not name.startswith("p_") else (0.0, 1.0)
            out.append((name, max(c - h, a), min(c + h, b)))
        return replace(self, ranges=tuple(out))


_FIELD_BOUNDS = {"grow_px": (-3.0, 3.0), "oblique_cos": (0.0, 0.95), "subpixel": (1.0, 64.0),
                 "texture_holes": (0.0, 0.6), "baseline_mm": (10.0, 200.0)}
_INT_FIELDS = {f.name for f in dataclasses.fields(R.SensorModel) if f.type in ("int", int)}

#: Structured light, as Kinect v1 (NYU): the projector's shadow, 1/8 px disparity steps, noise
#: growing with z², dropouts and flying pixels at silhouettes.
STRUCTURED_LIGHT = SensorFamily("structured-light", replace(R.KINECT, oblique_cos=0.25), (
    ("baseline_mm", 65.0, 85.0), ("sigma_disp_px", 0.05, 0.12), ("p_edge_drop", 0.2, 0.5),
    ("p_edge_fly", 0.05, 0.25), ("grow_px", -1, 1), ("p_oblique", 0.2, 0.6), ("holes_per_frame", 0.5, 3.0),
))
#: Coded light, as the RealSense SR300/SR305: a short baseline and fine depth, but wide
#: dropouts on the far side of every silhouette, a halo (depths pushed back near edges), strong
#: smoothing, fat fingertips, nothing beyond 1.5 m.
CODED_LIGHT = SensorFamily("coded-light", replace(
    R.KINECT, name="coded-light", baseline_mm=40.0, subpixel=0.0, sigma_disp_px=0.04, shadow_side=+1,
    p_edge_drop=0.4, p_edge_fly=0.05, max_mm=1500.0, band_px=4.0, p_band=0.85, halo_px=3, halo_mm=8.0,
    blur_px=1.2, blur_mm=25.0, grow_px=1, oblique_cos=0.3, p_oblique=0.5), (
    ("baseline_mm", 30.0, 55.0), ("sigma_disp_px", 0.02, 0.08), ("p_edge_drop", 0.3, 0.6),
    ("band_px", 2.0, 7.0), ("p_band", 0.7, 1.0), ("halo_px", 2, 4), ("halo_mm", 4.0, 12.0),
    ("blur_px", 0.8, 1.8), ("blur_mm", 15.0, 30.0), ("grow_px", 0, 2), ("p_oblique", 0.3, 0.8),
    ("holes_per_frame", 0.5, 2.0), ("max_mm", 1200.0, 1600.0),
))
#: Active stereo, as RealSense D4xx and OAK-D: the second camera's occlusion on the other side,
#: coarser disparity, edge fattening from block matching, speckle dropouts.
ACTIVE_STEREO = SensorFamily("active-stereo", replace(R.OAK_STEREO, grow_px=1, oblique_cos=0.2, p_oblique=0.3), (
    ("baseline_mm", 50.0, 75.0), ("subpixel", 4.0, 32.0), ("sigma_disp_px", 0.06, 0.2),
    ("p_edge_drop", 0.15, 0.35), ("p_edge_fly", 0.2, 0.5), ("p_dropout", 0.001, 0.005), ("grow_px", 0, 2),
    ("p_oblique", 0.2, 0.5), ("holes_per_frame", 1.0, 5.0), ("blur_px", 0.0, 0.8),
))
#: Time of flight, as Kinect v2 and Azure Kinect: no shadows (the emitter beside the lens),
#: noise that grows with z, flying pixels on both sides of an edge, multipath in concave corners.
TIME_OF_FLIGHT = SensorFamily("time-of-flight", replace(
    R.IDEAL, name="time-of-flight", p_edge_drop=0.1, p_edge_fly=0.4, p_dropout=0.001, min_mm=250.0,
    max_mm=3860.0, holes_per_frame=1.0, tof_sigma_mm=1.0, tof_sigma_per_m=2.0, multipath_mm=6.0, multipath_px=4,
    fly_px=1, p_fly=0.5, oblique_cos=0.2, p_oblique=0.3), (
    ("tof_sigma_mm", 0.5, 2.0), ("tof_sigma_per_m", 1.0, 4.0), ("multipath_mm", 2.0, 10.0), ("multipath_px", 3, 6),
    ("fly_px", 1, 2), ("p_fly", 0.3, 0.8), ("p_edge_fly", 0.2, 0.6), ("p_edge_drop", 0.05, 0.2), ("grow_px", -1, 1),
    ("p_oblique", 0.1, 0.4), ("max_mm", 2880.0, 4500.0),
))
#: Passive stereo (a stereo camera with its projector off): skin has little texture to match,
#: so blotches of it have no depth; strong edge fattening; coarse, noisy disparity. Only the
#: shifted test set uses it: training never sees it.
PASSIVE_STEREO = SensorFamily("passive-stereo", replace(
    R.OAK_STEREO, name="passive-stereo", baseline_mm=55.0, subpixel=4.0, sigma_disp_px=0.25, grow_px=2,
    texture_holes=0.2, texture_cell_px=12.0, p_edge_fly=0.4, blur_px=0.8), (
    ("baseline_mm", 40.0, 65.0), ("subpixel", 4.0, 8.0), ("sigma_disp_px", 0.15, 0.35), ("grow_px", 1, 3),
    ("texture_holes", 0.1, 0.3), ("texture_cell_px", 6.0, 20.0), ("p_edge_fly", 0.3, 0.5), ("blur_px", 0.0, 1.0),
))
#: Every family by name.
SENSOR_FAMILIES: dict[str, SensorFamily] = {
    f.name: f for f in (STRUCTURED_LIGHT, CODED_LIGHT, ACTIVE_STEREO, TIME_OF_FLIGHT, PASSIVE_STEREO)}

#: The wide domain's scene: walls and bodies nearer, tables under the hand, more clutter, and
#: distractors and occluders.
WIDE_SCENE = S.SceneConfig(p_wall=0.85, wall_depth=(700.0, 3000.0), wall_gap_mm=250.0, p_table=0.45,
                           table_below_mm=(80.0, 350.0), table_gap_mm=(20.0, 300.0), p_body=0.8,
                           body_gap_mm=(80.0, 400.0), max_clutter=5, p_distractor=0.35, max_distractors=2,
                           p_occluder=0.12)


@dataclass(frozen=True)
class Domain:
    """What a synthetic source of this domain draws. ``sensors``: families and their weights;
    ``distance_mm``: the palm centre's depth (``sampler.place_hand``'s ``z_range``);
    ``wrist``: flexion and deviation ranges (``sampler.sample_wrist``); ``min_forearm_away``:
    ``sampler.arm_for_view``'s; ``articulation``: ``sampler.ARTICULATIONS``."""

    name: str
    shape: ShapeDistribution
    sensors: tuple[tuple[SensorFamily, float], ...]
    scene: S.SceneConfig
    distance_mm: tuple = (250.0, 1000.0)
    wrist: tuple = S.WRIST_WIDE
    min_forearm_away: float = -0.1
    articulation: str = "wide"

    def family(self, name: str) -> SensorFamily:
        """The domain's family of that name (its ranges as this domain draws them)."""
        for f, _ in self.sensors:
            if f.name == name:
                return f
        raise KeyError(name)


WIDE = Domain("wide", ShapeDistribution(),
              tuple((f, 0.25) for f in (STRUCTURED_LIGHT, CODED_LIGHT, ACTIVE_STEREO, TIME_OF_FLIGHT)), WIDE_SCENE)
#: Ranges 1.5 times as wide as the wide domain's.
SHIFT_WIDEN = 1.5
SHIFT = Domain(
    "shift",
    ShapeDistribution(scale=((0.66, 0.80), (1.25, 1.42)), bone=0.16, palm=0.16, thickness=(0.8, 1.3), radius=0.26,
                      forearm_radius_mm=(15.0, 28.0), taper_mm=(0.0, 18.0), wrist_width_mm=(0.0, 14.0),
                      p_sleeve=0.45, sleeve_mm=(2.0, 35.0), p_cut=0.3, cut=(0.1, 0.9)),
    tuple((f.widened(SHIFT_WIDEN), 0.15) for f in (STRUCTURED_LIGHT, CODED_LIGHT, ACTIVE_STEREO, TIME_OF_FLIGHT))
    + ((PASSIVE_STEREO, 0.4),),
    WIDE_SCENE,     # the same backgrounds: the set measures shapes, sensors and distances
    distance_mm=(200.0, 1200.0),
)
DOMAINS: dict[str, Domain] = {"wide": WIDE, "shift": SHIFT}


def domain_of(name: str) -> Domain | None:
    """The ``Domain`` of a name in ``DOMAIN_NAMES`` (None for ``classic``); ValueError otherwise."""
    if name == "classic":
        return None
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r} ({', '.join(DOMAIN_NAMES)})")
    return DOMAINS[name]


# -- drawing ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HandDraw:
    """One drawn hand: its model, its arm and the forearm's cut (a length factor, 1: whole)."""

    shape: HandShape
    arm: R.ArmShape
    forearm_cut: float

    def extras(self) -> dict:
        """Every drawn parameter, JSON-serialisable, at full precision."""
        s, a = self.shape, self.arm
        return {
            "scale": float(s.scale),
            "bone_scale": s.bone_scale.tolist(),
            "palm_scale": s.palm_scale.tolist(),
            "radius_scale": (s.radius_mm[0] / DEFAULT_RADIUS_MM[0]).tolist(),
            "forearm_radius_mm": [float(x) for x in a.radius_mm],
            "forearm_width_mm": [float(x) for x in a.width_mm],
            "sleeve": None if a.sleeve_from_mm is None else {
                "from_mm": float(a.sleeve_from_mm), "thickness_mm": float(a.sleeve_mm), "cuff_mm": float(a.cuff_mm)},
            "forearm_cut": float(self.forearm_cut),
        }


def sample_hand(rng: np.random.Generator, dist: ShapeDistribution, side: str) -> HandDraw:
    """A hand of ``side`` drawn from ``dist`` (docs/renderer.md, "Shapes")."""
    scale = float(S.draw_uniform(rng, dist.scale, 1)[0])
    bone_scale = rng.uniform(1 - dist.bone, 1 + dist.bone, (3, 5))
    palm = rng.uniform(1 - dist.palm, 1 + dist.palm, 2)
    thickness = rng.uniform(*dist.thickness)
    g = rng.uniform(1 - dist.radius, 1 + dist.radius)
    fingers = np.clip(g * rng.uniform(1 - dist.finger_radius, 1 + dist.finger_radius, 5),
                      1 - dist.radius, 1 + dist.radius)
    shape = HandShape(radius_mm=DEFAULT_RADIUS_MM * fingers, scale=scale, bone_scale=bone_scale, side=side,
                      palm_scale=np.array([palm[0], palm[1], thickness]), bone_mm=DEFAULT_BONE_MM.copy())
    r0 = rng.uniform(*dist.forearm_radius_mm)
    r1 = r0 + rng.uniform(*dist.taper_mm)
    width = (rng.uniform(*dist.wrist_width_mm), rng.uniform(*dist.elbow_width_mm))
    sleeve = rng.random() < dist.p_sleeve
    sleeve_from = rng.uniform(*dist.sleeve_from_mm)
    sleeve_mm = rng.uniform(*dist.sleeve_mm)
    cuff = rng.uniform(*dist.cuff_mm) if rng.random() < dist.p_cuff else 0.0
    cut = rng.uniform(*dist.cut) if rng.random() < dist.p_cut else 1.0
    arm = R.ArmShape(radius_mm=(r0, r1), width_mm=width, sleeve_from_mm=sleeve_from if sleeve else None,
                     sleeve_mm=sleeve_mm if sleeve else 0.0, cuff_mm=cuff if sleeve else 0.0)
    return HandDraw(shape, arm, cut)


def draw_sensor(rng: np.random.Generator, family: SensorFamily, emitter: str) -> R.SensorModel:
    """A sensor of ``family`` with its parameters drawn from their ranges, its emitter on the
    family's side (``emitter`` ``fixed``), the other (``other``) or either at random (``both``)."""
    values = {}
    for name, lo, hi in family.ranges:
        if name in _INT_FIELDS:
            values[name] = int(rng.integers(round(lo), round(hi) + 1))
        else:
            values[name] = float(rng.uniform(lo, hi))
    side = family.base.shadow_side
    flip = rng.random() < 0.5
    if emitter == "other" or (emitter == "both" and flip):
        side = -side
    return replace(family.base, name=family.name, shadow_side=side, **values)


def sample_sensor(rng: np.random.Generator, domain: Domain, emitter: str, family: str | None = None) -> R.SensorModel:
    """A sensor for one frame: a family by the domain's weights (or ``family``), then
    ``draw_sensor``."""
    families, weights = zip(*domain.sensors, strict=True)
    k = int(rng.choice(len(families), p=np.asarray(weights) / np.sum(weights)))
    chosen = domain.family(family) if family is not None else families[k]
    return draw_sensor(rng, chosen, emitter)


def sensor_extras(sensor: R.SensorModel) -> dict:
    """The sensor's parameters, JSON-serialisable (``family`` is its name)."""
    out = {"family": sensor.name}
    for f in dataclasses.fields(sensor):
        if f.name != "name":
            v = getattr(sensor, f.name)
            if isinstance(v, tuple):
                v = [float(x) for x in v]
            out[f.name] = v
    return out


def scene_extras(scene: R.Scene) -> dict:
    """What the background holds: which planes and how many of each kind of thing."""
    labels = list(scene.prim_labels) + list(scene.plane_labels)
    return {"wall": R.WALL in labels, "table": R.TABLE in labels, "body": R.BODY in labels,
            "clutter": labels.count(R.CLUTTER), "distractors": labels.count(R.DISTRACTOR),
            "occluder": R.OCCLUDER in labels}
