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
        (["audit"], "no manifest at"),
        (["evaluate", "--suite", "libero_goal"], "no checkpoint in"),
        (["latents"], "no checkpoint in"),
        (["latents", "--ood-suite", "/tmp"], "'/tmp' is a directory, not a composed suite of this workspace"),
        (["synthesize", "--ood-suite", "/tmp"], "give the suite's name as `actvla compose` wrote it"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, capsys, argv, message):
    assert main(["--workspace", str(tmp_path / "ws"), *argv]) == 2
    (line,) = [l for l in capsys.readouterr().err.splitlines() if l.startswith(f"actvla {argv[0]}: error: ")]
    assert message in line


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
