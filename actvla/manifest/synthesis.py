"""The synthesis tables (migrations 41-49).

- ``synthetic_episodes``: provenance of every steered attempt (composition, base tasks,
  latent ids, λ, checkpoint sha256, steering, seed, worker), keyed by episode_uid; its
  outcome and dataset position are the ``episodes`` row of the same uid (dual filter:
  every attempt has one, accepted or not). Written in the transaction of that ``episodes``
  row (`provenance_of`), so a reader never sees one table ahead of the other; the staged file
  keeps the provenance until then.
- ``lambda_probes``: the yield of every λ candidate probed for a composition, and which
  one was chosen.

Migration 43 rebuilds ``synthetic_episodes`` to admit λ = 0: the unsteered attempts (steering
``<driver>:none``, latent ids '') of mode 'none'.
"""
from __future__ import annotations

from collections.abc import Sequence

from actvla.manifest.db import Manifest, register_migration
from actvla.manifest.episodes import CompanionRows
from schemas.episode import EpisodeAttempt
from schemas.synthesis import LambdaProbe, SyntheticAttempt, TargetScope


def _synthetic_episodes_table(name: str, lam_check: str) -> str:
    """The CREATE TABLE of synthetic_episodes; migration 43 rebuilds it with another λ check."""
    return f"""CREATE TABLE {name} (
            episode_uid VARCHAR PRIMARY KEY,
            composition_id VARCHAR NOT NULL,
            ood_suite VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            base_a VARCHAR NOT NULL,
            base_b VARCHAR NOT NULL,
            latent_a VARCHAR NOT NULL,
            latent_b VARCHAR NOT NULL,
            lam INTEGER NOT NULL CHECK ({lam_check}),
            phase VARCHAR NOT NULL CHECK (phase IN ('probe', 'main')),
            attempt INTEGER NOT NULL,
            checkpoint_sha256 VARCHAR NOT NULL,
            steering VARCHAR NOT NULL,
            seed BIGINT NOT NULL,
            init_state_id INTEGER NOT NULL,
            worker VARCHAR NOT NULL,
            verdict VARCHAR NOT NULL,
            reason VARCHAR NOT NULL,
            created_at TIMESTAMPTZ DEFAULT current_timestamp
        )"""


register_migration(
    41,
    "synthetic_episodes: provenance of every steered attempt",
    [_synthetic_episodes_table("synthetic_episodes", "lam > 0")],
)

register_migration(
    42,
    "lambda_probes: yield per λ candidate of a composition, and the chosen one",
    [
        """CREATE TABLE lambda_probes (
            composition_id VARCHAR NOT NULL,
            checkpoint_sha256 VARCHAR NOT NULL,
            steering VARCHAR NOT NULL,
            lam INTEGER NOT NULL,
            attempts INTEGER NOT NULL,
            accepted INTEGER NOT NULL,
            chosen BOOLEAN NOT NULL,
            updated_at TIMESTAMPTZ DEFAULT current_timestamp,
            PRIMARY KEY (composition_id, checkpoint_sha256, steering, lam)
        )""",
    ],
)

register_migration(
    43,
    "synthetic_episodes: admit lam = 0, the unsteered attempts of mode 'none'",
    [
        # DuckDB cannot drop a CHECK constraint: copy into a table with the new one, then swap
        _synthetic_episodes_table("synthetic_episodes_v43", "lam >= 0"),
        "INSERT INTO synthetic_episodes_v43 SELECT * FROM synthetic_episodes",
        "DROP TABLE synthetic_episodes",
        "ALTER TABLE synthetic_episodes_v43 RENAME TO synthetic_episodes",
    ],
)

_ATTEMPT_COLUMNS = tuple(SyntheticAttempt.model_fields)


def insert_synthetic_attempts(manifest: Manifest, attempts: list[SyntheticAttempt]) -> None:
    """Enter provenance rows; a uid already present is kept (reruns add nothing)."""
    if not attempts:
        return
    with manifest.transaction() as con:
        _insert_provenance(con, attempts)


