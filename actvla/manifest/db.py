"""Connections, schema versioning and migrations of `<workspace>/manifest.duckdb`.

Each module that owns tables registers its migrations here by appending to MIGRATIONS
(version, description, statements). Each table module owns a range of versions, and a
migration runs when its version is not yet recorded (so a module added later still gets its
tables in an existing workspace); a database newer than the code is refused instead of
being silently misread.
"""
from __future__ import annotations

import fcntl
import os
import random
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

import duckdb

MANIFEST_FILE = "manifest.duckdb"
# How long opening waits for another process to release the file, and DuckDB's words for that case
# (it raises an IOException, as for a missing directory or a full disk, which are not waited out).
# ACTVLA_MANIFEST_LOCK_WAIT_S overrides the wait for every stage of a run (e.g. during a long audit).
LOCK_WAIT_S = 60.0
LOCK_WAIT_ENV = "ACTVLA_MANIFEST_LOCK_WAIT_S"
LOCK_CONFLICT = "Conflicting lock is held"
# Beside the file: our own turn-taking lock, held from connect until close has returned (see Manifest._turn).
TURN_LOCK_SUFFIX = ".lock"


class _HeldTurns(threading.local):
    """Manifests whose turn this thread holds (a connect nested in another reuses it)."""

    def __init__(self) -> None:
        self.paths: set[Path] = set()


_HELD_TURNS = _HeldTurns()

# (version, description, [SQL statements]); append new versions, never edit applied ones.
MIGRATIONS: list[tuple[int, str, list[str]]] = []


def register_migration(version: int, description: str, statements: list[str]) -> None:
    if any(v == version for v, _, _ in MIGRATIONS):
        raise RuntimeError(f"manifest migration {version} registered twice")
    MIGRATIONS.append((version, description, statements))
    MIGRATIONS.sort(key=lambda m: m[0])


def code_schema_version() -> int:
    _load_table_modules()
    return max((v for v, _, _ in MIGRATIONS), default=0)


# Modules that register migrations; version ranges: episodes/suites/tasks 1-19 (ingests 10-14),
# compositions 20-29, checkpoints/evaluations 30-39, latents/synthesis 40-49, scenes 50, teacher 51-59.
TABLE_MODULES = (
    "actvla.manifest.tables", "actvla.manifest.ingests",
    "actvla.manifest.compositions",
    "actvla.manifest.checkpoints",
    "actvla.manifest.evaluations",
    "actvla.manifest.latents", "actvla.manifest.synthesis",
    "actvla.manifest.scenes", "actvla.manifest.teacher",
)


def _load_table_modules() -> None:
    """Import the modules that register tables (kept here so every opener sees all of them)."""
    import importlib

    for name in TABLE_MODULES:
        importlib.import_module(name)


class ManifestBusy(TimeoutError):
    """Another process kept the manifest file locked for longer than we were willing to wait."""


