"""The `actvla` command line: bad input ends with exit status 2 and a message naming the fix."""
from __future__ import annotations

import json

import pytest

from actvla.cli import main


@pytest.mark.parametrize(
    "argv, message",
    [
        (["originals", "--suite", "libero_nowhere"], "unknown suite 'libero_nowhere'"),
        (["originals", "--suite", "libero_goal", "--task", "juggle the plates"], "unknown task 'juggle the plates'"),
        (["originals", "--suite", "libero_goal", "--task", "turn on the stove"], "cannot record 'turn on the stove': the scripted demonstrator cannot do it"),
        (["compose"], "give at least one --suite"),
        (["train", "--dataset", "/tmp", "--threads", "0"], "num_threads is 0: torch needs at least 1 thread"),
        (["train"], "no scripted/ingested datasets under"),
        (["audit"], "no manifest at"),
        (["evaluate", "--suite", "libero_goal"], "no checkpoint in"),
        (["latents"], "no checkpoint in"),
        (["latents", "--ood-suite", "/tmp"], "'/tmp' is a directory, not a composed suite of this workspace"),
        (["synthesize", "--ood-suite", "/tmp"], "give the suite's name as `actvla compose` wrote it"),
        (["iterate", "--ood-suite", "libero_goal_ood"], "no checkpoint in"),
        (["synthesize", "--ood-suite", "libero_goal_ood", "--strategy", "none", "--set", "strategy.lam=4"],
         "steering strategy 'none' has no parameter 'lam'; its parameters: none"),
        (["synthesize", "--ood-suite", "libero_goal_ood", "--strategy", "relabel", "--set", "strategy.scale=2"],
         "steering strategy 'relabel' has no parameter 'scale'; its parameters: lift_m, backdrop, grasp_map, hide_a_object"),
        (["synthesize", "--ood-suite", "libero_goal_ood", "--set", "scale=2"], "setting 'scale=2' is not strategy.KEY=VALUE"),
        (["synthesize", "--ood-suite", "libero_goal_ood", "--probe", "tli,juggle"],
         "unknown steering strategy 'juggle' in probe 'tli,juggle'; choose one of tli, replace, prompt-switch, relabel, grasp-switch, none"),
        (["synthesize", "--ood-suite", "libero_goal_ood", "--probe", "relabel,none", "--set", "strategy.scale=2"],
         "no probed strategy has parameter(s) scale"),
        (["iterate", "--ood-suite", "libero_goal_ood", "--probe", "tli,relabel:lift_m=-1"],
         "steering strategy 'relabel': lift_m: Input should be greater than 0"),
        (["evaluate", "--suite", "libero_goal", "--set", "strategy.lam=3"], "name the strategy with --strategy"),
        (["evaluate", "--suite", "libero_goal", "--strategy", "tli", "--set", "strategy.backdrop=true"],
         "steering strategy 'tli' has no parameter 'backdrop'; its parameters: scale, layers, lam"),
        (["iterate", "--ood-suite", "libero_goal_ood", "--checkpoint", "/tmp", "--iterations", "0"], "iterations is 0: ask for at least 1"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, capsys, argv, message):
    assert main(["--workspace", str(tmp_path / "ws"), *argv]) == 2
    (line,) = [l for l in capsys.readouterr().err.splitlines() if l.startswith(f"actvla {argv[0]}: error: ")]
    assert message in line
    assert not (tmp_path / "ws").exists()  # a failed command leaves no (empty) manifest, nor a workspace it made


@pytest.mark.parametrize("command", ["synthesize", "iterate", "evaluate"])
def test_strategies_are_chosen_by_name_and_an_unknown_one_lists_the_choices(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    usage = capsys.readouterr().out
    assert "--strategy {tli,replace,prompt-switch,relabel,grasp-switch,none}" in usage and "--set strategy.KEY=VALUE" in usage
    for research_flag in ("--mode", "--relabel-backdrop", "--probe-backdrop", "--grasp-map", "--hide-a-object",
                          "--probe-grasp", "--probe-unsteered", "--scale", "--layer", "--lam", "--steering", "--steer "):
        assert research_flag not in usage
    assert ("--probe" in usage) == (command != "evaluate")
    with pytest.raises(SystemExit):
        main([command, "--strategy", "juggle"])
    err = capsys.readouterr().err
    assert "argument --strategy: invalid choice: 'juggle'" in err
    assert all(name in err.split("choose from")[1] for name in ("tli", "replace", "prompt-switch", "relabel", "grasp-switch", "none"))


@pytest.mark.parametrize("command", ["synthesize", "iterate"])
def test_synthesis_records_state_only_or_at_one_image_size_not_both(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "--ood-suite", "libero_goal_ood", "--no-cameras", "--image-size", "64"])
    assert "argument --image-size: not allowed with argument --no-cameras" in capsys.readouterr().err


def test_a_failed_command_keeps_the_directory_it_was_given_and_any_manifest_with_rows(tmp_path, capsys):
    from actvla.manifest import open_manifest
    from actvla.manifest.episodes import register_named_suite

    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "notes.txt").write_text("mine")
    assert main(["--workspace", str(ws), "latents"]) == 2
    assert sorted(p.name for p in ws.iterdir()) == ["notes.txt"]

    manifest = open_manifest(ws)
    assert not main(["--workspace", str(ws), "audit"])  # an empty manifest a user made stays: the command succeeded
    register_named_suite(manifest, "libero_goal", kind="libero", source="libero_goal", step_budget=300, instructions=[])
    assert not manifest.discard_if_empty()
    assert main(["--workspace", str(ws), "latents"]) == 2
    assert manifest.fetchone("SELECT count(*) FROM suites")[0] == 1


def test_train_takes_the_originals_unless_told_to_add_the_synthetic_demos(tmp_path, capsys):
    from actvla.workspace import dataset_roots

    ws = tmp_path / "ws"
    for suite, origin in [("libero_goal", "scripted"), ("libero_goal_ood", "synthetic")]:
        (ws / "datasets" / suite / origin / "meta").mkdir(parents=True)
        (ws / "datasets" / suite / origin / "meta" / "info.json").write_text("{}")
    assert dataset_roots(ws) == [ws / "datasets/libero_goal/scripted"]
    assert dataset_roots(ws, ["scripted", "synthetic"]) == [ws / "datasets/libero_goal/scripted",
                                                            ws / "datasets/libero_goal_ood/synthetic"]
    (ws / "datasets/libero_goal/scripted/meta/info.json").unlink()  # synthetic demos alone are not originals
    assert main(["--workspace", str(ws), "train", "--preset", "smoke"]) == 2
    assert "no scripted/ingested datasets under" in capsys.readouterr().err
    assert main(["--workspace", str(ws), "train", "--with-synthetic", "--dataset", str(ws)]) == 2
    assert "list the synthetic roots you want as --dataset" in capsys.readouterr().err


def test_audit_of_a_fresh_workspace_reports_nothing_recorded(tmp_path, capsys):
    from actvla.manifest import open_manifest

    open_manifest(tmp_path)  # creates the schema
    assert main(["--workspace", str(tmp_path), "audit", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["parity"] == [] and report["attempted"] == 0 and report["accepted"] == 0


def test_a_composed_suite_folder_stands_for_its_name(tmp_path):
    from actvla.workspace import composed_suite_name, compositions_dir

    folder = compositions_dir(tmp_path, "libero_goal_ood")
    folder.mkdir(parents=True)
    assert composed_suite_name(tmp_path, str(folder)) == "libero_goal_ood"
    assert composed_suite_name(tmp_path, "libero_goal_ood") == "libero_goal_ood"
