"""A tiny training run exports, quantises and runs through the ONNX run time, which reproduces
the torch cascade."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil

import numpy as np
import onnxruntime as ort
import pytest
import torch
from test_models import _weights_fit_every_x86_kernel

from hhpe.models import data as D
from hhpe.models.export import export_cascade
from hhpe.models.reference import torch_hier_sa
from hhpe.models.train import Cascade, Trainer, train_hier_sa
from hhpe.pipeline.estimator import HierSA, ModelError, ModelSet


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    work = tmp_path_factory.mktemp("train")
    paths = [D.render_chunk(D.ChunkSpec("nyu", 7, 0, 48), work / "data"),
             D.render_chunk(D.ChunkSpec("nyu", 8, 0, 16), work / "data")]
    train, val = D.Dataset.load(paths[:1]), D.Dataset.load(paths[1:])
    torch.manual_seed(0)
    t = Trainer(work, train, val, batch=16, samples_per_epoch=32, epochs={"default": 1})
    c = Cascade()
    # Layer 3 with one refinement stage (K_3 = 1), and layer 1 with one of a narrower network.
    train_hier_sa(t, False, c, refine={1: 1, 3: 1}, hidden={1: 16})
    (work / "cascade.json").write_text(json.dumps({"b": c.b, "holi_hidden": 256, "hidden": c.hidden}))
    out = work / "export"
    manifest = export_cascade(c, val, out, workdir=work, keep_fp32=True)
    return work, c, val, out, manifest


@pytest.mark.slow
def test_tiny_training_exports_int8_models_that_load(tiny):
    work, _, _, out, manifest = tiny
    assert set(manifest["models"]) == {"hier_sa.init", "hier_sa.ref0", "hier_sa.l1", "hier_sa.l1.ref1",
                                       "hier_sa.l2", "hier_sa.l3", "hier_sa.l3.ref1"}
    assert manifest["models"]["hier_sa.l1"]["inputs"][0]["shape"][1:] == [4, 24, 24]   # the 4 patch levels
    assert manifest["patch_levels"] == [1.0, 2.0, 4.0, 0.5] and manifest["crop"]["fine"] == 128
    for name, entry in manifest["models"].items():
        path = out / entry["file"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"]
        s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        ops = {n.op_type for n in __import__("onnx").load(str(path)).graph.node}
        assert "QuantizeLinear" in ops and "DequantizeLinear" in ops, name  # static QDQ
        _weights_fit_every_x86_kernel(path)
        assert s.get_providers() == ["CPUExecutionProvider"]
    assert set(manifest["b"]) == {"hier_sa.ref0", "hier_sa.l1", "hier_sa.l1.ref1", "hier_sa.l2", "hier_sa.l3",
                                  "hier_sa.l3.ref1"}
    # The narrower stage: a hidden layer of 16 against the layer network's 256.
    params = {k: v["parameters"] for k, v in manifest["models"].items()}
    assert params["hier_sa.l3.ref1"] == params["hier_sa.l1"] > params["hier_sa.l1.ref1"]
    assert manifest["models"]["hier_sa.l1.ref1"]["inputs"][0]["shape"][1:] == [4, 24, 24]
    assert all(0 < b < 2 for b in manifest["b"].values())
    # Checkpoints are numpy archives (no pickle) marked done.
    assert json.loads((work / "ckpt" / "hier_sa.l3.json").read_text())["done"]
    np.load(work / "ckpt" / "hier_sa.init.npz", allow_pickle=False).close()


@pytest.mark.slow
def test_onnx_run_time_reproduces_the_torch_cascade(tiny, tmp_path):
    _, c, val, out, manifest = tiny
    fp32 = tmp_path / "fp32"
    fp32.mkdir()
    m = json.loads(json.dumps(manifest))
    for name, entry in m["models"].items():
        src = out / f"{name}.fp32.onnx"
        shutil.copy(src, fp32 / src.name)
        entry["file"] = src.name
        entry["sha256"] = hashlib.sha256(src.read_bytes()).hexdigest()
    (fp32 / "manifest.json").write_text(json.dumps(m))
    est = HierSA(ModelSet(fp32))
    assert est._stages == {1: ["hier_sa.l1", "hier_sa.l1.ref1"], 2: ["hier_sa.l2"],
                           3: ["hier_sa.l3", "hier_sa.l3.ref1"]}
    x = torch.from_numpy(D.decode_image(val.image[:4]))[:, None]
    fine = torch.from_numpy(D.decode_image(val.fine[:4]))[:, None]
    ref = torch_hier_sa(c, x, fine).numpy()
    for i in range(4):
        got = est._pose(x[i:i + 1].numpy(), {}, fine[i:i + 1].numpy())
        np.testing.assert_allclose(got, ref[i], atol=2e-3)


@pytest.mark.slow
def test_stages_without_the_kinematic_context_train_export_and_run_as_in_the_paper(tiny, tmp_path):
    """`--no-context` (and every model folder from before the context): the finger layers' networks
    take their patches alone, their ONNX files one input, and the run time feeds them so."""
    work, _, val, _, _ = tiny
    torch.manual_seed(0)
    t = Trainer(tmp_path, val, val, batch=8, samples_per_epoch=8, epochs={"default": 1})
    c = Cascade()
    train_hier_sa(t, False, c, context=False)
    assert c.context == set()
    (tmp_path / "cascade.json").write_text(json.dumps({"b": c.b, "holi_hidden": 256, "hidden": {}}))
    out = tmp_path / "export"
    manifest = export_cascade(c, val, out, workdir=tmp_path, keep_fp32=True)
    assert [i["name"] for i in manifest["models"]["hier_sa.l2"]["inputs"]] == ["input"]
    est = HierSA(ModelSet(tmp_path / "fp32"))
    assert est._context_stages == set()
    x = torch.from_numpy(D.decode_image(val.image[:2]))[:, None]
    fine = torch.from_numpy(D.decode_image(val.fine[:2]))[:, None]
    ref = torch_hier_sa(c, x, fine).numpy()
    for i in range(2):
        np.testing.assert_allclose(est._pose(x[i:i + 1].numpy(), {}, fine[i:i + 1].numpy()), ref[i], atol=2e-3)
    # The default, as the module's cascade was trained: every finger stage with the context.
    assert [i["name"] for i in json.loads((work / "export" / "manifest.json").read_text())[
        "models"]["hier_sa.l2"]["inputs"]] == ["input", "context"]


@pytest.mark.slow
def test_tampered_model_is_refused(tiny, tmp_path):
    _, _, _, out, manifest = tiny
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    f = bad / manifest["models"]["hier_sa.l2"]["file"]
    data = bytearray(f.read_bytes())
    data[-10] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256"):
        HierSA(ModelSet(bad))
    with pytest.raises(ModelError, match="manifest"):
        ModelSet(tmp_path / "nowhere")


@pytest.mark.slow
def test_a_finished_stage_asked_for_more_epochs_continues(tiny, tmp_path):
    work, _, val, _, _ = tiny
    from hhpe.models import nets

    shutil.copytree(work / "ckpt", tmp_path / "ckpt")
    calls = []

    def step(d, idx, model):
        calls.append(len(idx))
        out, _ = model(torch.from_numpy(D.decode_image(d.image[idx]))[:, None])
        return (out.view(-1, 6, 3) - torch.from_numpy(d.joints[idx, :6])).square().mean()

    for epochs, trains in ((1, False), (2, True)):
        calls.clear()
        t = Trainer(tmp_path, val, val, batch=8, samples_per_epoch=16, epochs={"default": epochs})
        model = nets.build("hier_sa.init")
        t.fit("hier_sa.init", model, lambda d, i, m=model: step(d, i, m), resume=True)
        meta = json.loads((tmp_path / "ckpt" / "hier_sa.init.json").read_text())
        assert meta["done"] and meta["epoch"] == epochs - 1
        assert len(meta["history"]) == epochs
        # Loaded as trained for 1 epoch; asked for 2, it trains one more (2 batches + validation).
        assert (len([c for c in calls if c == 8]) == 2) == trains


@pytest.mark.slow
def test_restart_lr_gives_the_new_epochs_a_schedule_of_their_own_and_a_resume_keeps_it(tiny, tmp_path, capsys):
    """``hhpe-train --restart-lr``: a finished stage asked for more epochs starts a cosine schedule
    of its own at that rate (recorded in each epoch and the checkpoint); interrupted, a resumed run
    goes on with that schedule, not with the stretched one of a plain continuation."""
    from hhpe.models import nets
    from hhpe.models.cli.train import main as train_main
    from hhpe.models.train import CosineSchedule

    work, _, val, _, _ = tiny
    shutil.copytree(work / "ckpt", tmp_path / "ckpt")
    js = tmp_path / "ckpt" / "hier_sa.init.json"

    def fit(epochs, restart_lr):
        t = Trainer(tmp_path, val, val, batch=8, samples_per_epoch=16, epochs={"default": epochs},
                    restart_lr=restart_lr)
        model = nets.build("hier_sa.init")

        def step(d, idx):
            out, _ = model(torch.from_numpy(D.decode_image(d.image[idx]))[:, None])
            return (out.view(-1, 6, 3) - torch.from_numpy(d.joints[idx, :6])).square().mean()
        t.fit("hier_sa.init", model, step, resume=True)
        return json.loads(js.read_text())

    meta = fit(3, 5e-4)                       # trained 1 epoch (the fixture); 2 more, restarted
    assert [e["peak_lr"] for e in meta["history"][1:]] == [5e-4, 5e-4]
    assert meta["schedule"] == {"peak": 5e-4, "first": 2, "steps": 4, "warmup": 2}
    # As if stopped after its second epoch: a resume without --restart-lr keeps the restart.
    meta.update(done=False, epoch=1, history=meta["history"][:2])
    js.write_text(json.dumps(meta))
    meta = fit(3, None)
    assert meta["done"] and meta["history"][-1]["peak_lr"] == 5e-4 and meta["schedule"]["first"] == 2
    # A plain continuation stretches the old schedule (from step 0, at the run's base rate).
    meta = fit(4, None)
    assert meta["history"][-1]["peak_lr"] == 1e-3 and meta["schedule"] == {"peak": 1e-3, "first": 0, "steps": 8,
                                                                              "warmup": 0}
    s = CosineSchedule(1e-3, 10, 100, warmup=4)
    assert s(10) == pytest.approx(2.5e-4) and s(13) == pytest.approx(1e-3 * 0.5 * (1 + np.cos(np.pi * 3 / 100)))
    assert s(109) < 1e-6
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        train_main(["--workdir", str(tmp_path), "--frames", "0", "--restart-lr", "0"])
    assert e.value.code == 2 and "--restart-lr 0.0: a learning rate in (0, 1]" in capsys.readouterr().err


@pytest.mark.slow
def test_a_checkpoint_from_fewer_input_channels_continues_with_the_new_ones_at_zero(tmp_path):
    """A layer network saved with the paper's three patch levels loads into one with the fine
    level added: the new channel's weights (and Adam moments) start at zero, so it computes what it
    did whatever the new channel holds, and a shape that differs otherwise is refused by name."""
    from hhpe.models import nets
    from hhpe.models.train import load_state, save_state

    torch.manual_seed(1)
    old = nets.HeadsNet(3, nets.PATCH, 5)
    opt = torch.optim.Adam(old.parameters())
    x = torch.randn(4, 3, nets.PATCH, nets.PATCH)
    old(x).square().mean().backward()
    opt.step()
    save_state(tmp_path / "l1", old, opt, {"epoch": 0, "history": [], "done": True})
    new = nets.build("hier_sa.l1")
    new_opt = torch.optim.Adam(new.parameters())
    load_state(tmp_path / "l1", new, new_opt)
    x4 = torch.cat([x, torch.randn(4, 1, nets.PATCH, nets.PATCH)], dim=1)
    with torch.no_grad():
        np.testing.assert_allclose(new(x4).numpy(), old(x).numpy(), atol=1e-6)
    w = new.body[0][0].weight
    assert w.shape[1] == len(nets.PATCH_LEVELS) and not w[:, 3:].any()
    moment = new_opt.state_dict()["state"][0]["exp_avg"]
    assert moment.shape == w.shape and not moment[:, 3:].any() and moment[:, :3].any()
    new(x4).square().mean().backward()
    new_opt.step()
    assert w[:, 3:].abs().sum() > 0   # the new level trains
    with pytest.raises(ValueError, match=r"l1\.npz model/head"):
        load_state(tmp_path / "l1", nets.HeadsNet(3, nets.PATCH, 6), None)


@pytest.mark.slow
def test_a_stage_loaded_as_trained_keeps_its_b_and_one_trained_on_measures_it_again(tiny, tmp_path):
    """Resuming, a trained stage keeps the Φ scale it was trained with (its checkpoint's, or for an
    older checkpoint without one the previous run's cascade.json's) whatever changed before it; a
    stage asked for more epochs measures b again from its new inputs and records it."""
    work, c, val, _, _ = tiny
    shutil.copytree(work / "ckpt", tmp_path / "ckpt")

    def edit(name, fn):
        js = tmp_path / "ckpt" / f"{name}.json"
        meta = json.loads(js.read_text())
        fn(meta)
        js.write_text(json.dumps(meta))

    assert json.loads((work / "ckpt" / "hier_sa.l2.json").read_text())["b"] == c.b["hier_sa.l2"]
    edit("hier_sa.l2", lambda m: m.update(b=0.777))
    edit("hier_sa.l1.ref1", lambda m: m.pop("b"))
    edit("hier_sa.l3", lambda m: m.update(b=0.555))
    t = Trainer(tmp_path, val, val, batch=8, samples_per_epoch=8, epochs={"default": 1, "hier_sa.l3": 2},
                previous_b={"hier_sa.l1.ref1": 0.666})
    again = Cascade()
    train_hier_sa(t, True, again, refine={1: 1, 3: 1}, hidden={1: 16})
    assert again.b["hier_sa.l2"] == 0.777 and again.b["hier_sa.l1.ref1"] == 0.666
    for name in ("hier_sa.ref0", "hier_sa.l1", "hier_sa.l3.ref1"):
        assert again.b[name] == c.b[name], name
    l3 = json.loads((tmp_path / "ckpt" / "hier_sa.l3.json").read_text())
    assert l3["epoch"] == 1 and l3["done"] and 0 < again.b["hier_sa.l3"] == l3["b"] != 0.555


@pytest.mark.slow
def test_the_checkpoints_rebuild_with_their_widths(tiny):
    """load_cascade (re-exporting a work folder) builds each stage with the width it was trained
    with, from cascade.json; the same checkpoint in a network of another width is refused by name."""
    from hhpe.models import nets
    from hhpe.models.export import load_cascade
    from hhpe.models.train import load_state

    work, c, _, _, _ = tiny
    again = load_cascade(work)
    assert set(again.nets) == set(c.nets) and again.hidden == {"hier_sa.l1.ref1": 16} and again.b == c.b
    # ... and with the kinematic context it was trained with (the checkpoints' records say).
    fingers = {n for n in c.nets if n.startswith(("hier_sa.l1", "hier_sa.l2", "hier_sa.l3"))}
    assert again.context == c.context == fingers
    x = torch.randn(5, len(nets.PATCH_LEVELS), nets.PATCH, nets.PATCH)
    ctx = torch.randn(5, nets.CONTEXT)
    with torch.no_grad():
        np.testing.assert_allclose(again.nets["hier_sa.l1.ref1"](x, ctx).numpy(),
                                   c.nets["hier_sa.l1.ref1"](x, ctx).numpy())
    with pytest.raises(ValueError, match=r"hier_sa\.l1\.ref1\.npz model/head"):
        load_state(work / "ckpt" / "hier_sa.l1.ref1", nets.build("hier_sa.l1.ref1", context=True), None)
    with pytest.raises(ValueError, match=r"hier_sa\.l1\.ref1\.npz: not this network's checkpoint .*context\.0\.weight"):
        load_state(work / "ckpt" / "hier_sa.l1.ref1", nets.build("hier_sa.l1.ref1", hidden=16), None)


def test_refinement_widths_are_parsed_and_kept_on_resume():
    import argparse

    from hhpe.models.cli.train import parse_refine
    from hhpe.models.train import resumed_widths

    assert parse_refine("1=1:64,2=2,3=1:128", argparse.ArgumentParser()) == ({1: 1, 2: 2, 3: 1}, {1: 64, 3: 128})
    earlier = {"hidden": {"hier_sa.l1.ref1": 64, "hier_sa.l2.ref1": 32, "holi": 999}}
    assert resumed_widths({2: 48}, earlier) == {1: 64, 2: 48}   # given wins; the rest as trained
    assert resumed_widths({}, {}) == {}


def test_a_resumed_run_keeps_the_refinement_stages_it_trained():
    from hhpe.models.train import resumed_refine

    earlier = {"params": {"hier_sa.init": 1, "hier_sa.l1": 1, "hier_sa.l1.ref1": 1, "hier_sa.l3.ref1": 1,
                          "hier_sa.l3.ref2": 1}}
    assert resumed_refine({}, earlier) == {1: 1, 3: 2}
    assert resumed_refine({1: 0, 2: 1}, earlier) == {1: 0, 2: 1, 3: 2}   # what is given wins
    assert resumed_refine({2: 1}, {}) == {2: 1}


def test_only_the_sized_stages_take_a_width():
    from hhpe.models import nets

    layer = nets.parameter_count(nets.build("hier_sa.l2"))
    assert nets.parameter_count(nets.build("hier_sa.l2.ref1", hidden=64)) < layer
    assert nets.parameter_count(nets.build("hier_sa.l2.ref1")) == layer
    with pytest.raises(ValueError, match=r"'hier_sa\.l2' has a fixed hidden width"):
        nets.build("hier_sa.l2", hidden=64)


@pytest.mark.parametrize("spec", ["4=1", "3=9", "3", "x=1", "1=1:", "1=1:4", "1=1:x", "2=1:64:1"])
def test_a_bad_refine_spec_is_a_usage_error_naming_it(spec, tmp_path, capsys):
    from hhpe.models.cli.train import main

    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(tmp_path), "--refine", spec])
    assert e.value.code == 2 and repr(spec) in capsys.readouterr().err
    assert not (tmp_path / "data").exists()   # refused before rendering anything


@pytest.mark.slow
def test_the_distance_loss_is_the_mean_euclidean_distance_and_moves_to_the_median():
    """`--loss distance` is the evaluation's metric: its value is the mean distance of the points,
    and where the targets disagree (an uncertain finger: three bent, one straight) it settles at
    their geometric median, where mse settles at the mean, between the two."""
    from hhpe.models.train import distance, mse

    a = torch.zeros(2, 3)
    b = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    assert abs(float(distance(a, b)) - 3.5) < 1e-3 and abs(float(mse(a, b)) - 29 / 6) < 1e-6
    targets = torch.tensor([[0.0, 0.0, 0.0]] * 3 + [[1.0, 0.0, 0.0]])
    found = {}
    for name, fn in (("mse", mse), ("distance", distance)):
        x = torch.full((1, 3), 0.5, requires_grad=True)
        opt = torch.optim.Adam([x], lr=0.01)
        for _ in range(1500):
            opt.zero_grad()
            fn(x.expand(4, 3), targets).backward()
            opt.step()
        found[name] = x.detach()[0]
    np.testing.assert_allclose(found["mse"], [0.25, 0, 0], atol=0.01)
    np.testing.assert_allclose(found["distance"], [0, 0, 0], atol=0.01)


def test_the_worst_loss_weighs_each_frames_worst_joint_as_much_as_the_rest():
    """`--loss worst`: half the mean distance, half the mean of each frame's largest. A frame with
    one joint far off costs more than a frame with the same total error spread over its joints,
    where `distance` cannot tell them apart; and its gradient goes to the worst joint."""
    from hhpe.models.train import distance, worst

    z = torch.zeros(1, 5, 3)
    one = torch.zeros(1, 5, 3)
    one[0, 2, 0] = 5.0                      # one finger 5 off
    spread = torch.zeros(1, 5, 3)
    spread[0, :, 1] = 1.0                   # every finger 1 off
    assert abs(float(distance(one, z)) - float(distance(spread, z))) < 1e-3
    assert abs(float(worst(one, z)) - (0.5 * 1.0 + 0.5 * 5.0)) < 1e-3
    assert abs(float(worst(spread, z)) - 1.0) < 1e-3
    # Two frames: the mean distance is 1 over both, the worst joints 5 and 1: the max is per frame
    # (over the whole batch it would be 5).
    both = torch.cat([one, spread])
    assert abs(float(worst(both, torch.zeros(2, 5, 3))) - (0.5 * 1.0 + 0.5 * 3.0)) < 1e-3
    x = one.clone().requires_grad_(True)
    worst(x, z).backward()
    g = x.grad[0].norm(dim=-1)
    assert g[2] > 5 * g[[0, 1, 3, 4]].max()


@pytest.mark.slow
def test_a_stage_continued_with_another_loss_records_each_epochs_loss(tiny, tmp_path):
    work, _, val, _, _ = tiny
    from hhpe.models.export import _stage_history
    from hhpe.models.train import train_hier_sa

    shutil.copytree(work / "ckpt", tmp_path / "ckpt")
    t = Trainer(tmp_path, val, val, batch=8, samples_per_epoch=8, epochs={"default": 1, "hier_sa.l2": 2},
                loss="distance")
    train_hier_sa(t, True, Cascade(), refine={1: 1, 3: 1}, hidden={1: 16})
    meta = json.loads((tmp_path / "ckpt" / "hier_sa.l2.json").read_text())
    assert [e["loss"] for e in meta["history"]] == ["mse", "distance"] and meta["done"]
    assert _stage_history(tmp_path, "hier_sa.l2")["loss_epochs"] == {"mse": 1, "distance": 1}
    # The stages loaded as trained are untouched: one epoch of mse.
    assert _stage_history(tmp_path, "hier_sa.l1")["loss_epochs"] == {"mse": 1}


def test_an_unknown_loss_is_a_usage_error(tmp_path, capsys):
    from hhpe.models.cli.train import main

    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(tmp_path), "--loss", "huber"])
    assert e.value.code == 2 and "'huber'" in capsys.readouterr().err
    assert not (tmp_path / "data").exists()


@pytest.mark.slow
def test_a_resumed_run_loads_the_predictions_of_the_stages_it_does_not_train(tiny, tmp_path, caplog):
    """Each stage's predictions are cached beside its checkpoint under a digest of the data and of
    every stage up to it: resuming, the stages before the first one that trains load theirs (the
    same numbers the cascade computes); from that stage on they are predicted again; an unreadable
    cache file is predicted again and replaced."""
    work, c, val, _, _ = tiny
    cache = {n: np.load(work / "ckpt" / f"{n}.pred.npz", allow_pickle=False) for n in
             ("hier_sa.ref0", "hier_sa.l1", "hier_sa.l1.ref1", "hier_sa.l2", "hier_sa.l3")}
    assert not (work / "ckpt" / "hier_sa.l3.ref1.pred.npz").exists()   # the last stage: nothing trains on it
    x = torch.from_numpy(D.decode_image(val.image[:4]))[:, None]
    fine = torch.from_numpy(D.decode_image(val.fine[:4]))[:, None]
    ref = torch_hier_sa(c, x, fine).numpy()
    np.testing.assert_allclose(cache["hier_sa.ref0"]["val"][:4], ref[:, :6], atol=1e-4)
    np.testing.assert_allclose(cache["hier_sa.l1.ref1"]["val"][:4], ref[:, 6:11], atol=1e-4)
    np.testing.assert_allclose(cache["hier_sa.l2"]["val"][:4], ref[:, 11:16], atol=1e-4)

    shutil.copytree(work / "ckpt", tmp_path / "ckpt")
    (tmp_path / "ckpt" / "hier_sa.l1.pred.npz").write_bytes(b"not an npz")
    caplog.set_level(logging.INFO, logger="hhpe")
    train = D.Dataset.load([D.render_chunk(D.ChunkSpec("nyu", 7, 0, 48), work / "data")])   # already there
    t = Trainer(tmp_path, train, val, batch=8, samples_per_epoch=8,
                epochs={"default": 1, "hier_sa.l2": 2, "hier_sa.l3.ref1": 2})
    train_hier_sa(t, True, Cascade(), refine={1: 1, 3: 1}, hidden={1: 16})
    err = "\n".join(caplog.messages)   # the library logs its progress (hhpe-train shows it on stderr)
    loaded = {n for n in cache if f"{n}: predictions loaded" in err}
    assert loaded == {"hier_sa.ref0", "hier_sa.l1.ref1"}, err
    assert "hier_sa.l1.pred.npz is unreadable" in err
    again = np.load(tmp_path / "ckpt" / "hier_sa.l1.pred.npz", allow_pickle=False)
    assert str(again["key"]) == str(cache["hier_sa.l1"]["key"])
    np.testing.assert_allclose(again["val"], cache["hier_sa.l1"]["val"], atol=1e-6)
    # l2 trained one more epoch: its key, and every later stage's, changed.
    for n in ("hier_sa.l2", "hier_sa.l3"):
        assert str(np.load(tmp_path / "ckpt" / f"{n}.pred.npz")["key"]) != str(cache[n]["key"]), n


@pytest.mark.slow
def test_no_predictions_are_made_after_the_last_stage_that_trains(tiny, tmp_path, caplog):
    """Only the initialiser trains: no stage's predictions are needed, none are made or read."""
    work, _, val, _, _ = tiny
    shutil.copytree(work / "ckpt", tmp_path / "ckpt")
    for f in (tmp_path / "ckpt").glob("*.pred.npz"):
        f.unlink()
    caplog.set_level(logging.INFO, logger="hhpe")
    t = Trainer(tmp_path, val, val, batch=8, samples_per_epoch=8, epochs={"default": 1, "hier_sa.init": 2})
    c = Cascade()
    train_hier_sa(t, True, c, refine={1: 1, 3: 1}, hidden={1: 16})
    err = "\n".join(caplog.messages)
    assert "hier_sa.init: epoch 2" in err and "predictions" not in err
    assert not list((tmp_path / "ckpt").glob("*.pred.npz"))
    assert len(c.nets) == 7   # every stage is still in the cascade (loaded), for the export


