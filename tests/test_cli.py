"""``hapticwam``: every bad argument or input is one line on stderr with exit status 2; bugs keep
their traceback."""
import pytest

from hapticwam import cli

ROOT = cli.Path(__file__).resolve().parents[1]
CKPTS = ROOT / "data_samples" / "checkpoints"
DATA = ROOT / "data_samples" / "dataset"

# (argv, a phrase the one line must hold); every case fails before any simulation or training runs
BAD_ARGUMENTS = [
    ([], "the following arguments are required: command"),
    (["bogus"], "invalid choice: 'bogus'"),
    (["collect"], "required: --nominal, --out"),
    (["collect", "--nominal", "-1", "--out", "{tmp}/c"], "--nominal: -1: expected an integer >= 0"),
    (["collect", "--nominal", "x", "--out", "{tmp}/c"], "--nominal: 'x' is not an integer"),
    (["collect", "--nominal", "1", "--workers", "0", "--out", "{tmp}/c"], "--workers: 0: expected an integer >= 1"),
    (["collect", "--nominal", "1", "--task", "eggs", "--out", "{tmp}/c"], "--task 'eggs': unknown task"),
    (["collect", "--nominal", "1", "--profile", "nope", "--out", "{tmp}/c"], "--profile 'nope': unknown profile"),
    (["validate"], "required: dir"),
    (["study", "expert", "--seeds", "120-101"], "--seeds '120-101': no seeds"),
    (["study", "expert", "--seeds", "a-b"], "--seeds 'a-b': expected A-B"),
    (["study", "sideways"], "invalid choice: 'sideways'"),
    (["study", "touch", "--seeds", "5-12"], "--calib-seeds '1-10': shares seeds [5, 6, 7, 8, 9, 10] with --seeds"),
    (["study", "touch", "--calib-seeds", "x"], "--calib-seeds 'x': expected A-B"),
    (["study", "pinch"], "give at least one --data"),
    (["study", "pinch", "--data", "x={tmp}/nowhere"], "nowhere/manifest.json not found"),
    (["study", "pinch", "--data", f"a={DATA}", "--data", f"a={DATA}"], "the label 'a' is given twice"),
    (["tour", "--profile", "nope", "--out", "{tmp}/t"], "--profile 'nope': unknown profile"),
    (["pretrain", "--data", "{tmp}/none", "--out", "{tmp}/p"], "none/manifest.json: no manifest"),
    (["train-teacher", "--data", str(DATA), "--backbone", str(CKPTS / "teacher"), "--out", "{tmp}/t"],
     "a 'teacher' checkpoint, but a 'backbone' checkpoint was expected"),
    (["distill", "--teacher", "{tmp}/none", "--data", str(DATA), "--out", "{tmp}/s"], "none: no checkpoint directory"),
    (["train-dp", "--data", "{tmp}/none", "--out", "{tmp}/d"], "none/manifest.json: no manifest"),
    (["rollout", "--policy", str(CKPTS / "backbone"), "--task", "egg", "--seeds", "101", "--out", "{tmp}/r"],
     "a 'backbone' checkpoint"),
    (["rollout", "--policy", str(CKPTS / "student"), "--task", "egg", "--seeds", "120-101", "--out", "{tmp}/r"],
     "--seeds '120-101': no seeds"),
    (["report", "{tmp}"], "trials.csv: no such file"),
    (["evaluate", "--model", f"student={CKPTS / 'backbone'}", "--out", "{tmp}/e"], "a 'backbone' checkpoint"),
    (["evaluate", "--model", "a={tmp}/none", "--out", "{tmp}/e"], "none: no checkpoint directory here"),
    (["evaluate", "--model", f"s={CKPTS / 'student'}", "--profile", "nope", "--out", "{tmp}/e"], "unknown profile"),
    (["evaluate", "--model", f"s={CKPTS / 'student'}", "--seeds", "120-101", "--out", "{tmp}/e"], "no seeds"),
    (["evaluate", "--out", "{tmp}/e"], "required: --model"),
    (["ablate", "--student", "{tmp}/none", "--out", "{tmp}/a", "--probe-only"], "none"),
    (["ablate", "--student", str(CKPTS / "student"), "--out", "{tmp}/a", "--starts", "0"], "--starts: 0: expected an integer >= 1"),
    (["ablate", "--student", str(CKPTS / "student"), "--out", "{tmp}/a", "--tasks", "x"], "unknown task"),
    (["ladder", "--data", "{tmp}/none", "--out", "{tmp}/l"], "none/manifest.json: no manifest"),
    (["ladder", "--data", str(DATA), "--out", "{tmp}/l", "--profile", "nope"], "unknown profile"),
    (["ladder", "--data", str(DATA), "--out", "{tmp}/l", "--model", f"dp={CKPTS / 'backbone'}"], "a 'backbone'"),
    (["ladder", "--data", str(DATA), "--out", "{tmp}/l", "--dagger-rounds", "-1"],
     "--dagger-rounds: -1: expected an integer >= 0"),
    (["view", "--replay", "{tmp}/none.npz"], "none.npz: no such file"),
    (["view", "--policy", "{tmp}/none", "--seconds", "1"], "none"),
    (["view", "--port", "eighty"], "invalid int value: 'eighty'"),
    (["quickstart", "--profile", "nope", "--out", "{tmp}/q"], "--profile 'nope': unknown profile"),
    (["quickstart", "--out", "{tmp}/q", "--set", "dagger.rounds=-1"], "DaggerConfig.rounds must be an integer >= 0"),
    (["quickstart", "--out", "{tmp}/q", "--set", "dagger.seeds_per_task=2000"], "seeds_per_task must be <= 1000"),
    (["train-readout", "--model", str(CKPTS / "student"), "--data", str(DATA), "--out", "{tmp}/r", "--close-windows",
      "-2"], "--close-windows: -2: expected an integer >= 0"),
    (["train-readout", "--model", str(CKPTS / "student"), "--data", str(DATA), "--out", "{tmp}/r"],
     "already has an action readout"),
    (["train-readout", "--model", str(CKPTS / "student"), "--data", str(DATA), "--out", "{tmp}/r", "--relabel-grip"],
     "readout.relabel_rollouts relabels rollout datasets: give them (--rollouts DIR ...)"),
    (["train-dp", "--data", str(DATA), "--out", "{tmp}/d", "--set", "model.nope=1"], "ModelConfig has no field 'nope'"),
    (["train-dp", "--data", str(DATA), "--out", "{tmp}/d", "--set", "modle.lora_rank=8"], "no section 'modle'"),
    (["train-dp", "--data", str(DATA), "--out", "{tmp}/d", "--set", "model.lora_rank=0"], "lora_rank must be >= 1"),
    (["train-dp", "--data", str(DATA), "--out", "{tmp}/d", "--set", "model.lora_rank=x"], "expects a int"),
    (["train-dp", "--data", str(DATA), "--out", "{tmp}/d", "--set", "lora_rank"], "SECTION.FIELD=VALUE"),
    (["evaluate", "--model", f"s={CKPTS / 'student'}", "--out", "{tmp}/e", "--set", "eval.nope=1"], "no field 'nope'"),
    (["rollout", "--policy", str(CKPTS / "student"), "--task", "egg", "--out", "{tmp}/r", "--set", "policy.veto=2"],
     "policy.veto expects a bool"),
]


