"""The job database's schema comes from Alembic (service/migrations): a new SQLite database is made at
the newest revision, one made by `create_all` before Alembic (main fdd7690, tests/data/) upgrades and
keeps its rows, the migrated schema equals the SQLAlchemy models, and a damaged database is refused at
start with one line naming it (PostgreSQL: tests/test_farm.py)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import inspect

from service.app import create_app
from service.migrations import current_revision, head_revision
from service.settings import Settings
from service.store import DataDirError, JobStore
from service.tables import Base
from tests.test_service_support import FAKE_CALLABLE

OLD_SCHEMA = Path(__file__).parent / "data" / "schema_before_alembic.sql"
REPO = Path(__file__).resolve().parents[1]


def schema_diff(engine) -> list:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with engine.connect() as conn:
        return compare_metadata(MigrationContext.configure(conn), Base.metadata)


def make_old_database(path: Path) -> None:
    """The pre-Alembic schema with one scene and one finished bake in it."""
    con = sqlite3.connect(path)
    con.executescript(OLD_SCHEMA.read_text())
    now = time.time()
    con.execute("INSERT INTO scenes VALUES (?, 'glb', 'scene.glb', 10, '{\"id\": \"s1\"}', ?)", ("s" * 64, now))
    con.execute("INSERT INTO scene_owners VALUES (?, '', ?)", ("s" * 64, now))
    con.execute(
        "INSERT INTO bakes (id, owner, scene_id, cache_key, request, status, progress, stage, output_id, cached,"
        " cancel_requested, attempts, created_at, started_at, finished_at, updated_at)"
        " VALUES (?, '', ?, 'k', '{\"volumes\": \"auto\", \"preset\": \"draft\", \"settings\": {}, \"cameras\": []}',"
        " 'succeeded', 1.0, 'done', ?, 0, 0, 1, ?, ?, ?, ?)",
        ("b" * 32, "s" * 64, "b" * 32, now, now, now, now),
    )
    con.commit()
    con.close()


def test_a_new_sqlite_database_is_made_at_the_newest_revision(tmp_path):
    store = JobStore(f"sqlite:///{tmp_path / 'new.db'}")
    store.migrate()
    assert current_revision(store.engine) == head_revision() != "0001"
    assert schema_diff(store.engine) == []
    store.migrate()  # a second start changes nothing
    assert current_revision(store.engine) == head_revision()
    store.dispose()


def test_a_database_from_before_alembic_upgrades_and_keeps_its_rows(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    make_old_database(data / "probebake.db")
    with TestClient(create_app(Settings(data=data, workers=0, bake_callable=FAKE_CALLABLE))) as client:
        bake = client.get("/v1/bakes/" + "b" * 32)
        assert bake.status_code == 200, bake.text
        assert bake.json()["status"] == "succeeded" and bake.json()["attempts"] == 1
        store = client.app.state.ctx.store
        assert current_revision(store.engine) == head_revision()
        assert schema_diff(store.engine) == []
        indexes = {ix["name"] for ix in inspect(store.engine).get_indexes("bakes")}
        assert {"ix_bakes_queue_order", "ix_bakes_owner_status", "ix_bakes_status"} <= indexes


def test_the_status_column_holds_the_enum_values_as_text(tmp_path):
    """The Enum column stores 'queued' etc. as before (no native enum), and refuses other strings."""
    store = JobStore(f"sqlite:///{tmp_path / 'e.db'}")
    store.migrate()
    make_rows = sqlite3.connect(tmp_path / "e.db")
    make_rows.executescript("""
        INSERT INTO scenes VALUES ('s', 'glb', 'x', 1, '{}', 0);
        INSERT INTO bakes (id, owner, scene_id, cache_key, request, status, progress, output_id, cached,
          cancel_requested, attempts, created_at, updated_at)
          VALUES ('b1', '', 's', 'k', '{}', 'queued', 0, 'b1', 0, 0, 0, 0, 0);
    """)
    make_rows.commit()
    make_rows.close()
    from service.models import BakeStatus

    rec = store.get_bake("b1")
    assert rec.status is BakeStatus.queued
    assert store.claim_next("w") is not None
    assert sqlite3.connect(tmp_path / "e.db").execute("SELECT status FROM bakes").fetchone() == ("running",)
    store.dispose()


def _corrupt_pages(db: Path) -> None:
    raw = bytearray(db.read_bytes())
    page = int.from_bytes(raw[16:18], "big") or 65536
    for start in range(page, len(raw), page):   # every page but the header page: b-tree pages garbled
        raw[start:start + 64] = b"\xa5" * 64
    db.write_bytes(bytes(raw))


def test_a_damaged_database_is_refused_with_one_line(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    make_old_database(data / "probebake.db")
    JobStore(f"sqlite:///{data / 'probebake.db'}").migrate()
    (data / "probebake.db-wal").unlink(missing_ok=True)
    _corrupt_pages(data / "probebake.db")
    with pytest.raises(DataDirError) as err:
        create_app(Settings(data=data, workers=0))
    message = str(err.value)
    assert "\n" not in message and str(data / "probebake.db") in message, message

    header = tmp_path / "header"
    header.mkdir()
    (header / "probebake.db").write_bytes(b"this is not a database" * 100)
    proc = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--data", str(header), "--port", "0"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("probebake: error: job database "), proc.stderr
    assert str(header / "probebake.db") in lines[0]


def test_an_unusable_data_folder_is_one_line(tmp_path):
    """A data folder whose bakes/ is a file (the service cannot make its folders): one line, no traceback."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "bakes").write_text("not a folder")
    with pytest.raises(DataDirError) as err:
        create_app(Settings(data=data, workers=0))
    assert str(data) in str(err.value) and "\n" not in str(err.value)