def _tolerance(w: torch.Tensor) -> float:
    """Half a step of the export's coarsest grid (int7: -64…64; uint8's over the channel's range is
    finer) over ``w``'s range: the most, per tensor (per-channel grids are finer), dequantised
    weights may differ from fp32 ones."""
    return 0.5 * float(w.abs().max()) / 64 + 1e-6


@pytest.mark.slow
def test_checkpoints_from_exported_models_give_back_the_networks(tiny, tmp_path, caplog):
    """`--from-models`: the fp32 export's networks come back exactly, the INT8 ones within half a
    quantisation step; b, the sized stages' widths and the epochs come from the manifest, and a
    stage asked for more epochs continues from the imported weights."""
    from hhpe.models import nets
    from hhpe.models.from_onnx import checkpoints_from_models
    from hhpe.models.train import load_state

    work, c, val, out, manifest = tiny
    for folder, exact in ((work / "fp32", True), (out, False)):
        dest = tmp_path / folder.name
        written = checkpoints_from_models(folder, dest)
        assert sorted(written) == sorted(manifest["models"])
        cascade = json.loads((dest / "cascade.json").read_text())
        assert cascade["b"] == manifest["b"] and cascade["hidden"] == {"hier_sa.l1.ref1": 16}
        assert cascade["context"] == sorted(c.context)   # the stages whose files take the context
        for name, trained in c.nets.items():
            model = nets.build(name, hidden=cascade["hidden"].get(name), context=name in c.context)
            meta = load_state(dest / "ckpt" / name, model, None)
            assert meta["done"] and meta["epoch"] == 0 and meta.get("b") == manifest["b"].get(name)
            assert meta["context"] == (name in c.context)
            assert [e["loss"] for e in meta["history"]] == ["mse"]
            assert meta["from_models"]["sha256"] == json.loads((folder / "manifest.json").read_text())[
                "models"][name]["sha256"]
            for k, w in trained.state_dict().items():
                got = model.state_dict()[k]
                if exact:
                    assert torch.equal(got, w), (name, k)
                else:
                    assert float((got - w).abs().max()) <= _tolerance(w), (name, k)
    # An existing checkpoint is kept; more epochs of one stage train from the imported weights.
    assert checkpoints_from_models(out, tmp_path / "export") == []
    caplog.set_level(logging.INFO, logger="hhpe")
    t = Trainer(tmp_path / "export", val, val, batch=8, samples_per_epoch=8, epochs={"default": 1, "hier_sa.l3": 2})
    train_hier_sa(t, True, Cascade(), refine={1: 1, 3: 1}, hidden={1: 16})
    err = "\n".join(caplog.messages)
    assert "hier_sa.l3: trained 1 epochs, continuing to 2" in err and "hier_sa.l2: trained (1 epochs), loaded" in err
    meta = json.loads((tmp_path / "export" / "ckpt" / "hier_sa.l3.json").read_text())
    assert len(meta["history"]) == 2 and meta["history"][0]["imported"] and "imported" not in meta["history"][1]


