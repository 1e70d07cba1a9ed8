"""The shipped models: they load, match their manifest, and give a sane pose on rendered frames."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from hhpe.models.hand import bone_lengths, reference_bone_lengths
from hhpe.pipeline.estimator import ESTIMATORS, ModelSet, available_variants, create_estimator
from hhpe.replay.sources import open_source


def test_shipped_models_match_their_manifest():
    ms = ModelSet()
    m = ms.manifest
    assert m["format"] == "hhpe-models" and m["opset"] >= 17
    total = 0
    for name, entry in m["models"].items():
        path = ms.directory / entry["file"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"], name
        s = ms.session(name)
        # The inputs the manifest lists; the finger layers' stages also take the kinematic context.
        inputs = [i.name for i in s.get_inputs()]
        assert inputs == [i["name"] for i in entry["inputs"]], name
        finger = name.startswith(("hier_sa.l1", "hier_sa.l2", "hier_sa.l3"))
        assert inputs == (["input", "context"] if finger else ["input"]), name
        if finger:
            assert s.get_inputs()[1].shape[-1] == 16, name
        if name.startswith("hier_sa"):
            total += entry["fp32_bytes"]
    assert total <= 20_000_000  # Hier_SA's networks together: at most 20 MB (10^6 bytes) of fp32 weights
    assert m["evaluation"], "the manifest records the evaluation the models reached"


@pytest.mark.slow
def test_shipped_models_give_a_sane_pose_on_rendered_frames():
    src = open_source("synthetic:nyu-test?frames=20")
    variants = available_variants()
    assert set(variants) == set(ESTIMATORS)  # every variant ships
    for variant in variants:
        est = create_estimator(variant)
        errors, bones = [], []
        for i in range(len(src)):
            f = src[i]
            e = est(f.depth_mm, f.intrinsics)
            assert e.status in ("ok", "no_hand")
            if e.status == "ok":
                assert e.joints_mm.shape == (21, 3) and e.joints_mm.dtype == np.float32
                assert np.all(np.isfinite(e.joints_mm))
                errors.append(np.linalg.norm(e.joints_mm - f.joints_mm, axis=1).mean())
                bones.append(np.median(bone_lengths(e.joints_mm)))
        assert len(errors) >= 18, variant
        assert np.median(errors) < 40.0, (variant, np.median(errors))
        # A hand-sized skeleton (raw CNN outputs do not keep bone lengths exactly).
        assert abs(np.median(bones) - np.median(reference_bone_lengths())) < 10, variant


def test_a_manifest_with_patch_levels_this_run_time_cannot_make_is_refused(tmp_path):
    """The shipped finger layers read a fine crop (level 0.5); a manifest asking for a level the
    run time has no source for, or for level 0.5 without the fine crop, is a ModelError at load."""
    import json
    import shutil

    from hhpe.pipeline.estimator import HierSA, ModelError

    shipped = ModelSet()
    assert shipped.manifest["patch_levels"] == [1.0, 2.0, 4.0, 0.5] and shipped.manifest["crop"]["fine"] == 128
    assert HierSA(shipped)._fine.shape == (128, 128)
    for change in ({"patch_levels": [1.0, 2.0, 4.0, 3.0]}, {"crop": {"size": 64, "cube_mm": 300.0}}):
        d = tmp_path / str(len(list(tmp_path.iterdir())))
        shutil.copytree(shipped.directory, d)
        m = {**shipped.manifest, **change}
        (d / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(ModelError, match="patch_levels"):
            HierSA(ModelSet(d))


def _weights_fit_every_x86_kernel(path) -> None:
    """Every 8-bit weight of ``path`` uint8, or int8 within -64…64: onnxruntime's U8S8 kernels on
    x86 without VNNI add pairs of uint8 × int8 products in int16, which saturates with full-range
    int8 weights (2 × 255 × 64 = 32640 fits, 2 × 255 × 127 does not)."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    found = 0
    for t in model.graph.initializer:
        if t.name.endswith("weight_quantized"):
            w = numpy_helper.to_array(t)
            assert w.dtype == np.uint8 or (w.dtype == np.int8 and int(np.abs(w.astype(np.int16)).max()) <= 64), (
                path, t.name, w.dtype, w.min(), w.max())
            found += 1
    assert found, f"{path}: no quantised weights"


