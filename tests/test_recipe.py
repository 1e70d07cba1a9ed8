"""Recipes (``--config FILE.toml``): the shipped files are the commands that made the shipped models,
and a bad recipe is a typed error that names the file and the key."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest

from hhpe.models.cli.train import build_parser as train_parser
from hhpe.models.cli.train import main as train_main
from hhpe.models.cli.train import parse_refine
from hhpe.models.train import data_specs, refine_of, stage_names
from hhpe.pipeline.cli.eval import build_parser as eval_parser
from hhpe.pipeline.cli.eval import eval_main
from hhpe.pipeline.cli.recipe import ConfigError, load_recipe, parse_with_config

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "models" / "recipes"
MANIFEST = json.loads((REPO / "models" / "weights" / "manifest.json").read_text())
#: The shipped networks' last training round, as it was run (docs/training.md).
SHIPPED_ROUND = (
    "hhpe-train --workdir WORK --frames 80000 --variants hier_sa --from-models models/weights --hand left "
    "--emitter other --domain classic,wide --epochs hier_sa.init=32,hier_sa.ref0=20,hier_sa.l1=49,"
    "hier_sa.l1.ref1=34,hier_sa.l2=48,hier_sa.l2.ref1=34,hier_sa.l3=48,hier_sa.l3.ref1=34 --restart-lr 3e-4 "
    "--loss worst --export WORK/export")


def _train(argv: list[str]):
    return parse_with_config(train_parser(), argv)


def _epochs(spec: str) -> dict[str, int]:
    return {k: int(v) for k, v in (item.split("=") for item in spec.split(","))}


def test_the_shipped_recipe_is_the_command_line_of_the_shipped_round():
    from_file = _train(["--config", str(RECIPES / "shipped.toml"), "--workdir", "WORK", "--export", "WORK/export"])
    assert from_file == _train(shlex.split(SHIPPED_ROUND)[1:])


def test_the_shipped_recipe_trains_what_the_manifest_says_the_shipped_networks_had():
    args = _train(["--config", str(RECIPES / "shipped.toml"), "--workdir", "WORK"])
    # The same frames (the manifest lists every chunk: preset, seed, hand, emitter), the hand it records.
    train, val = data_specs(args.frames, args.val_frames, hand=args.hand, emitter=args.emitter, domain=args.domain)
    assert json.loads(json.dumps([s.__dict__ for s in train + val])) == MANIFEST["training"]["data"]
    assert args.hand == MANIFEST["hand"]
    # Every Hier_SA network of the folder it continues, to the epochs the manifest counts, the last with this loss.
    shipped = {k: v["training"] for k, v in MANIFEST["models"].items()}
    stages = stage_names(args.variants.split(","), refine_of(shipped))
    assert _epochs(args.epochs) == {s: shipped[s]["epochs"] for s in stages}
    assert all(shipped[s]["loss_epochs"].get(args.loss, 0) > 0 for s in stages)
    assert args.from_models == Path("models/weights")


def test_the_from_scratch_recipe_is_the_shipped_cascade_before_its_last_round():
    args = _train(["--config", str(RECIPES / "from-scratch.toml"), "--workdir", "WORK"])
    last = _train(["--config", str(RECIPES / "shipped.toml"), "--workdir", "WORK"])
    shipped = {k: v["training"] for k, v in MANIFEST["models"].items()}
    refine, widths = parse_refine(args.refine, train_parser())
    assert refine == refine_of(shipped) and widths == {1: 64, 2: 112, 3: 112}
    assert set(stage_names(args.variants.split(","), refine)) == set(shipped)
    before, after = _epochs(args.epochs), _epochs(last.epochs)
    # The last round gave each Hier_SA network two more epochs; the baselines are as they were trained.
    assert {s: before[s] + 2 for s in after} == after
    assert {s: before[s] for s in shipped if s not in after} == {s: e["epochs"] for s, e in shipped.items()
                                                                 if s not in after}
    assert args.hand == MANIFEST["hand"] and args.resume is True


def test_the_main_evaluation_recipe_is_the_command_the_manifest_recorded():
    recorded = shlex.split(MANIFEST["evaluation"]["main"]["command"])
    assert recorded[0] == "hhpe-eval"
    from_file = parse_with_config(eval_parser(), ["--config", str(RECIPES / "eval-main.toml")])
    assert from_file == parse_with_config(eval_parser(), recorded[1:])


def test_the_command_line_overrides_the_recipe(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text('workdir = "W"\nframes = 500\nloss = "worst"\nresume = true\nno-context = true\n'
                      'restart_lr = 1\n')
    args = _train(["--config", str(recipe), "--frames", "7", "--workdir", "V"])
    assert (args.frames, args.workdir, args.loss, args.resume, args.context) == (7, Path("V"), "worst", True, False)
    assert args.restart_lr == 1.0 and isinstance(args.restart_lr, float)
    # A required option the recipe gives need not be typed.
    assert _train(["--config", str(recipe)]).workdir == Path("W")
    # A repeatable option on the command line replaces the recipe's list; a single string is a list of one.
    recipe.write_text('source = ["synthetic:nyu-test", "synthetic:full-test"]\n')
    got = parse_with_config(eval_parser(), ["--config", str(recipe), "--source", "replay:nyu"])
    assert got.source == ["replay:nyu"]
    recipe.write_text('source = "synthetic:nyu-test"\nframes = 20\n')
    got = parse_with_config(eval_parser(), ["--config", str(recipe)])
    assert (got.source, got.frames) == (["synthetic:nyu-test"], 20)


def test_without_the_required_option_anywhere_the_command_line_says_so(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("frames = 5\n")
    with pytest.raises(SystemExit) as e:
        _train(["--config", str(recipe)])
    assert e.value.code == 2


@pytest.mark.parametrize(("text", "key", "says"), [
    ("frame = 100\n", "frame", "did you mean 'frames'"),
    ("config = 'other.toml'\n", "config", "unknown key"),
    ("help = true\n", "help", "unknown key"),
    ('frames = "60000"\n', "frames", "takes an integer, not a TOML string"),
    ("frames = true\n", "frames", "takes an integer, not a TOML boolean"),
    ("frames = 6.5\n", "frames", "takes an integer, not a TOML float"),
    ('restart-lr = "2e-4"\n', "restart-lr", "takes a number"),
    ("resume = 1\n", "resume", "is a flag, true or false"),
    ('hand = "middle"\n', "hand", "one of"),
    ("loss = 3\n", "loss", "takes a string"),
    ("from-models = ['a']\n", "from-models", "not a TOML array"),
    ("[train]\nframes = 5\n", "train", "unknown key"),
    ("restart-lr = 1e-4\nrestart_lr = 2e-4\n", "restart_lr", "given twice"),
])
def test_a_bad_key_is_a_typed_error_naming_the_file_and_the_key(tmp_path, text, key, says):
    recipe = tmp_path / "bad.toml"
    recipe.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_recipe(recipe, train_parser())
    assert str(e.value).startswith(f"{recipe}: ") and key in str(e.value) and says in str(e.value), str(e.value)
    assert e.value.path == recipe


def test_a_missing_or_broken_file_is_a_typed_error_naming_it(tmp_path):
    with pytest.raises(ConfigError, match="no such recipe file"):
        load_recipe(tmp_path / "none.toml", train_parser())
    broken = tmp_path / "broken.toml"
    broken.write_text("frames = = 3\n")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML \(.*line 1"):
        load_recipe(broken, train_parser())


@pytest.mark.parametrize("main", [train_main, eval_main], ids=["hhpe-train", "hhpe-eval"])
def test_the_commands_report_a_bad_recipe_in_one_line_before_any_work(tmp_path, capsys, main):
    recipe = tmp_path / "bad.toml"
    recipe.write_text("epoch = 'default=1'\n")
    with pytest.raises(SystemExit) as e:
        main(["--config", str(recipe)] + (["--workdir", str(tmp_path / "w")] if main is train_main else []))
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"error: {recipe}: unknown key 'epoch'" in err and "Traceback" not in err
    assert not (tmp_path / "w").exists()