def test_healthz_reports_a_database_that_breaks_while_running(make_client_for_health):
    client, db = make_client_for_health
    first = client.get("/healthz")   # the database is fine; no worker runs (workers=0, none external)
    assert first.status_code == 503 and first.json()["detail"]["code"] == "worker_down", first.text
    client.app.state.ctx.store.engine.dispose()
    db.unlink()
    db.write_bytes(b"garbage" * 1000)
    r = client.get("/healthz")
    assert r.status_code == 503 and r.json()["detail"]["code"] == "database_down", r.text


@pytest.fixture
def make_client_for_health(tmp_path):
    data = tmp_path / "data"
    with TestClient(create_app(Settings(data=data, workers=0, bake_callable=FAKE_CALLABLE))) as client:
        yield client, data / "probebake.db"


def test_a_worker_on_a_database_that_breaks_waits_instead_of_spinning(tmp_path, caplog):
    import logging
    import threading

    from service.worker import Worker

    data = tmp_path / "data"
    settings = Settings(data=data, workers=0, bake_callable=FAKE_CALLABLE, poll_interval_s=0.01,
                        heartbeat_interval_s=0.05)
    create_app(settings).state.ctx.store.dispose()
    worker = Worker(settings)
    worker.store.engine.dispose()
    db = data / "probebake.db"
    for leftover in (db, db.with_name("probebake.db-wal"), db.with_name("probebake.db-shm")):
        leftover.unlink(missing_ok=True)
    db.write_bytes(b"garbage" * 1000)
    caplog.set_level(logging.INFO, logger="probebake.worker")
    thread = threading.Thread(target=worker.run_forever, daemon=True)
    thread.start()
    time.sleep(2.0)
    worker.stopping.set()
    thread.join(40)
    assert not thread.is_alive()
    loop_lines = [r for r in caplog.records if r.name == "probebake.worker" and r.levelno >= logging.ERROR
                  and "heartbeat" not in r.getMessage()]
    # one line naming the database, then silence while it waits (a spinning loop logs ~100 here)
    assert 1 <= len(loop_lines) <= 3, [r.getMessage() for r in loop_lines]
    assert str(db) in loop_lines[0].getMessage()