@pytest.mark.slow
def test_hhpe_train_from_models_takes_the_folders_stages(tiny, tmp_path, capsys):
    """`hhpe-train --from-models`: the refinement stages (and their widths) of the folder, without
    --refine; nothing trains when every stage has its epochs. A folder without a manifest is a
    usage error naming it."""
    from hhpe.models.cli.train import main

    _, _, _, out, _ = tiny
    work = tmp_path / "w"
    assert main(["--workdir", str(work), "--frames", "8", "--val-frames", "8", "--variants", "hier_sa",
                 "--epochs", "default=1", "--from-models", str(out)]) == 0
    err = capsys.readouterr().err
    for name in ("hier_sa.init", "hier_sa.l1.ref1", "hier_sa.l3.ref1"):
        assert f"{name}: trained (1 epochs), loaded" in err
    cascade = json.loads((work / "cascade.json").read_text())
    assert cascade["hidden"] == {"hier_sa.l1.ref1": 16}
    assert cascade["continued_from"]["models"] == str(out)   # what the networks were trained on before
    # Resumed there without --from-models, a stage trained on: still continued from the folder.
    assert main(["--workdir", str(work), "--frames", "8", "--val-frames", "8", "--variants", "hier_sa",
                 "--epochs", "default=1,hier_sa.l3.ref1=2", "--samples-per-epoch", "16", "--resume",
                 "--refine", "1=1:16,3=1"]) == 0
    assert "hier_sa.l3.ref1: epoch 2" in capsys.readouterr().err
    assert json.loads((work / "cascade.json").read_text())["continued_from"] == cascade["continued_from"]
    # A refinement stage asked for at another width is not imported: it trains from scratch at it.
    narrow = tmp_path / "n"
    assert main(["--workdir", str(narrow), "--frames", "8", "--val-frames", "8", "--variants", "hier_sa",
                 "--epochs", "default=1", "--samples-per-epoch", "16", "--from-models", str(out),
                 "--refine", "1=1:24"]) == 0
    err = capsys.readouterr().err
    assert "hier_sa.l1.ref1: not imported" in err and "builds 24" in err and "hier_sa.l1.ref1: epoch 1" in err
    assert "hier_sa.l3.ref1: trained (1 epochs), loaded" in err
    assert json.loads((narrow / "cascade.json").read_text())["hidden"] == {"hier_sa.l1.ref1": 24}
    meta = json.loads((narrow / "ckpt" / "hier_sa.l1.ref1.json").read_text())
    assert "from_models" not in meta and not any(e.get("imported") for e in meta["history"])
    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(tmp_path / "v"), "--from-models", str(tmp_path / "nowhere")])
    assert e.value.code == 2 and str(tmp_path / "nowhere") in capsys.readouterr().err


