"""act-pipeline, its presets and its stage flows, on Prefect's test harness (a temporary server, no worker).

The smoke preset runs every stage for real (scripted demonstrations, compose, a smoke policy,
evaluation, latents, synthesis by the scripted driver, retraining); a second run in the same
workspace must repeat no work.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
from prefect.exceptions import ParameterTypeError
from pydantic import ValidationError

from actvla.manifest import open_manifest
from actvla.manifest.compositions import read_compositions
from flows.pipeline import act_pipeline
from schemas.config import ActionNoise
from schemas.pipeline import DEMO_COMPOSITION, DEMO_TASKS, SHOWN_COMPOSITION, SHOWN_TASKS, ComposeConfig, PipelineConfig
from schemas.policy import PRESETS as TRAIN_PRESETS
from schemas.runner import RunnerConfig
from schemas.steering import NoneParams, RelabelParams, TliParams

CHEESE, BOWL = DEMO_TASKS
STAGES = ["originals libero_goal", "compose", "train", "evaluate", "latents", "synthesize", "retrain",
          "evaluate retrained", "results"]


# -- presets (no server) -----------------------------------------------------------------
def test_presets_fill_what_the_caller_leaves_out():
    assert PipelineConfig() == PipelineConfig(preset="default")
    assert PipelineConfig().compose == ComposeConfig(suites=("libero_goal", "libero_spatial"), from_table="reference")
    assert [(o.suite, o.episodes, o.workspace) for o in PipelineConfig().originals] == [
        ("libero_goal", 20, Path("workspace"))]
    smoke = PipelineConfig(preset="smoke", workspace="/tmp/ws")
    assert smoke.compose == ComposeConfig(suites=("libero_goal",), from_table=None) and smoke.workspace == Path("/tmp/ws")
    assert [(o.suite, o.tasks, o.episodes, o.recording.cameras) for o in smoke.originals] == [
        ("libero_goal", (CHEESE, BOWL), 1, ())
    ]
    # smoke synthesizes with the scripted driver (the accept path), λ fixed, the originals' state-only features
    synth = smoke.synthesize.config
    assert (synth.driver, synth.strategies, synth.recording) == ("scripted", (TliParams(lam=24),), smoke.originals[0].recording)
    assert smoke.synthesize.tasks == (DEMO_COMPOSITION,) and smoke.runner == RunnerConfig(kind="threads")
    for name in ("smoke", "default", "paper"):  # retraining: the same recipe, originals + synthetic
        config = PipelineConfig(preset=name)
        assert config.retrain.preset == config.train.preset and "synthetic" in config.retrain.origins
        assert "synthetic" not in config.train.origins and config.latents is not None
        assert name == "smoke" or config.synthesize.config.driver == "policy"
    assert PipelineConfig(preset="paper").synthesize.ood_suites == ("libero_goal_ood", "libero_spatial_ood")
    paper = PipelineConfig(preset="paper", workspace="/tmp/ws")
    assert [(o.suite, o.episodes, o.workspace) for o in paper.originals] == [
        ("libero_goal", 50, Path("/tmp/ws")),
        ("libero_spatial", 50, Path("/tmp/ws")),
        ("libero_object", 50, Path("/tmp/ws")),
    ]  # stage entries take the pipeline's workspace
    assert paper.compose.suites == ("libero_goal", "libero_spatial")  # the mix is trained on, not composed
    # explicit values win, key by key inside a section
    mixed = PipelineConfig(preset="smoke", compose={"from_table": "reference"})
    assert mixed.compose == ComposeConfig(suites=("libero_goal",), from_table="reference")
    # a dumped config reads back as itself (what a deployment stores and a worker re-validates)
    for name in ("smoke", "default", "paper"):
        config = PipelineConfig(preset=name)
        assert PipelineConfig.model_validate(config.model_dump(mode="json")) == config


def test_the_default_preset_shows_a_composition_of_its_two_base_tasks_on_held_out_scenes():
    """`make demo`: the policy's own steered rollouts of A's object on B's target, arms (a) and (c) compared on the
    composed task's held-out scenes and the base tasks' shipped ones (no original starts there: sampled placements)."""
    import csv

    from actvla.benchmarks import PACKAGED_SUITES

    config = PipelineConfig()
    (originals,) = config.originals
    assert (originals.tasks, originals.placements, originals.recording.cameras) == (tuple(SHOWN_TASKS), "auto", ())
    assert originals.noise == ActionNoise(translation_std=0.15, hold_steps=5)  # DART: the recipe's originals recover
    table = (Path(PACKAGED_SUITES["libero_goal_ood"]).parent / "pairs.csv").read_text().splitlines()
    pairs = {r["instruction"]: (r["task_a_instruction"], r["task_b_instruction"]) for r in csv.DictReader(table)}
    assert pairs[SHOWN_COMPOSITION] == tuple(SHOWN_TASKS)  # A supplies the object, B the target
    # the default model, trained 1500 steps; retrained with the same recipe and seed
    recipe = TRAIN_PRESETS["default"].model_copy(update={"name": "demo", "steps": 1500, "warmup_steps": 100})
    assert config.train.recipe == config.retrain.recipe == recipe and config.train.seed == config.retrain.seed == 0
    assert config.evaluate.tasks == (*SHOWN_TASKS, SHOWN_COMPOSITION)
    assert config.evaluate.suites == ("libero_goal", "libero_goal_ood")  # packaged: its held-out init states
    assert (config.evaluate.preset.seeds, config.evaluate.preset.episodes) == (1, 20)
    synth = config.synthesize.config
    assert config.synthesize.tasks == (SHOWN_COMPOSITION,) and synth.driver == "policy"  # never the scripted driver
    assert synth.strategies == (RelabelParams(), RelabelParams(grasp_map="ab"), NoneParams())
    assert (synth.probe_attempts, synth.max_attempts, synth.recording.cameras) == (8, 48, ())


@pytest.mark.parametrize(
    "data, message",
    [
        ({"preset": "tiny"}, "unknown preset 'tiny'; choose one of smoke, default, paper"),
        ({"compose": {"suits": ["libero_goal"]}}, "compose.suits\n  Extra inputs are not permitted"),
        ({"compose": {"suites": [], "from_table": None}}, "compose has nothing to do"),
        ({"originals": [{"suite": "libero_goal"}, {"suite": "libero_goal"}]}, "originals lists a suite twice"),
        (
            {"workspace": "/a", "originals": [{"suite": "libero_goal", "workspace": "/b"}]},
            r"originals\[0\].workspace is /b, the pipeline's is /a: leave the stage's workspace out",
        ),
        ({"preset": "smoke", "latents": None}, "synthesize needs latents: set latents, or set synthesize to null"),
        ({"preset": "smoke", "retrain": {"origins": ["scripted"]}}, "retrain.origins .* must name 'synthetic'"),
        ({"preset": "smoke", "iterations": 2, "retrain": None}, "iterations is 2: a pass after the first steers the retrained"),
        ({"preset": "smoke", "iterations": 0}, "iterations\n  Input should be greater than or equal to 1"),
        ({"preset": "smoke", "retrain": {"preset": "default"}},
         r"retrain is preset 'default' \[\], seed 0 .* train is preset 'smoke' \[\], seed 0 .* "
         "give retrain preset 'smoke'"),
        ({"preset": "smoke", "retrain": {"seed": 3}},
         r"retrain is preset 'smoke' \[\], seed 3 .* give retrain preset 'smoke', overrides \[\], seed 0"),
        ({"preset": "smoke", "retrain": {"overrides": ["steps=31"]}},  # another recipe under the same preset name
         r"retrain is preset 'smoke' \['steps=31'\], seed 0 .* give retrain preset 'smoke', overrides \[\], seed 0"),
        ({"preset": "smoke", "train": {"overrides": ["stepz=3"]}},
         "override 'stepz=3' is not KEY=VALUE with a known key"),
        ({"preset": "smoke", "train": {"preset": "tiny"}}, "unknown training preset 'tiny'"),
        ({"preset": "smoke", "retrain": {"origins": ["synthetic"]}},
         r"on \['synthetic'\]; .* origins \['scripted', 'ingested', 'synthetic'\]"),
        ({"preset": "smoke", "runner": {"kind": "threads", "address": "tcp://h:8786"}}, "it needs kind 'dask'"),
        ({"preset": "smoke", "synthesize": {"config": {"driver": "magic"}}}, "driver\n  Input should be 'policy'"),
    ],
)
def test_bad_pipeline_config_names_the_problem(data, message):
    with pytest.raises(ValidationError, match=message):
        PipelineConfig.model_validate(data)


# -- flows on a temporary server -----------------------------------------------------------
TABLES = ("episodes", "synthetic_episodes", "lambda_probes", "checkpoints", "latents", "evaluations",
          "evaluation_episodes", "compositions")


def _counts(workspace: Path) -> dict[str, int]:
    with open_manifest(workspace, read_only=True) as m:
        return {t: m.fetchone(f"SELECT count(*) FROM {t}")[0] for t in TABLES}


def _files(root: Path) -> dict[str, tuple[str, int]]:
    """Every file under root with its sha256 and mtime (a rewrite of the same bytes still moves the mtime)."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def _artifacts(*keys: str) -> dict[str, list]:
    """The artifacts of these keys, oldest first, by key."""
    with get_client(sync_client=True) as client:
        found = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=list(keys))))
    by_key: dict[str, list] = {k: [] for k in keys}
    for a in sorted(found, key=lambda a: a.created):
        by_key[a.key].append(a)
    return by_key