def test_shipped_int8_weights_fit_every_x86_kernel():
    ms = ModelSet()
    for name, entry in ms.manifest["models"].items():
        _weights_fit_every_x86_kernel(ms.verify(name))
        assert entry["weights"] == ("uint8" if name in ("hier_sa.init", "holi", "holi_derot.rot", "holi_derot.pose")
                                    else "int7"), name


def test_a_model_folder_must_say_which_hand_it_knows(tmp_path):
    import json
    import shutil

    from hhpe.pipeline.estimator import ModelError

    shipped = ModelSet()
    assert shipped.hand == "left"   # trained on the renderer's hand before it was corrected
    folder = tmp_path / "models"
    shutil.copytree(shipped.directory, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    for bad in (None, "both"):
        if bad is None:
            manifest.pop("hand")
        else:
            manifest["hand"] = bad
        (folder / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(ModelError, match="which hand"):
            ModelSet(folder)


@pytest.mark.slow
def test_a_hand_the_networks_do_not_know_is_mirrored_to_theirs_exactly():
    """A right hand through networks of left hands is the left hand's estimate, mirrored: the
    estimator mirrors the frame in (x → −x) and the joints, centre and pose back."""
    from hhpe.models.hand import DEFAULT_SHAPE, forward_kinematics, mirror_x
    from hhpe.pipeline.mirror import HandMirror

    right = open_source("synthetic:nyu-test?frames=6")
    models = ModelSet()
    for variant in ("hier_sa", "hybr_hier_sa"):
        mirrored = create_estimator(variant, models, hand="right")
        own = create_estimator(variant, models, hand=models.hand)
        assert mirrored.mirror is not None and own.mirror is None
        m = HandMirror()
        for i in range(len(right)):
            f = right[i]
            a = mirrored(f.depth_mm, f.intrinsics)
            depth, k = m.depth_in(f.depth_mm, f.intrinsics)
            b = own(depth, k)
            assert a.status == b.status and a.hand == "right" and b.hand == models.hand
            np.testing.assert_array_equal(a.joints_mm, mirror_x(b.joints_mm, np.float32))
            np.testing.assert_allclose(a.centre_mm, mirror_x(b.centre_mm), atol=1e-4)
            assert "mirror" in a.latency_ms and a.latency_ms["total"] >= a.latency_ms["mirror"]
            if a.pose is not None:   # the PSO's pose is a right hand's, and places the joints
                np.testing.assert_allclose(forward_kinematics(a.pose, DEFAULT_SHAPE.scaled(a.hand_scale)),
                                           a.joints_mm, atol=1e-3)


@pytest.mark.slow
def test_the_crop_cube_follows_the_hand_size():

    from hhpe.pipeline.estimator import SCALE_FRAMES, VariantOptionError

    # A fixed scale: every frame's cube is the models' cube times it.
    f = open_source("synthetic:nyu-test?frames=1")[0]
    assert create_estimator("hier_sa?cube_scale=1.2")(f.depth_mm, f.intrinsics).cube_mm == pytest.approx(360.0)
    with pytest.raises(VariantOptionError, match=r"cube_scale.*3\.0"):
        create_estimator("hier_sa?cube_scale=3")
    # Learning it: small hands (0.8 of the model's) get a smaller cube, big ones (1.25) a bigger one,
    # frame by frame while learning, then held at the median.
    cubes = {}
    for scale in (0.8, 1.25):
        src = open_source(f"synthetic:nyu?seed=77&frames={SCALE_FRAMES + 3}&mode=iid&hand_scale={scale}")
        est = create_estimator("hier_sa?cube_scale=auto")
        seen = [est(src[i].depth_mm, src[i].intrinsics).cube_mm for i in range(len(src))]
        assert seen[-1] == seen[-2] == pytest.approx(300.0 * est.cube_scale)   # held
        cubes[scale] = est.cube_scale
        est.forget_hand()
        assert est.cube_scale == 1.0
    assert cubes[0.8] < 0.92 and cubes[1.25] > 1.08, cubes
