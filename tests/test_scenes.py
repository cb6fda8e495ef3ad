"""Held-out scenes: fingerprints, the placements of originals, the packaged suites' evaluation scenes,
and the audit and evaluation catching a planted overlap (real LIBERO, real DuckDB, a real smoke checkpoint)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from actvla.audit import audit, audit_published
from actvla.benchmarks import PACKAGED_SUITES
from actvla.evaluation import evaluate
from actvla.evaluation.scenes import SceneOverlapError
from actvla.manifest.db import open_manifest
from actvla.originals import run_originals
from actvla.policy.train import train
from actvla.sim.env import LiberoEnv
from actvla.sim.placements import perturbed_state, resolve_placements
from actvla.sim.scene_id import (
    EVALUATION_SEED_START, FREE_JOINT, HELD_OUT_DRAW_START, check_training_seed, layout_of, published_scenes,
)
from actvla.sim.suites import load_init_states, load_suite
from actvla.workspace import dataset_root
from schemas.config import OriginalsConfig
from schemas.evaluation import EvalPreset
from schemas.recording import STATE_ONLY

TASK = "put the bowl on the plate"
ONE = EvalPreset(name="one", seeds=1, episodes=1, videos_per_suite=0, step_budget=4)


def test_a_scene_is_its_objects_whatever_the_seed_or_the_task():
    task = load_suite("libero_goal").task(TASK)
    init = load_init_states(task)
    layout = layout_of(task)
    with LiberoEnv(task) as env:
        # the same init state under two env seeds (fixtures jitter) is one scene; a sampled one is another
        a, b = env.reset(3, init[7])[1], env.reset(4242, init[7])[1]
        sampled = env.sampled_start(11)
    assert layout.fingerprint(a) == layout.fingerprint(b) == published_scenes(task)[7]
    assert layout.fingerprint(sampled) not in set(published_scenes(task).values())
    assert len(set(published_scenes(task).values())) == 50
    # q and -q are one rotation
    flipped = np.array(init[7])
    i = next(i for _, js in layout.bodies for t, i in js if t == FREE_JOINT)
    flipped[i + 3:i + 7] *= -1
    assert layout.fingerprint(flipped) == layout.fingerprint(init[7])
    # another task's file with the same scene: same fingerprint (the instruction is not part of it)
    other = load_suite("libero_goal").task("put the cream cheese in the bowl")
    assert layout_of(other).fingerprint(init[7]) == layout.fingerprint(init[7])


def test_a_sampled_start_is_a_function_of_its_seed_alone_even_for_an_object_on_a_fixture():
    """In "put the milk on the plate" a bowl starts on the stove's cook region, which LIBERO reads before the reset
    moves the stove: one reset at a seed gave a scene that depended on the previous episode's draw, so a teacher
    replay from the seed found another scene than its source (87 of 197 spatial-OOD replays)."""
    task = load_suite("libero_spatial_ood").task("put the milk on the plate")
    layout = layout_of(task)
    with LiberoEnv(task) as env:
        first = env.sampled_start(101)
        env.sampled_start(99)
        again = env.sampled_start(101)
        _, reset_start = env.reset(101)
    with LiberoEnv(task) as fresh:
        fresh_start = fresh.sampled_start(101)
    assert layout.fingerprint(first) == layout.fingerprint(again) == layout.fingerprint(fresh_start)
    np.testing.assert_array_equal(first[1:], again[1:])
    np.testing.assert_array_equal(first[1:], reset_start[1:])


def test_perturbed_starts_move_every_object_and_keep_the_layout():
    task = load_suite("libero_spatial").tasks[0]
    init, layout = load_init_states(task), layout_of(task)
    moved = perturbed_state(layout, init[0], seed=5)
    frees = [i for _, js in layout.bodies for t, i in js if t == FREE_JOINT]
    shifts = np.array([moved[i:i + 3] - init[0][i:i + 3] for i in frees])
    assert np.allclose(shifts, shifts[0]) and shifts[0][2] == 0  # one rigid shift in the table plane
    assert 0.01 <= np.linalg.norm(shifts[0][:2]) <= 0.03
    assert layout.fingerprint(moved) not in set(published_scenes(task).values())
    assert np.array_equal(perturbed_state(layout, init[0], seed=5), moved)  # the seed decides it
    assert resolve_placements("auto", "libero_spatial", True) == "perturbed"
    assert resolve_placements("auto", "libero_goal", True) == "sampled"
    with pytest.raises(ValueError, match="ships no init states"):
        resolve_placements("perturbed", "my_bddl_dir", False)


def test_training_seeds_stay_out_of_the_evaluation_range():
    assert check_training_seed(EVALUATION_SEED_START - 1, "x") == EVALUATION_SEED_START - 1
    with pytest.raises(ValueError, match="kept for evaluation"):
        check_training_seed(EVALUATION_SEED_START, "originals")


def test_the_packaged_ood_suites_ship_50_held_out_scenes_per_task_from_the_reserved_seeds():
    assert set(PACKAGED_SUITES) == {"libero_goal_ood", "libero_spatial_ood"}
    for name in PACKAGED_SUITES:
        suite = load_suite(name)
        assert suite.kind == "packaged" and len(suite.tasks) == 10
        for task in suite.tasks:
            assert load_init_states(task).shape[0] == 50
            assert len(set(published_scenes(task).values())) == 50
    task = load_suite("libero_goal_ood").task("put the cream cheese on the plate")
    with LiberoEnv(task) as env:  # state k is what LIBERO's sampler draws at the reserved seed
        assert np.array_equal(env.sampled_start(HELD_OUT_DRAW_START + 3)[1:], load_init_states(task)[3][1:])


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """A workspace with one held-out original (sampled) and, after a first checkpoint, one planted at
    shipped init state 0 (the evaluation's); a checkpoint before and one after the planting."""
    ws = tmp_path_factory.mktemp("scenes_ws")
    os.environ.setdefault("HF_DATASETS_CACHE", str(ws / ".hf-cache"))
    cfg = OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK,), episodes=1, recording=STATE_ONLY)
    run_originals(cfg, progress=False)
    root = dataset_root(ws, "libero_goal", "scripted")
    clean = train(ws, [root], "smoke", seed=0, progress=False)
    run_originals(cfg.model_copy(update={"episodes": 2, "placements": "shipped"}), progress=False)
    dirty = train(ws, [root], "smoke", seed=0, progress=False)
    return ws, clean, dirty