def test_smoke_pipeline_runs_every_stage_and_a_rerun_repeats_no_work(prefect_harness, tmp_path):
    workspace = tmp_path / "ws"
    config = {"preset": "smoke", "workspace": str(workspace)}
    report = act_pipeline(config=config)

    assert report.preset == "smoke" and report.workspace == workspace and list(report.stages) == STAGES
    with open_manifest(workspace, read_only=True) as m:
        q = m.fetchall
        originals = q("SELECT task, verdict FROM episodes WHERE origin = 'scripted' ORDER BY task")
        synthetic = q("""SELECT e.suite, e.task, e.verdict, e.dataset_root, s.lam, s.checkpoint_sha256
                         FROM episodes e JOIN synthetic_episodes s USING (episode_uid)""")
        checkpoints = q("SELECT sha256, datasets FROM checkpoints ORDER BY created_at")
        latents = q("SELECT instruction, checkpoint_sha256 FROM latents ORDER BY instruction")
        evaluated = q("SELECT checkpoint_sha256, suite, task, episodes FROM evaluations ORDER BY ALL")
        compositions = read_compositions(m)
    assert originals == [(BOWL, "accepted"), (CHEESE, "accepted")]
    (original, original_data), (retrained, retrained_data) = checkpoints
    datasets = lambda data: [Path(d["root"]).relative_to(workspace).as_posix() for d in json.loads(data)]  # noqa: E731
    assert datasets(original_data) == ["datasets/libero_goal/scripted"]
    assert datasets(retrained_data) == ["datasets/libero_goal/scripted", "datasets/libero_goal_ood/synthetic"]
    assert latents == [(BOWL, original), (CHEESE, original)]  # the base tasks of the composition, original arm
    # the scripted driver's attempts on the composed task, steered with the original checkpoint's latents
    accepted = [r for r in synthetic if r[2] == "accepted"]
    assert 1 <= len(accepted) <= len(synthetic) <= 4  # parity target: 1 original per base task; budget 4
    assert {r[:2] for r in synthetic} == {("libero_goal_ood", DEMO_COMPOSITION)}
    assert {r[4:] for r in synthetic} == {(24, original)}
    assert {r[3] for r in accepted} == {"datasets/libero_goal_ood/synthetic"}
    # both arms evaluated with the same protocol: 1 episode of each of the 3 tasks
    tasks = {("libero_goal", CHEESE), ("libero_goal", BOWL), ("libero_goal_ood", DEMO_COMPOSITION)}
    assert sorted(evaluated) == sorted((sha, s, t, 1) for sha in (original, retrained) for s, t in tasks)

    # the arms compared: each task with its episodes and seeds, the yield, and who made the synthetic episodes
    results = json.loads((workspace / "pipeline" / "results.json").read_text())
    assert results["composed"] == [f"libero_goal_ood: {DEMO_COMPOSITION}"] and results["training_seed"] == 0
    for arm in ("original", "synthetic"):
        assert {(s["suite"], s["task"], s["episodes"], tuple(s["seeds"])) for s in results["arms"][arm].values()} == {
            (suite, task, 1, (0,)) for suite, task in tasks}
    (pass_1,) = results["synthesis"]
    assert [(y["composition"], y["accepted"], y["attempts"]) for y in pass_1] == [
        (DEMO_COMPOSITION, len(accepted), len(synthetic))]
    assert results["privileged"]["synthesis"].startswith("the scripted demonstrator") and "plumbing only" in \
        results["privileged"]["synthesis"]
    assert results["scene_overlap"] == 0 and results["video"] is None  # 10-step episodes solve nothing
    assert (workspace / "pipeline" / "results.png").stat().st_size > 0
    assert "Training seed 0; evaluation seed 0, 1 episodes per task, seed and arm" in report.comparison
    assert report.comparison == (workspace / "pipeline" / "results.md").read_text()
    assert set(report.seconds) == set(STAGES)

    arts = _artifacts("compose", "latents", "evaluation", "evaluation-tasks", "evaluation-progress", "synthesis-yield",
                      "synthesis-progress", "parity", "act-pipeline", "pipeline-results")
    assert all(f"| {c.instruction} |" in arts["compose"][0].data for c in compositions if c.verdict.value == "valid")
    assert {r["base task"] for r in json.loads(arts["latents"][0].data)} == {BOWL, CHEESE}
    (yields,) = [json.loads(a.data) for a in arts["synthesis-yield"]]
    assert [(y["composition"], y["accepted"], y["attempts"], y["stopped"]) for y in yields] == [
        (DEMO_COMPOSITION, len(accepted), len(synthetic), "target")
    ]
    (parity,) = [json.loads(a.data) for a in arts["parity"]]
    assert parity == [{"suite": "libero_goal", "original accepted": 2, "synthetic accepted": len(accepted),
                       "ratio": round(len(accepted) / 2, 3)}]
    assert [a.data for a in arts["synthesis-progress"]] == [100.0]  # target reached
    assert [a.data for a in arts["evaluation-progress"]] == [100.0, 100.0]  # one per arm
    for markdown, table in zip(arts["evaluation"], arts["evaluation-tasks"]):
        plot = markdown.data.split("Bar plot: `")[1].split("`")[0]
        assert Path(plot).is_file() and Path(plot).name == "success.png" and "## Per task" in markdown.data
        assert {(r["suite"], r["task"]) for r in json.loads(table.data)} == tasks
    assert "| synthesize |" in arts["act-pipeline"][0].data
    assert arts["pipeline-results"][0].data == (workspace / "pipeline" / "results.md").read_text()

    counts = _counts(workspace)
    files = {d: _files(workspace / d) for d in ("datasets", "checkpoints", "latents")}
    again = act_pipeline(config=config)

    assert list(again.stages) == STAGES and "0 BDDL files validated" in again.stages["compose"]
    assert again.stages["synthesize"] == report.stages["synthesize"]
    assert again.stages["results"] == report.stages["results"] and again.comparison == report.comparison
    assert _counts(workspace) == counts  # no episode, attempt, checkpoint, latents or evaluation row added
    assert {d: _files(workspace / d) for d in files} == files  # no dataset, checkpoint or latents file rewritten
    progress = _artifacts("evaluation-progress", "synthesis-progress")
    assert [a.description for a in progress["evaluation-progress"][2:]] == ["done: 0 episodes run, the rest reused"] * 2
    assert progress["synthesis-progress"][1].description.endswith("(finished after 0 rounds)")


