"""``hhpe-eval``'s diagnostic variants: where the cascade's error comes from.

Two options that no stream takes, on ``hier_sa`` and ``hybr_hier_sa`` (and any variant built on
:class:`~hhpe.pipeline.estimator.HierSA`):

- ``?skip=l1.ref1+l3.ref1`` leaves those refinement stages out of the cascade;
- ``?oracle=0+1`` passes the ground truth of those layers on in place of the CNN's joints: the
  next layer crops around the true joints, and the layer itself is then scored as exact.

An oracle variant needs each frame's true joints in :attr:`Diagnostic.truth` (camera frame, mm,
the hand in view), which ``hhpe-eval`` sets; a frame without them is an :class:`OracleError`.
The run-time classes only offer two hooks (:meth:`HierSA._select_stages`,
:meth:`HierSA._pass_on`); everything about ground truth lives here. Other options of the spec are
the variant's own (``hybr_hier_sa?generations=2&oracle=0``).
"""

from __future__ import annotations

import numpy as np

from hhpe.models.hand import LAYER_JOINTS, mirror_x
from hhpe.pipeline.estimator import (
    DIAGNOSTIC_OPTIONS,
    ESTIMATORS,
    Estimate,
    Estimator,
    HierSA,
    ModelSet,
    VariantOptionError,
    create_estimator,
)
from hhpe.pipeline.segment import HandCrop
from hhpe.replay.errors import HhpeError


class OracleError(HhpeError):
    """An oracle variant was given no ground truth for a frame, or one without its layers' joints."""


def _layers(v: str) -> tuple[int, ...]:
    return tuple(int(x) for x in v.split("+"))


class Diagnostic:
    """The oracle and skip of the module docstring, mixed into a HierSA-based class."""

    oracle: tuple[int, ...] = ()
    skip: tuple[str, ...] = ()

    def __init__(self, *args, oracle: tuple[int, ...] = (), skip: tuple[str, ...] = (), **kwargs) -> None:
        if not set(oracle) <= {0, 1, 2, 3}:
            raise VariantOptionError(f"oracle={'+'.join(map(str, oracle))}: layers are 0-3")
        self.oracle = tuple(sorted(set(oracle)))
        self.skip = tuple(skip)
        #: the frame's true joints (21, 3), camera frame mm, of the hand in view (hhpe-eval sets it)
        self.truth: np.ndarray | None = None
        self._truth_crop: np.ndarray | None = None
        super().__init__(*args, **kwargs)

    @property
    def needs_truth(self) -> bool:
        """Whether each frame's ground truth must be given in ``truth`` (an oracle variant)."""
        return bool(self.oracle)

    def _select_stages(self, stages: dict[int, list[str]]) -> dict[int, list[str]]:
        refinements = {n[len("hier_sa."):] for names in stages.values() for n in names[1:]}
        for stage in self.skip:
            if stage not in refinements:
                raise VariantOptionError(f"skip={stage!r}: not a refinement stage of these models (they have "
                                         f"{', '.join(sorted(refinements)) or 'none'})")
        return {layer: [n for n in names if n[len("hier_sa."):] not in self.skip] for layer, names in stages.items()}

    def __call__(self, depth_mm: np.ndarray, intrinsics, deadline: float | None = None) -> Estimate:
        self._truth_crop = None
        return super().__call__(depth_mm, intrinsics, deadline)

    def _estimate(self, crop: HandCrop, lat: dict[str, float], deadline: float | None,
                  degraded: list[str]) -> np.ndarray:
        if self.oracle:
            if self.truth is None:
                raise OracleError(f"variant {self.name!r} passes on the ground truth of layers {self.oracle} "
                                  "and was given none (set est.truth, as hhpe-eval does)")
            # The crop is in the networks' hand: the truth too.
            truth = np.asarray(self.truth, np.float64)
            self._truth_crop = crop.to_crop(truth if self.mirror is None else mirror_x(truth))
            rows = [j for layer in self.oracle for j in LAYER_JOINTS[layer]]
            if not np.all(np.isfinite(self._truth_crop[rows])):
                raise OracleError(f"variant {self.name!r}: the frame's ground truth lacks joints of layers "
                                  f"{self.oracle} (the source does not label them)")
        return super()._estimate(crop, lat, deadline, degraded)

    def _pass_on(self, layer: int, joints_crop: np.ndarray, crop: HandCrop | None) -> np.ndarray:
        if crop is None or layer not in self.oracle:
            return joints_crop
        return np.array(self._truth_crop[list(LAYER_JOINTS[layer])])


_CLASSES: dict[type, type] = {}


def _diagnostic_class(base: type[HierSA]) -> type:
    if base not in _CLASSES:
        _CLASSES[base] = type(f"Diagnostic{base.__name__}", (Diagnostic, base), {})
    return _CLASSES[base]


_PARSERS = {"oracle": _layers, "skip": lambda v: tuple(filter(None, v.split("+")))}
assert set(_PARSERS) == set(DIAGNOSTIC_OPTIONS)


def create_diagnostic(spec: str, models: ModelSet | None = None, **kwargs) -> Estimator:
    """A variant spec with ``oracle=``/``skip=`` (module docstring) → its estimator; a spec without
    them → :func:`~hhpe.pipeline.estimator.create_estimator`'s. Raises VariantOptionError naming
    the option."""
    name, _, query = spec.partition("?")
    own, diag = [], {}
    for item in filter(None, query.split("&")):
        key, _, value = item.partition("=")
        if key not in _PARSERS:
            own.append(item)
            continue
        try:
            diag[key] = _PARSERS[key](value)
        except ValueError:
            raise VariantOptionError(f"variant {spec!r}: {key}={value!r} is not valid") from None
    if not diag:
        return create_estimator(spec, models, **kwargs)
    base = ESTIMATORS.get(name)
    if base is None or not issubclass(base, HierSA):
        create_estimator(name, models)   # an unknown variant: its own error
        raise VariantOptionError(f"variant {spec!r}: {name} does not take {', '.join(diag)} (a diagnostic of "
                                 "the hierarchical variants)")
    from hhpe.pipeline.estimator import parse_variant

    _, options = parse_variant("?".join((name, "&".join(own))) if own else name)
    est = _diagnostic_class(base)(models, **{**options, **diag, **kwargs})
    est.name = spec
    return est


__all__ = ["Diagnostic", "OracleError", "create_diagnostic"]
