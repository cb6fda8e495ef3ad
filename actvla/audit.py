"""`actvla audit`: parity of synthetic vs original volume, per-task counts and the held-out check, from the manifest."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Sequence

from pydantic import BaseModel, Field, computed_field
from tqdm import tqdm

from actvla.manifest.db import open_manifest
from actvla.manifest.teacher import teacher_counts
from actvla.publish import TRAINING_SCENES_FILE, published_training_rows
from actvla.recording.journal import STATE_FILE
from actvla.sim.scene_id import published_scenes
from actvla.sim.suites import load_suite
from schemas.headline import HeadlineConfig

# what a published checkpoint is audited against unless told: the suites the headline evaluates
HEADLINE_SUITES = (*HeadlineConfig.model_fields["base_suites"].default, *HeadlineConfig.model_fields["ood_suites"].default)


class ParityRow(BaseModel):
    suite: str
    original_accepted: int
    synthetic_accepted: int
    ratio: float | None  # synthetic / original; None when there are no originals yet
    teacher_accepted: int = Field(
        default=0, description="accepted teacher episodes (actvla.teacher) of the suite and the suites measured "
        "against it: another policy's rollouts replayed with cameras, never counted as synthetic")


class TaskCount(BaseModel):
    suite: str
    task: str
    origin: str | None  # None: a registered task with no attempts yet
    attempted: int
    accepted: int

    @computed_field
    @property
    def rejected(self) -> int:
        return self.attempted - self.accepted


class VerdictCount(BaseModel):
    suite: str
    origin: str
    verdict: str
    episodes: int


class SceneOverlapRow(BaseModel):
    """Per evaluated suite: its evaluation scenes and the training episodes that start from one (0 = held out)."""

    suite: str
    evaluation_scenes: int
    overlapping_episodes: int
    by_origin: dict[str, int]


class PendingRollback(BaseModel):
    """An undo journal a killed writer left beside a dataset: its next writer resolves it."""

    dataset_root: str  # relative to the workspace
    episode_uids: list[str]
    resolution: str  # "kept" (every uid reached the manifest) or "rolled back"


class AuditReport(BaseModel):
    workspace: str
    schema_version: int
    attempted: int
    accepted: int
    parity: list[ParityRow]
    tasks: list[TaskCount]
    verdicts: list[VerdictCount]
    scene_overlap: list[SceneOverlapRow]
    unknown_scenes: int = Field(description="accepted episodes without a scene fingerprint (ingested, or older rows)")
    pending_rollbacks: list[PendingRollback] = Field(
        default=[], description="episodes a killed writer left unresolved; resolved when the dataset is next written")

    def as_text(self) -> str:
        """Plain-text tables for a terminal (`actvla audit`); `model_dump_json()` is the `--json` form."""
        return render_text(self)


class PublishedAudit(BaseModel):
    """A published checkpoint (actvla publish) held against the packaged suites' evaluation scenes, no workspace
    needed: its listed training episodes that start from one of those scenes (0 = held out)."""

    checkpoint: str
    checkpoint_id: str
    sha256: str
    training_episodes: int
    scene_overlap: list[SceneOverlapRow]

    def as_text(self) -> str:
        return "\n".join([
            f"published checkpoint {self.checkpoint_id} ({self.checkpoint}, weights sha256 {self.sha256[:12]}…): "
            f"{self.training_episodes} training episodes listed in {TRAINING_SCENES_FILE}",
            "held out: listed training episodes that start from a scene the suite's evaluation uses (0 expected)",
            _overlap_table(self.scene_overlap),
        ]) + "\n"


TASK_COUNTS_SQL = """
WITH counts AS (
    SELECT suite, task, origin, count(*) AS attempted, count(*) FILTER (WHERE verdict = 'accepted') AS accepted
    FROM episodes GROUP BY suite, task, origin
)
SELECT coalesce(c.suite, t.suite), coalesce(c.task, t.instruction), c.origin,
       coalesce(c.attempted, 0), coalesce(c.accepted, 0)