def provenance_of(attempts: list[SyntheticAttempt]) -> CompanionRows:
    """Companion rows for `insert_attempts`: each episode's provenance enters with its `episodes` row."""
    by_uid = {a.episode_uid: a for a in attempts}

    def insert(con, episodes: list[EpisodeAttempt]) -> None:
        _insert_provenance(con, [by_uid[e.episode_uid] for e in episodes if e.episode_uid in by_uid])

    return insert


def _insert_provenance(con, attempts: list[SyntheticAttempt]) -> None:
    sql = (
        f"INSERT INTO synthetic_episodes ({', '.join(_ATTEMPT_COLUMNS)}) "
        f"VALUES ({', '.join('?' for _ in _ATTEMPT_COLUMNS)}) ON CONFLICT (episode_uid) DO NOTHING"
    )
    if attempts:
        con.executemany(sql, [[getattr(a, c) for c in _ATTEMPT_COLUMNS] for a in attempts])


def attempt_tallies(
    manifest: Manifest, composition_id: str, checkpoint_sha256: str, steerings: Sequence[str]
) -> dict[int, tuple[int, int]]:
    """{λ: (recorded attempts, accepted)} of one composition under one checkpoint and any of `steerings`
    (unsteered attempts have λ 0, steered ones λ > 0, so two steerings do not share a key)."""
    rows = manifest.fetchall(
        """SELECT s.lam, count(*), count(*) FILTER (WHERE e.verdict = 'accepted')
           FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE s.composition_id = ? AND s.checkpoint_sha256 = ? AND list_contains(?, s.steering) GROUP BY s.lam""",
        [composition_id, checkpoint_sha256, list(steerings)],
    )
    return {int(lam): (int(n), int(ok)) for lam, n, ok in rows}


def accepted_in_dataset(manifest: Manifest, composition_id: str, scope: TargetScope | None = None) -> int:
    """Accepted synthetic episodes of one composition, the count parity is measured on: whichever
    checkpoint and steering made them (what its dataset holds), or only those of `scope` (one chain's)."""
    rows = manifest.fetchall(
        """SELECT s.checkpoint_sha256, s.steering, e.dataset_root, e.dataset_episode_index
           FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE s.composition_id = ? AND e.verdict = 'accepted'""",
        [composition_id],
    )
    if scope is None:
        return len(rows)
    steered, held, how = set(scope.checkpoints), set(scope.episodes), set(scope.steerings)
    return sum(
        (sha in steered and (not how or steering in how)) or (str(root), int(index)) in held
        for sha, steering, root, index in rows
    )


def rejected_reasons(
    manifest: Manifest, composition_id: str, checkpoint_sha256: str, steerings: Sequence[str]
) -> list[tuple[str, str]]:
    """(verdict, reason) of every rejected attempt of one composition under one checkpoint and any of `steerings`."""
    rows = manifest.fetchall(
        """SELECT e.verdict, e.reason FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE s.composition_id = ? AND s.checkpoint_sha256 = ? AND list_contains(?, s.steering)
             AND e.verdict <> 'accepted'""",
        [composition_id, checkpoint_sha256, list(steerings)],
    )
    return [(str(v), str(r)) for v, r in rows]


def probe_tally(
    manifest: Manifest, composition_id: str, checkpoint_sha256: str, steering: str, lam: int, probe_attempts: int
) -> tuple[int, int]:
    """(recorded, accepted) among the first `probe_attempts` attempts of one λ: the probe's yield."""
    row = manifest.fetchone(
        """SELECT count(*), count(*) FILTER (WHERE e.verdict = 'accepted')
           FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE s.composition_id = ? AND s.checkpoint_sha256 = ? AND s.steering = ? AND s.lam = ? AND s.attempt < ?""",
        [composition_id, checkpoint_sha256, steering, lam, probe_attempts],
    )
    return int(row[0]), int(row[1])


