"""Fixtures for tests against real PostgreSQL and Redis servers (the distributed mode).

Each test gets a database of its own (`pbtest_<random>`, dropped afterwards) and a Redis key prefix of
its own (its keys deleted afterwards), so runs never collide. Servers: PROBEBAKE_TEST_POSTGRES_URL
(default postgresql://postgres@127.0.0.1:5432/postgres, an account that may create databases) and
PROBEBAKE_TEST_REDIS_URL (default redis://127.0.0.1:6379/0). Absent servers: skipped with the
reason, or failed under PROBEBAKE_REQUIRE_SERVICES=1 (tests/conftest.py: require_service).
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass

import pytest

from tests.conftest import require_service

POSTGRES_ADMIN = os.environ.get("PROBEBAKE_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("PROBEBAKE_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


@dataclass
class FarmServers:
    database_url: str  # postgresql+psycopg://... of this test's own database
    broker_url: str
    redis_prefix: str


def _admin():
    try:
        import psycopg
    except ImportError as exc:
        require_service(f"psycopg is not installed ({exc}): pip install -e '.[farm]'")
    try:
        return psycopg.connect(POSTGRES_ADMIN, connect_timeout=3, autocommit=True)
    except Exception as exc:
        require_service(f"no PostgreSQL server at {POSTGRES_ADMIN}: {type(exc).__name__}: {exc}".strip())


def _redis():
    try:
        import redis
    except ImportError as exc:
        require_service(f"redis (celery[redis]) is not installed ({exc}): pip install -e '.[farm]'")
    client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=3)
    try:
        client.ping()
    except Exception as exc:
        require_service(f"no Redis server at {REDIS_URL}: {type(exc).__name__}: {exc}")
    return client


def postgres_url(database: str) -> str:
    from sqlalchemy.engine import make_url

    url = make_url(POSTGRES_ADMIN).set(drivername="postgresql+psycopg", database=database)
    return url.render_as_string(hide_password=False)


@pytest.fixture
def postgres_database():
    """The URL of a new, empty PostgreSQL database, dropped after the test."""
    admin = _admin()
    name = f"pbtest_{uuid.uuid4().hex[:12]}"
    admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield postgres_url(name)
    finally:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


@pytest.fixture
def farm_servers(postgres_database):
    """A database of its own and a Redis key prefix of its own (keys deleted afterwards)."""
    client = _redis()
    prefix = f"pbtest-{uuid.uuid4().hex[:12]}"
    try:
        yield FarmServers(postgres_database, REDIS_URL, prefix)
    finally:
        keys = list(client.scan_iter(match=f"{prefix}*", count=1000))
        if keys:
            client.delete(*keys)
        client.close()