class Manifest:
    """The manifest file with its schema brought up to date, opened anew for each operation.

    DuckDB lets one process at a time open a file read-write (or several read-only), so no
    connection is held between operations: two stages, or a stage and `actvla audit`, can share
    a workspace and take turns. Opening waits out another process's lock for `lock_wait_s`.
    """

    def __init__(self, path: Path, *, read_only: bool = False, lock_wait_s: float | None = None):
        self.path = Path(path)
        self.read_only = read_only
        self.lock_wait_s = default_lock_wait_s() if lock_wait_s is None else lock_wait_s
        if read_only and not self.path.exists():
            raise FileNotFoundError(
                f"no manifest at {self.path}; run a stage first (e.g. `actvla originals --suite libero_goal`)"
            )
        if not read_only:
            _check_writable(self.path.parent)
        with self.connect() as con:  # once per Manifest, not per connection
            if read_only:
                self._check_version(con)
            else:
                self._migrate(con)

    @contextmanager
    def connect(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection for one operation (statements autocommit); the file is locked only inside."""
        deadline = time.monotonic() + self.lock_wait_s
        with self._turn(deadline):
            con = self._open(deadline)
            try:
                yield con
            finally:
                con.close()

    @contextmanager
    def transaction(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection inside one transaction: committed on exit, rolled back on an exception."""
        with self.connect() as con, _transaction(con):
            yield con

    def fetchall(self, sql: str, params: Sequence = ()) -> list[tuple]:
        with self.connect() as con:
            return con.execute(sql, params).fetchall()

    def fetchone(self, sql: str, params: Sequence = ()) -> tuple | None:
        with self.connect() as con:
            return con.execute(sql, params).fetchone()

    def version(self) -> int:
        with self.connect() as con:
            return _version(con)

    @contextmanager
    def _turn(self, deadline: float) -> Iterator[None]:
        """A writer's turn on the file: an exclusive flock on `<manifest>.lock`, held until `close()` returned.

        DuckDB's own file lock is not enough between processes that open and close in turn: with
        three processes inserting one row per connection, 2 of 6 runs lost a committed row (DuckDB
        2.0.1; tests/test_manifest_concurrency.py). DuckDB checkpoints its WAL on close, so holding
        our lock past `close()` serialises whole write connections. The holder writes its PID into
        the lock file (named when a wait runs out); a connection opened inside another one in the same
        thread reuses the turn. Readers write nothing and take DuckDB's lock only, so a read-only copy
        of a workspace stays readable."""
        held = _HELD_TURNS.paths
        if self.read_only or self.path in held:
            yield
            return
        fd = os.open(self.path.with_name(self.path.name + TURN_LOCK_SUFFIX), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            pause = 0.005
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
                    pause = self._wait(deadline, pause, f"another actvla process (PID {holder or 'unknown'}) is writing")
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            held.add(self.path)
            try:
                yield
            finally:
                held.discard(self.path)
        finally:
            os.close(fd)  # releases the flock

    def _open(self, deadline: float) -> duckdb.DuckDBPyConnection:
        """Connect, waiting (with growing pauses) while another process holds the file's lock."""
        pause = 0.005
        while True:
            try:
                return duckdb.connect(str(self.path), read_only=self.read_only)
            except duckdb.IOException as exc:
                if LOCK_CONFLICT not in str(exc):
                    raise
                pause = self._wait(deadline, pause, str(exc))

    def _wait(self, deadline: float, pause: float, why: str) -> float:
        """Sleep a jittered, doubling pause (at most 0.2 s) before the deadline; ManifestBusy after it."""
        left = deadline - time.monotonic()
        if left <= 0:
            raise ManifestBusy(
                f"the manifest {self.path} is held by another actvla process (or a DuckDB shell or "
                f"notebook) and stayed locked for {self.lock_wait_s:g} s: {why}. Stages lock it only "
                "for single statements, so let that process finish, or stop it or close the shell, "
                f"then rerun (or give stages a longer wait with {LOCK_WAIT_ENV}=SECONDS)"
            )
        time.sleep(min(left, pause * random.uniform(0.5, 1.5)))
        return min(2 * pause, 0.2)

    def discard_if_empty(self) -> bool:
        """Delete the file (and its WAL and turn lock) when no table holds a row; True if deleted.

        For a command that failed in a workspace without a manifest: the empty file it created would
        tell later readers that a stage ran there. Checked and deleted inside our turn, so a writer
        that is adding the first row meanwhile keeps its file."""
        deadline = time.monotonic() + self.lock_wait_s
        with self._turn(deadline):
            con = self._open(deadline)
            try:
                tables = con.execute(
                    "SELECT table_name FROM duckdb_tables() WHERE table_name <> 'schema_version'").fetchall()
                if any(con.execute(f'SELECT count(*) FROM "{t}"').fetchone()[0] for (t,) in tables):
                    return False
            finally:
                con.close()
            for leftover in (self.path, self.path.with_name(self.path.name + ".wal"),
                             self.path.with_name(self.path.name + TURN_LOCK_SUFFIX)):
                leftover.unlink(missing_ok=True)
        return True

    def _migrate(self, con: duckdb.DuckDBPyConnection) -> None:
        _load_table_modules()
        con.execute(
            "CREATE TABLE IF NOT EXISTS schema_version (version INTEGER, description VARCHAR, "
            "applied_at TIMESTAMPTZ DEFAULT current_timestamp)"
        )
        current = _version(con)
        newest = code_schema_version()
        if current > newest:
            raise RuntimeError(
                f"{self.path} has manifest schema v{current} but this code knows up to v{newest}; "
                "upgrade actvla or use another workspace"
            )
        applied = {int(v) for (v,) in con.execute("SELECT version FROM schema_version").fetchall()}
        for version, description, statements in MIGRATIONS:
            if version in applied:  # by set, not by max: table modules own separate version ranges
                continue
            with _transaction(con):
                for sql in statements:
                    con.execute(sql)
                con.execute("INSERT INTO schema_version (version, description) VALUES (?, ?)", [version, description])

    def _check_version(self, con: duckdb.DuckDBPyConnection) -> None:
        if _version(con) > code_schema_version():
            raise RuntimeError(f"{self.path} was written by a newer actvla; upgrade to read it")

    def __enter__(self) -> "Manifest":
        return self

    def __exit__(self, *exc) -> None:
        """Nothing to release: no connection outlives its operation."""


def default_lock_wait_s() -> float:
    """Seconds to wait for another process's lock: ACTVLA_MANIFEST_LOCK_WAIT_S, else LOCK_WAIT_S."""
    raw = os.environ.get(LOCK_WAIT_ENV, "").strip()
    if not raw:
        return LOCK_WAIT_S
    try:
        seconds = float(raw)
    except ValueError:
        seconds = -1.0
    if not seconds >= 0:
        raise ValueError(f"{LOCK_WAIT_ENV}={raw!r} is not a number of seconds >= 0; unset it or set e.g. 300")
    return seconds


def open_manifest(workspace: Path, *, read_only: bool = False, lock_wait_s: float | None = None) -> Manifest:
    return Manifest(Path(workspace) / MANIFEST_FILE, read_only=read_only, lock_wait_s=lock_wait_s)


@contextmanager
def _transaction(con: duckdb.DuckDBPyConnection) -> Iterator[None]:
    con.execute("BEGIN TRANSACTION")
    try:
        yield
    except BaseException:
        con.execute("ROLLBACK")
        raise
    con.execute("COMMIT")


def _version(con: duckdb.DuckDBPyConnection) -> int:
    try:
        row = con.execute("SELECT max(version) FROM schema_version").fetchone()
    except duckdb.CatalogException:
        return 0
    return int(row[0] or 0)


def _check_writable(directory: Path) -> None:
    """Probe with an unnamed temporary file: a fixed probe name raced between processes opening at once."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as exc:
        raise PermissionError(
            f"workspace {directory} is not writable ({exc.strerror}); pass --workspace DIR pointing to a writable place"
        ) from exc