FROM tasks t FULL OUTER JOIN counts c ON c.suite = t.suite AND c.task = t.instruction
ORDER BY 1, 2, 3 NULLS FIRST
"""


SCENE_OVERLAP_SQL = """
WITH scenes AS (SELECT suite, count(DISTINCT scene) AS n FROM evaluation_scene_set GROUP BY suite),
     overlap AS (SELECT evaluated_suite AS suite, origin, count(*) AS n FROM scene_overlap GROUP BY ALL)
SELECT s.suite, s.n, coalesce(list(o.origin ORDER BY o.origin) FILTER (WHERE o.origin IS NOT NULL), []),
       coalesce(list(o.n ORDER BY o.origin) FILTER (WHERE o.origin IS NOT NULL), [])
FROM scenes s LEFT JOIN overlap o USING (suite) GROUP BY s.suite, s.n ORDER BY s.suite
"""


def audit(workspace: Path) -> AuditReport:
    """Read the manifest of `workspace` (read-only) into a report."""
    m = open_manifest(Path(workspace), read_only=True)
    with m.connect() as con:  # one connection: every count from the same state of the file
        attempted, accepted = con.execute(
            "SELECT count(*), count(*) FILTER (WHERE verdict = 'accepted') FROM episodes"
        ).fetchone()
        teacher = teacher_counts(con)
        parity = [
            ParityRow(suite=s, original_accepted=o, synthetic_accepted=y, ratio=r, teacher_accepted=teacher.get(s, 0))
            for s, o, y, r in con.execute("SELECT suite, original_accepted, synthetic_accepted, ratio FROM parity")
            .fetchall()
        ]
        tasks = [
            TaskCount(suite=s, task=t, origin=o, attempted=n, accepted=a)
            for s, t, o, n, a in con.execute(TASK_COUNTS_SQL).fetchall()
        ]
        verdicts = [
            VerdictCount(suite=s, origin=o, verdict=v, episodes=n)
            for s, o, v, n in con.execute(
                "SELECT suite, origin, verdict, count(*) FROM episodes GROUP BY ALL ORDER BY ALL"
            ).fetchall()
        ]
        overlap = [
            SceneOverlapRow(suite=s, evaluation_scenes=n, overlapping_episodes=sum(counts),
                            by_origin=dict(zip(origins, counts)))
            for s, n, origins, counts in con.execute(SCENE_OVERLAP_SQL).fetchall()
        ]
        unknown = con.execute("SELECT count(*) FROM episodes WHERE verdict = 'accepted' AND scene IS NULL").fetchone()[0]
        return AuditReport(
            workspace=str(Path(workspace).resolve()), schema_version=m.version(), attempted=attempted,
            accepted=accepted, parity=parity, tasks=tasks, verdicts=verdicts, scene_overlap=overlap,
            unknown_scenes=unknown, pending_rollbacks=pending_rollbacks(Path(workspace), con),
        )


def audit_published(checkpoint_dir: Path, suites: Sequence[str] = HEADLINE_SUITES, *,
                    progress: bool = True) -> PublishedAudit:
    """Hold `checkpoint_dir`'s listed training scenes against every published evaluation scene of `suites`.

    The list is tied to the weights: a checkpoint whose weights do not hash to its record, or whose list belongs
    to other weights, is refused, and so is one without a list (nothing to audit without its workspace)."""
    from actvla.policy.checkpoint import verified_record  # torch: only when auditing one

    checkpoint_dir = Path(checkpoint_dir)
    record = verified_record(checkpoint_dir)
    rows = published_training_rows(checkpoint_dir, record)
    if not rows:
        raise ValueError(f"{checkpoint_dir} has no {TRAINING_SCENES_FILE}: it was not published with `actvla "
                         "publish`; audit the workspace that trained it (`actvla --workspace WS audit`), or publish "
                         "it from there")
    overlap = []
    for name in suites:
        tasks = load_suite(name).tasks
        scenes = {s for task in tqdm(tasks, desc=f"scenes of {name}", unit="task", leave=False, disable=not progress)
                  for s in published_scenes(task).values()}
        hits = Counter(origin for _, _, _, origin, scene in rows if scene in scenes)
        overlap.append(SceneOverlapRow(suite=name, evaluation_scenes=len(scenes), overlapping_episodes=sum(hits.values()),
                                       by_origin=dict(sorted(hits.items()))))
    return PublishedAudit(checkpoint=str(checkpoint_dir.resolve()), checkpoint_id=record.checkpoint_id,
                          sha256=record.sha256, training_episodes=len(rows), scene_overlap=overlap)


def pending_rollbacks(workspace: Path, con) -> list[PendingRollback]:
    """Journals of killed writers (`<dataset>.txn`, see actvla.recording.journal), with what their next writer does:
    a dataset may hold episodes of such a batch that the manifest does not, until then."""
    out = []
    for state in sorted((workspace / "datasets").glob(f"*/*.txn/{STATE_FILE}")):
        root = state.parent.with_name(state.parent.name[: -len(".txn")])
        uids = json.loads(state.read_text())["episode_uids"]
        known = con.execute("SELECT count(*) FROM episodes WHERE list_contains(?, episode_uid)", [uids]).fetchone()[0]
        out.append(PendingRollback(dataset_root=root.relative_to(workspace).as_posix(), episode_uids=uids,
                                   resolution="kept" if known == len(uids) else "rolled back"))
    return out


def render_text(report: AuditReport) -> str:
    parts = [
        f"manifest: {report.workspace}/manifest.duckdb (schema v{report.schema_version}); "
        f"{report.accepted} accepted of {report.attempted} attempted episodes",
        "",
        "parity (synthetic vs original = scripted + ingested, accepted episodes; teacher: another policy's "
        "rollouts replayed with cameras, counted apart)",
        _table(
            ["suite", "original", "synthetic", "ratio", "teacher"],
            [[p.suite, p.original_accepted, p.synthetic_accepted, "-" if p.ratio is None else f"{p.ratio:.2f}",
              p.teacher_accepted] for p in report.parity],
        ),
        "",
        "per task",
        _table(
            ["suite", "task", "origin", "attempted", "accepted", "rejected"],
            [[t.suite, t.task, t.origin or "-", t.attempted, t.accepted, t.rejected] for t in report.tasks],
        ),
        "",
        "verdicts",
        _table(["suite", "origin", "verdict", "episodes"],
               [[v.suite, v.origin, v.verdict, v.episodes] for v in report.verdicts]),
        "",
        "held out: training episodes (accepted, any origin) that start from a scene an evaluation uses (0 expected)",
        _overlap_table(report.scene_overlap),
    ]
    for p in report.pending_rollbacks:
        parts.append(f"pending rollback: {p.dataset_root}: episodes {', '.join(p.episode_uids)} of a killed writer are "
                     f"unresolved; the next run that writes this dataset resolves them ({p.resolution})")
    if report.unknown_scenes:
        parts.append(f"  {report.unknown_scenes} accepted episodes have no scene fingerprint (ingested, or recorded "
                     "before fingerprints): the check cannot see them")
    return "\n".join(parts) + "\n"


def _overlap_table(rows: list[SceneOverlapRow]) -> str:
    return _table(["evaluated suite", "scenes", "overlapping", "by origin"],
                  [[o.suite, o.evaluation_scenes, o.overlapping_episodes,
                    ", ".join(f"{k} {v}" for k, v in o.by_origin.items()) or "-"] for o in rows])


def _table(header: list[str], rows: list[list]) -> str:
    if not rows:
        return "  (none)"
    cells = [header] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    numeric = [all(_is_number(r[i]) for r in cells[1:]) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  " + "  ".join(c.rjust(w) if num else c.ljust(w) for c, w, num in zip(r, widths, numeric)).rstrip()

    sep = "  " + "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return text == "-"
    return True