def test_audit_and_evaluate_catch_a_planted_overlap(planted):
    ws, clean, dirty = planted
    with open_manifest(ws) as m:
        rows = m.fetchall("SELECT init_state_id, scene FROM episodes WHERE verdict = 'accepted' ORDER BY init_state_id")
    assert [r[0] for r in rows] == [-1, 0] and all(r[1] for r in rows)
    report = audit(ws)
    goal = next(o for o in report.scene_overlap if o.suite == "libero_goal")
    assert (goal.evaluation_scenes, goal.overlapping_episodes, goal.by_origin) == (50, 1, {"scripted": 1})
    assert "held out" in report.as_text()

    # the checkpoint trained before the planting is held out; the one after is refused, and scored only when told
    assert evaluate(ws, clean.path, ["libero_goal"], [TASK], ONE, workers=1, progress=False).scene_overlap == 0
    with pytest.raises(SceneOverlapError, match=r"(?s)trained on 1 episodes that start from scenes.*--allow-scene-overlap"):
        evaluate(ws, dirty.path, ["libero_goal"], [TASK], ONE, workers=1, progress=False)
    scored = evaluate(ws, dirty.path, ["libero_goal"], [TASK], ONE, workers=1, progress=False,
                      allow_scene_overlap=True)
    assert scored.scene_overlap == 1 and "Not held out: 1 training episodes" in (scored.run_dir / "results.md").read_text()
    with open_manifest(ws) as m:  # evaluated episodes carry their scenes, all of them published ones
        scenes = m.fetchall("SELECT DISTINCT scene FROM evaluation_episodes")
        published = {s for (s,) in m.fetchall("SELECT scene FROM evaluation_scenes WHERE suite = 'libero_goal'")}
    assert scenes and {s for (s,) in scenes} <= published


