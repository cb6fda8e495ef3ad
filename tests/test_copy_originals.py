"""Seeding a fresh workspace with another one's originals: exact datasets, their rows, idempotent reruns."""
from __future__ import annotations

import json

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from actvla.audit import audit
from actvla.cli import main
from actvla.copy_originals import copy_originals
from actvla.manifest.db import open_manifest
from actvla.originals import run_originals
from actvla.policy.data import fingerprint
from schemas.config import OriginalsConfig
from schemas.recording import RecordingConfig

TASK = "put the bowl on the plate"


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    ws = tmp_path_factory.mktemp("source")
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK,), episodes=2,
                                  recording=RecordingConfig(cameras=())), progress=False)
    with open_manifest(ws) as m:  # a row that must not travel: a synthetic attempt of another suite
        m.fetchall("INSERT INTO episodes SELECT * REPLACE ('synthetic' AS origin, 'x' || episode_uid AS episode_uid, "
                   "'libero_goal_ood' AS suite, 'over_budget' AS verdict, NULL AS dataset_root, "
                   "NULL AS dataset_episode_index) FROM episodes LIMIT 1")
    return ws


def rows(ws, sql):
    with open_manifest(ws, read_only=True) as m:
        return m.fetchall(sql)


def test_copy_carries_datasets_and_original_rows_only_and_a_rerun_adds_nothing(source, tmp_path):
    dest = tmp_path / "fresh"
    report = copy_originals(source, dest)
    assert [(d.root, d.episodes, d.copied) for d in report.datasets] == [("datasets/libero_goal/scripted", 2, True)]
    episodes = "SELECT episode_uid, origin, verdict, dataset_root, dataset_episode_index FROM episodes ORDER BY 1"
    assert rows(dest, episodes) == rows(source, episodes.replace("ORDER", "WHERE origin = 'scripted' ORDER"))
    assert rows(dest, "SELECT * FROM tasks") == rows(source, "SELECT * FROM tasks WHERE suite = 'libero_goal'")
    assert audit(dest).model_dump()["parity"] == audit(source).model_dump()["parity"]
    copied, original = (ws / "datasets" / "libero_goal" / "scripted" for ws in (dest, source))
    assert fingerprint(copied) == fingerprint(original)
    ds = LeRobotDataset("actvla/libero_goal_scripted", root=copied)  # a LeRobot dataset where the rows say
    assert ds.num_episodes == 2 and list(ds.meta.tasks.index) == [TASK]

    again = copy_originals(source, dest)
    assert [d.copied for d in again.datasets] == [False] and set(again.rows_inserted.values()) == {0}

    parquet = next(copied.rglob("*.parquet"))  # same names and sizes, one byte changed: a different dataset
    data = bytearray(parquet.read_bytes())
    data[len(data) // 2] ^= 0xFF
    parquet.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="already holds a different dataset"):
        copy_originals(source, dest)


def test_a_different_dataset_in_the_way_is_refused_and_left_alone(source, tmp_path, capsys):
    dest = tmp_path / "busy"
    info = dest / "datasets" / "libero_goal" / "scripted" / "meta" / "info.json"
    info.parent.mkdir(parents=True)
    info.write_text(json.dumps({"other": True}))
    assert main(["--workspace", str(dest), "copy-originals", "--from", str(source)]) == 2
    assert "already holds a different dataset" in capsys.readouterr().err
    assert json.loads(info.read_text()) == {"other": True} and not (dest / "manifest.duckdb").exists()
    assert main(["--workspace", str(source), "copy-originals", "--from", str(source)]) == 2
    assert "same workspace" in capsys.readouterr().err
    assert main(["--workspace", str(dest), "copy-originals", "--from", str(tmp_path / "nowhere")]) == 2
    assert "not a workspace" in capsys.readouterr().err
