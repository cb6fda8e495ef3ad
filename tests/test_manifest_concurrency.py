"""Several processes on one manifest: each holds the file only per operation (real DuckDB files)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import duckdb
import pytest

from actvla.audit import audit
from actvla.manifest.db import LOCK_WAIT_ENV, MANIFEST_FILE, ManifestBusy, open_manifest
from actvla.manifest.episodes import insert_attempts
from schemas.episode import EpisodeAttempt, Origin, Verdict

REPO = Path(__file__).resolve().parents[1]

# Imported by every child; `attempt(uid)` is a rejected attempt (no dataset position to collide on).
PRELUDE = """
import sys, time
from pathlib import Path
from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import insert_attempts
from schemas.episode import EpisodeAttempt, Origin, Verdict

def attempt(uid):
    return EpisodeAttempt(episode_uid=uid, suite="libero_goal", task="t", origin=Origin.SCRIPTED, seed=0,
                          init_state_id=0, success=False, steps=1, step_budget=1, verdict=Verdict.FAILED,
                          reason="x", code_version="test", run_id="concurrency")

ws = Path(sys.argv[1])
"""


def _child(body: str, ws: Path, *args: str) -> subprocess.Popen:
    """A python process running PRELUDE + body; it reads its go signal / release from stdin."""
    code = PRELUDE + textwrap.dedent(body)
    return subprocess.Popen([sys.executable, "-c", code, str(ws), *args], cwd=REPO, text=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_ready(proc: subprocess.Popen) -> None:
    line = proc.stdout.readline()
    assert line == "ready\n", line + proc.stderr.read()


def _finish(proc: subprocess.Popen) -> str:
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return out


def _attempt(uid: str) -> EpisodeAttempt:
    return EpisodeAttempt(episode_uid=uid, suite="libero_goal", task="t", origin=Origin.SCRIPTED, seed=0,
                          init_state_id=0, success=False, steps=1, step_budget=1, verdict=Verdict.FAILED,
                          reason="x", code_version="test", run_id="concurrency")


def test_three_processes_write_one_manifest_at_once_and_no_row_is_lost(tmp_path):
    """One row per connection, three writers at once: before the turn lock (Manifest._turn), DuckDB
    alone lost a committed row in 2 of 6 runs of 3 x 150 rows; every row must be there, once."""
    open_manifest(tmp_path)
    writer = """
    m = open_manifest(ws)
    print("ready", flush=True)
    sys.stdin.readline()  # go: all start together
    for k in range(80):
        insert_attempts(m, [attempt(f"{sys.argv[2]}-{k:02d}")])
        time.sleep(0.01)  # a stage's work between operations
    """
    procs = [_child(writer, tmp_path, name) for name in ("a", "b", "c")]
    for p in procs:
        _wait_ready(p)
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    for p in procs:
        _finish(p)

    m = open_manifest(tmp_path, read_only=True)
    rows = m.fetchall("SELECT episode_uid FROM episodes ORDER BY created_at")
    uids = [u for (u,) in rows]
    assert sorted(uids) == [f"{w}-{k:02d}" for w in "abc" for k in range(80)]  # every row, once
    switches = sum(x[0] != y[0] for x, y in zip(uids, uids[1:]))
    assert switches > 10, uids  # they did take turns, not one after the other


def test_a_process_holding_a_manifest_open_locks_out_no_reader_or_writer(tmp_path):
    holder = """
    m = open_manifest(ws)  # a stage that opened the manifest at its start
    insert_attempts(m, [attempt("held-0")])
    print("ready", flush=True)
    sys.stdin.readline()
    insert_attempts(m, [attempt("held-1")])  # still usable after others wrote
    """
    proc = _child(holder, tmp_path)
    try:
        _wait_ready(proc)
        assert audit(tmp_path).attempted == 1
        assert open_manifest(tmp_path, read_only=True, lock_wait_s=5).fetchone("SELECT count(*) FROM episodes") == (1,)
        insert_attempts(open_manifest(tmp_path, lock_wait_s=5), [_attempt("other")])
        proc.stdin.write("release\n")
        proc.stdin.flush()
        _finish(proc)
    finally:
        proc.kill()
    m = open_manifest(tmp_path, read_only=True)
    assert {u for (u,) in m.fetchall("SELECT episode_uid FROM episodes")} == {"held-0", "held-1", "other"}


BLOCKER = """
with open_manifest(ws).transaction() as con:  # a transaction that does not end
    con.execute("SELECT 1")
    print("ready", flush=True)
    sys.stdin.readline()
"""


@pytest.mark.parametrize("read_only", [False, True])
def test_a_lock_held_past_the_wait_names_the_file_and_its_holder(tmp_path, read_only):
    open_manifest(tmp_path)
    proc = _child(BLOCKER, tmp_path)
    try:
        _wait_ready(proc)
        started = time.monotonic()
        with pytest.raises(ManifestBusy) as caught:
            open_manifest(tmp_path, read_only=read_only, lock_wait_s=0.5)
        assert 0.4 < time.monotonic() - started < 5
        message = str(caught.value)
        assert str(tmp_path / MANIFEST_FILE) in message and "held by another actvla process" in message
        assert f"PID {proc.pid}" in message and "rerun" in message
        proc.stdin.write("release\n")
        proc.stdin.flush()
        _finish(proc)
    finally:
        proc.kill()
    assert open_manifest(tmp_path, read_only=read_only, lock_wait_s=0.5).version() > 0  # free again


def test_the_lock_wait_comes_from_the_environment_and_a_bad_value_is_named(tmp_path, monkeypatch):
    open_manifest(tmp_path)
    monkeypatch.setenv(LOCK_WAIT_ENV, "0.5")
    proc = _child(BLOCKER, tmp_path)
    try:
        _wait_ready(proc)
        started = time.monotonic()
        with pytest.raises(ManifestBusy, match=f"0.5 s.*{LOCK_WAIT_ENV}"):
            open_manifest(tmp_path)
        assert time.monotonic() - started < 5  # not the 60 s default
    finally:
        proc.kill()
        proc.wait()
    monkeypatch.setenv(LOCK_WAIT_ENV, "soon")
    with pytest.raises(ValueError, match=f"{LOCK_WAIT_ENV}='soon' is not a number of seconds"):
        open_manifest(tmp_path)
    monkeypatch.setenv(LOCK_WAIT_ENV, "-1")
    with pytest.raises(ValueError, match="unset it or set e.g. 300"):
        open_manifest(tmp_path)


def test_other_io_errors_are_not_waited_out(tmp_path):
    (tmp_path / MANIFEST_FILE).mkdir()  # a directory where the file should be
    started = time.monotonic()
    with pytest.raises(duckdb.IOException, match="Is a directory"):
        open_manifest(tmp_path, lock_wait_s=30)
    assert time.monotonic() - started < 5



def test_a_connection_opened_inside_another_reuses_the_writers_turn(tmp_path):
    m = open_manifest(tmp_path, lock_wait_s=0.5)  # without reuse, the inner connect would wait out its own lock
    with m.transaction() as con:
        con.execute("SELECT 1")
        assert m.fetchone("SELECT count(*) FROM episodes") == (0,)
    insert_attempts(m, [_attempt("after")])  # and the turn was released
    assert m.fetchone("SELECT count(*) FROM episodes") == (1,)
