"""The lineage queries of docs/audit.md run on a manifest that a real synthesis wrote."""
from __future__ import annotations

import re
from pathlib import Path

from actvla.manifest.db import open_manifest
from actvla.policy.checkpoint import read_record
from actvla.synthesis import synthesize
from schemas.synthesis import SynthesisConfig
from test_synthesis import OOD_TASK, SCRIPTED, checkpoint_of, synthesis_workspace

DOC = Path(__file__).resolve().parents[1] / "docs" / "audit.md"


def doc_query(number: int) -> str:
    """The SQL block under the doc's bold heading `**<number>. …**`."""
    m = re.search(rf"\*\*{number}\. .*?\*\*\s*```sql\n(.*?)```", DOC.read_text(), re.S)
    assert m, f"docs/audit.md has no query {number}"
    return m.group(1)


def test_lineage_queries_name_the_checkpoint_latents_lam_and_yield(tmp_path):
    ws = synthesis_workspace(tmp_path / "ws")
    checkpoint = checkpoint_of(ws)
    report = synthesize(ws, checkpoint, ["libero_goal_ood"], SynthesisConfig(max_attempts=6, **SCRIPTED), progress=False)
    (outcome,) = report.compositions
    record = read_record(checkpoint)
    with open_manifest(ws, read_only=True) as m:
        uid = m.fetchone("SELECT episode_uid FROM synthetic_episodes ORDER BY attempt LIMIT 1")[0]
        provenance = m.fetchall(doc_query(4).replace("'libero_goal_ood/synthetic/…'", "?"), [uid])
        yields = m.fetchall(doc_query(5))

    ((_, verdict, root, _, checkpoint_id, path, preset, steering, lam, phase, task_a, latent_a, task_b, latent_b,
      _, seed, _, _),) = provenance
    assert (checkpoint_id, path, preset) == (record.checkpoint_id, record.path, record.preset)
    assert (verdict, root, lam, phase, seed) == ("accepted", "datasets/libero_goal_ood/synthetic", 24, "main", 0)
    assert steering and {task_a, task_b} == {"put the cream cheese in the bowl", "put the bowl on the plate"}
    assert latent_a.endswith(".safetensors") and latent_b.endswith(".safetensors")
    assert yields == [("libero_goal_ood", OOD_TASK, record.sha256[:12], steering, outcome.attempts, outcome.accepted,
                       round(outcome.accepted / outcome.attempts, 3))]