@pytest.mark.parametrize("argv,phrase", BAD_ARGUMENTS, ids=[" ".join(a[:3]) or "(none)" for a, _ in BAD_ARGUMENTS])
def test_every_bad_argument_is_one_line_and_status_2(argv, phrase, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HAPTICWAM_PROFILE", "ci")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("hapticwam") and phrase in lines[0], lines[0]
    assert "Traceback" not in err


def test_a_bad_checkpoint_for_evaluate_is_refused_before_any_trial(tmp_path):
    assert cli.main(["evaluate", "--model", f"student={CKPTS / 'backbone'}", "--out", str(tmp_path / "e")]) == 2
    assert not (tmp_path / "e").exists()


def test_a_bug_keeps_its_traceback(monkeypatch):
    def broken(args):
        raise ValueError("a bug, not bad input")
    from hapticwam.data import validate
    monkeypatch.setattr(validate, "run", broken)
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["validate", "x"])


def test_help_still_exits_0(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["collect", "--help"])
    assert e.value.code == 0 and "--nominal" in capsys.readouterr().out


def test_argparse_is_left_as_it_was(capsys):
    import argparse
    cli.main(["bogus"])
    with pytest.raises(SystemExit) as e:                     # outside the command, argparse exits as usual
        argparse.ArgumentParser(prog="x").parse_args(["--nope"])
    assert e.value.code == 2