def record_probes(manifest: Manifest, probes: list[LambdaProbe], chosen: LambdaProbe) -> None:
    with manifest.transaction() as con:
        for p in probes:
            con.execute(
                "INSERT OR REPLACE INTO lambda_probes (composition_id, checkpoint_sha256, steering, lam, attempts, "
                "accepted, chosen, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, current_timestamp)",
                [p.composition_id, p.checkpoint_sha256, p.steering, p.lam, p.attempts, p.accepted, p == chosen],
            )


def composition_yields(manifest: Manifest, checkpoint_sha256: str | None = None) -> dict[str, tuple[int, int]]:
    """{composed instruction: (accepted, recorded attempts)}, over every λ and steering (of one checkpoint if given)."""
    rows = manifest.fetchall(
        """SELECT s.task, count(*) FILTER (WHERE e.verdict = 'accepted'), count(*)
           FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE ? IS NULL OR s.checkpoint_sha256 = ? GROUP BY s.task ORDER BY s.task""",
        [checkpoint_sha256, checkpoint_sha256],
    )
    return {task: (int(ok), int(n)) for task, ok, n in rows}


def recorded_attempts(manifest: Manifest, composition_id: str, checkpoint_sha256: str, steering: str, lam: int) -> set[int]:
    """Attempt indices of one (composition, λ) sequence that have an `episodes` row."""
    rows = manifest.fetchall(
        """SELECT s.attempt FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE s.composition_id = ? AND s.checkpoint_sha256 = ? AND s.steering = ? AND s.lam = ?""",
        [composition_id, checkpoint_sha256, steering, lam],
    )
    return {int(r[0]) for r in rows}


def synthetic_share(
    manifest: Manifest, ood_suite: str, base_suite: str, taken: Sequence[int] | None = None,
    origin: str = "synthetic",
) -> tuple[float, str] | None:
    """Parity per task, as the method means it: (the most synthetic episodes one composed task of an OOD suite
    holds over its base suite's accepted originals per task, that task); None without originals or synthetic
    episodes. `taken`: the only dataset episodes of the OOD suite's synthetic data a training mix takes.
    `origin='teacher'`: the same share of its teacher episodes (actvla.teacher), counted apart from the synthetic."""
    if origin not in ("synthetic", "teacher"):
        raise ValueError(f"origin {origin!r}: parity is measured for synthetic or teacher episodes")
    original, tasks = manifest.fetchone(
        "SELECT count(*), count(DISTINCT task) FROM episodes WHERE verdict = 'accepted' AND suite = ? "
        "AND origin IN ('scripted', 'ingested')",
        [base_suite],
    )
    top = manifest.fetchone(
        """SELECT task, count(*) FROM episodes WHERE verdict = 'accepted' AND suite = ? AND origin = ?
             AND (? IS NULL OR list_contains(?, dataset_episode_index))
           GROUP BY task ORDER BY 2 DESC, 1 LIMIT 1""",
        [ood_suite, origin, None if taken is None else list(taken), None if taken is None else list(taken)],
    )
    if not original or top is None:
        return None
    return top[1] / (original / tasks), top[0]


def accepted_rollouts_of(
    manifest: Manifest, ood_suites: Sequence[str], checkpoint_sha256s: Sequence[str], steerings: Sequence[str] = ()
) -> list[tuple[str, str, int]]:
    """(composition id, dataset root (workspace-relative), episode index) of the OOD suites' accepted
    rollouts of these checkpoints under these steering keys (() = any): one chain of iterations' synthetic
    data, nobody else's."""
    rows = manifest.fetchall(
        """SELECT s.composition_id, e.dataset_root, e.dataset_episode_index
           FROM synthetic_episodes s JOIN episodes e USING (episode_uid)
           WHERE e.verdict = 'accepted' AND list_contains(?, s.ood_suite) AND list_contains(?, s.checkpoint_sha256)
             AND (len(?) = 0 OR list_contains(?, s.steering))
           ORDER BY 2, 3""",
        [list(ood_suites), list(checkpoint_sha256s), list(steerings), list(steerings)],
    )
    return [(str(c), str(root), int(index)) for c, root, index in rows]