def test_a_published_checkpoint_keeps_its_held_out_check_in_a_workspace_that_never_saw_its_data(planted, tmp_path,
                                                                                              capsys):
    """`actvla publish` writes the training episodes' scenes beside the weights: evaluated in a fresh workspace
    (no manifest rows of its data), the planted checkpoint is still refused and the clean one still scored."""
    from actvla.cli import main
    from actvla.publish import TRAINING_SCENES_FILE

    ws, clean, dirty = planted
    out = tmp_path / "published"
    for record in (clean, dirty):
        assert main(["--workspace", str(ws), "publish", "--checkpoint", record.path, "--out", str(out)]) == 0
    fresh = tmp_path / "elsewhere"
    dirty_copy, clean_copy = out / dirty.checkpoint_id, out / clean.checkpoint_id
    with pytest.raises(SceneOverlapError, match="trained on 1 episodes that start from scenes"):
        evaluate(fresh, dirty_copy, ["libero_goal"], [TASK], ONE, workers=1, progress=False)
    assert evaluate(fresh, clean_copy, ["libero_goal"], [TASK], ONE, workers=1, progress=False).scene_overlap == 0
    # `actvla audit --checkpoint` reads the same lists, no workspace needed; a bad one among good ones is named
    capsys.readouterr()
    assert main(["--workspace", str(tmp_path / "nowhere"), "audit", "--json", "--suite", "libero_goal",
                 "--checkpoint", str(dirty_copy), "--checkpoint", str(tmp_path), "--checkpoint", str(clean_copy)]) == 2
    captured = capsys.readouterr()
    audited = {r["checkpoint_id"]: r for r in json.loads(captured.out)}
    assert str(tmp_path) in captured.err and "not a complete actvla checkpoint" in captured.err
    assert [(o["suite"], o["evaluation_scenes"], o["overlapping_episodes"], o["by_origin"])
            for o in audited[dirty.checkpoint_id]["scene_overlap"]] == [("libero_goal", 500, 1, {"scripted": 1})]
    assert audited[clean.checkpoint_id]["scene_overlap"][0]["overlapping_episodes"] == 0
    assert audited[dirty.checkpoint_id]["training_episodes"] == 2 and audited[clean.checkpoint_id]["training_episodes"] == 1
    # without the list the fresh workspace could not have known: the same copy, its list removed, is scored
    (dirty_copy / TRAINING_SCENES_FILE).unlink()
    assert evaluate(fresh, dirty_copy, ["libero_goal"], [TASK], ONE, workers=1, progress=False).scene_overlap == 0
    # a list that belongs to other weights is refused, and so is publishing a checkpoint from a workspace
    # that did not record its data
    (dirty_copy / TRAINING_SCENES_FILE).write_text((clean_copy / TRAINING_SCENES_FILE).read_text())
    with pytest.raises(ValueError, match="lists the training scenes of other weights"):
        evaluate(fresh, dirty_copy, ["libero_goal"], [TASK], ONE, workers=1, progress=False)
    with pytest.raises(ValueError, match="lists the training scenes of other weights"):
        audit_published(dirty_copy, ["libero_goal"], progress=False)
    capsys.readouterr()
    assert main(["--workspace", str(fresh), "publish", "--checkpoint", str(clean_copy), "--out", str(out)]) != 0
    assert "trained on datasets outside" in capsys.readouterr().err
    (clean_copy / "model.safetensors").write_bytes(b"not the weights")  # the list vouches for its weights only
    with pytest.raises(ValueError, match="altered weights"):
        audit_published(clean_copy, ["libero_goal"], progress=False)