def test_seed_ranges():
    from hapticwam.cliargs import seed_range
    assert seed_range("101-103") == [101, 102, 103]
    assert seed_range("7,9") == [7, 9]
    for bad in ("120-101", "", "1-", "a"):
        with pytest.raises(cli.UsageError, match="--seeds"):
            seed_range(bad)


def test_every_command_registers_a_parser_and_run_and_has_one_entry_point(capsys):
    """Each sub-command's module registers ``add_parser`` and ``run`` (the bench pattern) and
    ``hapticwam`` is the one way to run it: no module keeps a ``main()`` of its own."""
    import importlib
    for name, module in cli.COMMANDS.items():
        if isinstance(module, str):
            mod = importlib.import_module(module)
            assert callable(mod.add_parser) and callable(mod.run) and not hasattr(mod, "main"), module
        with pytest.raises(SystemExit) as e:
            cli.main([name, "--help"])
        assert e.value.code == 0 and f"usage: hapticwam {name}" in capsys.readouterr().out


def test_set_reaches_the_stage_and_the_run_records_the_resolved_config(tmp_path, monkeypatch):
    """``--set model.lora_rank=8`` reaches the stage as ``config=``; the run directory records the
    config it ran with."""
    import json
    from hapticwam.configs import get_profile
    from hapticwam.train import teacher
    seen = {}

    def fake_train_teacher(data, backbone, out, config=None, **kw):
        seen["config"] = config
        return {}
    monkeypatch.setattr(teacher, "train_teacher", fake_train_teacher)
    assert cli.main(["train-teacher", "--data", str(DATA), "--backbone", "b", "--out", str(tmp_path / "t"),
                     "--profile", "ci", "--set", "model.lora_rank=8", "--set", "policy.veto=false"]) == 0
    assert seen["config"] == get_profile("ci").replace("model", lora_rank=8).replace("policy", veto=False)
    # a real (tiny) run: Diffusion Policy on the sample dataset, 2 updates
    out = tmp_path / "dp"
    assert cli.main(["train-dp", "--data", str(DATA), "--out", str(out), "--profile", "ci",
                     "--set", "baseline.steps=2", "--set", "baseline.warmup=1", "--set", "baseline.eval_every=2",
                     "--set", "baseline.ckpt_every=2", "--set", "baseline.eval_batches=1"]) == 0
    ran = get_profile("ci").override(["baseline.steps=2", "baseline.warmup=1", "baseline.eval_every=2",
                                      "baseline.ckpt_every=2", "baseline.eval_batches=1"])
    stored = json.loads((out / "config.json").read_text())["config"]["experiment"]
    assert stored == json.loads(json.dumps(ran.to_dict()))
    assert json.loads((out / "report.json").read_text())["steps"] == 2


def test_library_errors_for_profiles_and_unevaluable_kinds_are_workbench_errors(tmp_path):
    import pytest
    from hapticwam.configs import get_profile
    from hapticwam.errors import WorkbenchError
    from hapticwam.eval.trials import load_eval_policies
    from hapticwam.checkpoint import CheckpointError
    with pytest.raises(WorkbenchError, match="unknown profile 'nope'"):
        get_profile("nope")
    with pytest.raises(CheckpointError, match="cannot be evaluated"):
        load_eval_policies("b", CKPTS / "backbone", ["intact"], get_profile("ci").policy)


def test_train_locator_bad_arguments(tmp_path, capsys):
    from hapticwam.cli import main
    assert main(["train-locator", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "l")]) == 2
    assert "no manifest" in capsys.readouterr().err
    assert main(["train-locator", "--data", str(DATA), "--out", str(tmp_path / "l"), "--profile", "nope"]) == 2
    assert "unknown profile" in capsys.readouterr().err


def test_study_pinch_prints_the_table_and_writes_the_pinches_and_plot(tmp_path, capsys):
    from hapticwam.eval.pinch_signal import read_pinches_csv
    argv = ["study", "pinch", "--data", f"demos={DATA}", "--csv", str(tmp_path / "p.csv"), "--plot",
            str(tmp_path / "p.png"), "--json", str(tmp_path / "p.json")]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "closing mm/s" in out and "demos" in out and "carton" in out
    assert (tmp_path / "p.png").stat().st_size > 0 and (tmp_path / "p.json").is_file()
    assert set(read_pinches_csv(tmp_path / "p.csv")) == {"demos"}