@pytest.mark.slow
def test_hhpe_train_frames_0_exports_a_model_folder_again(tiny, tmp_path, capsys):
    """`--frames 0 --from-models DIR --export OUT`: no training data, the networks of DIR exported
    and quantised again (the same INT8 weights: the grid of DIR's weights is found again), the
    manifest's training record DIR's. A stage asked for more epochs is a usage error naming it."""
    import onnx
    from onnx import numpy_helper

    from hhpe.models.cli.train import main

    _, _, _, out, manifest = tiny
    # A folder whose networks had been trained on before (its record's continued_from).
    shutil.copytree(out, tmp_path / "dir")
    out = tmp_path / "dir"
    manifest = {**manifest, "training": {"train_frames": 123, "val_frames": 8, "continued_from": {"train_frames": 7},
                                         "data": [{"preset": "nyu", "seed": 100, "start": 0, "count": 123}]}}
    (out / "manifest.json").write_text(json.dumps(manifest))
    work = tmp_path / "w"
    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(work), "--frames", "0", "--val-frames", "8", "--variants", "hier_sa",
              "--epochs", "default=1,hier_sa.l2=2", "--from-models", str(out)])
    assert e.value.code == 2 and "hier_sa.l2 not trained" in capsys.readouterr().err
    assert not (work / "data").exists()
    assert main(["--workdir", str(work), "--frames", "0", "--val-frames", "8", "--variants", "hier_sa",
                 "--epochs", "default=1", "--from-models", str(out), "--export", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / "manifest.json").read_text())
    assert set(again["models"]) == set(manifest["models"]) and again["b"] == manifest["b"]
    assert again["training"]["data"] == manifest["training"]["data"]
    assert again["training"]["continued_from"] == {"train_frames": 7}
    # Exported again from the work folder alone (--resume): still the folder's record.
    assert main(["--workdir", str(work), "--frames", "0", "--val-frames", "8", "--variants", "hier_sa",
                 "--epochs", "default=1", "--resume", "--export", str(tmp_path / "third")]) == 0
    third = json.loads((tmp_path / "third" / "manifest.json").read_text())
    assert third["training"] == again["training"]
    for name, entry in again["models"].items():
        def weights(folder, file):
            return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(folder / file)).graph.initializer
                    if t.name.endswith("weight_quantized")}
        new, old = weights(tmp_path / "again", entry["file"]), weights(out, manifest["models"][name]["file"])
        assert new.keys() == old.keys()
        for k in new:
            if entry["weights"] == "int7":   # symmetric: the same grid exactly
                np.testing.assert_array_equal(new[k], old[k], err_msg=f"{name} {k}")
            else:   # uint8's zero point is rounded again: a step at most
                assert np.abs(new[k].astype(int) - old[k].astype(int)).max() <= 1, (name, k)
