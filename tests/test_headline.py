"""The `act-headline` flow on its smoke preset: every arm, two training seeds, held-out scenes (real LIBERO,
real Parquet and DuckDB, a real Prefect server from the test harness)."""
from __future__ import annotations

import json

import pytest

from actvla.audit import audit
from flows.headline import act_headline
from schemas.headline import HeadlineConfig

ARMS = {"original", "inference_tli", "inference_strategy", "synthetic", "synthetic_tli"}


def test_the_smoke_headline_runs_every_arm_per_seed_on_held_out_scenes(prefect_harness, tmp_path):
    ws = tmp_path / "ws"
    results = act_headline(HeadlineConfig(preset="smoke", workspace=ws))

    assert set(results["arms"]) == ARMS and set(results["per_seed"]) == {"0", "1"}
    assert set(results["per_seed"]["1"]) == ARMS
    # (b) and (b') are (a) in distribution, steered on the OOD suite only
    for seed in results["per_seed"].values():
        assert seed["inference_tli"]["libero_goal"] == seed["original"]["libero_goal"]
        assert set(seed["synthetic"]) == {"libero_goal", "libero_goal_ood"}
    assert results["episodes_per_task"] == {a: 1 for a in ARMS}
    assert results["scene_overlap"] == 0 and results["training_seeds"] == [0, 1]
    chain = results["chains"]["0"]["synthetic"]
    assert chain["passes"][0]["yield_counts"]["put the cream cheese on the plate"][1] >= 1
    assert "privileged state" in results["privileged"]["policy"]

    out = ws / "headline"
    assert json.loads((out / "results.json").read_text())["arms"] == results["arms"]
    assert "| original |" in (out / "headline.md").read_text()
    assert (out / "headline.png").read_bytes()[:4] == b"\x89PNG"
    # the manifest agrees: no training episode starts from a scene the arms were scored on
    report = audit(ws)
    assert {o.suite for o in report.scene_overlap} >= {"libero_goal", "libero_goal_ood"}
    assert all(o.overlapping_episodes == 0 for o in report.scene_overlap)


@pytest.mark.parametrize(("update", "message"), [
    ({"recipe": "huge"}, "unknown training preset 'huge'"),
    ({"recipe_overrides": ["stepz=3"]}, "not KEY=VALUE with a known key"),
    ({"preset": "paper", "tli_synthesis": {"strategies": [{"name": "none"}]}}, "tli_synthesis steers text latents only"),
    ({"preset": "tiny"}, "unknown headline preset 'tiny'"),
])
def test_a_bad_headline_config_names_the_problem(update, message):
    with pytest.raises(ValueError, match=message):
        HeadlineConfig(**{"preset": "smoke", **update})