def test_iterations_steer_each_retrained_checkpoint_until_parity(prefect_harness, tmp_path):
    workspace = tmp_path / "ws"
    # target 2, one attempt per checkpoint: iteration 1 accepts 1, iteration 2 (the retrained policy) the second;
    # 2 synthetic demos of the composition beside 1 original per base task is above parity: told to pass the guard
    synthesize = {"config": {"target_per_composition": 2, "max_attempts": 1, "envs_per_worker": 1}}
    retrain = {"allow_imbalance": True}
    report = act_pipeline(config={"preset": "smoke", "workspace": str(workspace), "evaluate": None, "iterations": 3,
                                  "synthesize": synthesize, "retrain": retrain})
    assert list(report.stages) == ["originals libero_goal", "compose", "train", "latents 1", "synthesize 1", "retrain 1",
                                   "latents 2", "synthesize 2", "retrain 2"]  # at parity after the second: no third
    with open_manifest(workspace, read_only=True) as m:
        ids = [r[0] for r in m.fetchall("SELECT checkpoint_id FROM checkpoints ORDER BY created_at")]
        steered = m.fetchall("""SELECT c.checkpoint_id, min(s.seed), count(*), count(*) FILTER (WHERE e.verdict = 'accepted')
                                FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
                                JOIN checkpoints c ON c.sha256 = s.checkpoint_sha256 GROUP BY 1""")
        latents = m.fetchall("SELECT DISTINCT c.checkpoint_id FROM latents l JOIN checkpoints c ON c.sha256 = l.checkpoint_sha256")
    original, first, second = ids
    # each pass steers the previous retraining, from a start the pass before did not use (seed + max_attempts)
    assert sorted(steered) == sorted([(original, 0, 1, 1), (first, 1, 1, 1)])
    assert sorted(r[0] for r in latents) == sorted([original, first])
    assert report.stages["latents 2"].endswith(f"of checkpoint {first}") and second in report.stages["retrain 2"]

    # a rerun replays the passes: retrain 1 takes pass 1's rollout only, although the dataset now holds both
    counts = _counts(workspace)
    again = act_pipeline(config={"preset": "smoke", "workspace": str(workspace), "evaluate": None, "iterations": 3,
                                 "synthesize": synthesize, "retrain": retrain})
    assert list(again.stages) == list(report.stages) and _counts(workspace) == counts  # stopped at parity again
    # the same checkpoints (the parity column of synthesize 1 now counts the dataset's second rollout)
    same = [s for s in report.stages if s.startswith(("train", "latents", "retrain"))]
    assert [again.stages[s] for s in same] == [report.stages[s] for s in same]
    once = act_pipeline(config={"preset": "smoke", "workspace": str(workspace), "evaluate": None, "iterations": 1,
                                "synthesize": synthesize, "retrain": retrain})
    assert once.stages["retrain"] == report.stages["retrain 1"]  # checkpoint `first`, not one on both rollouts
    assert _counts(workspace) == counts


def test_flow_refuses_parameters_that_do_not_validate(prefect_harness):
    with pytest.raises(ParameterTypeError, match="unknown preset 'tiny'"):
        act_pipeline(config={"preset": "tiny"})
