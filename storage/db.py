"""Engines, sessions and migrations.

SQLite (the one-station default) runs in WAL mode with foreign keys on and a busy timeout, so
several operator sessions and a training worker can share it; any other SQLAlchemy URL
(PostgreSQL for a line of stations) is used as given. The schema is always brought to the newest
Alembic revision, never created behind Alembic's back.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
BUSY_TIMEOUT_MS = 15_000


def default_url(data_dir: str | Path) -> str:
    """The embedded database of a data dir: ``sqlite:///<data-dir>/vitatouch.db``."""
    return f"sqlite:///{Path(data_dir) / 'vitatouch.db'}"


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout on every connection."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if db and db != ":memory:":
            Path(db).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": BUSY_TIMEOUT_MS / 1000})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:
            # pysqlite would emit its own deferred BEGIN before the first write; switch that off
            # so the BEGIN below is the only one (SQLAlchemy's documented recipe).
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
            if db and db != ":memory:":
                cur.execute("PRAGMA journal_mode=WAL")
                # FULL: every commit is fsynced before it is acknowledged, so a correction the
                # operator saw saved survives a pulled plug, not just a crashed process.
                cur.execute("PRAGMA synchronous=FULL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn) -> None:
            # A writing transaction takes the write lock when it starts, not halfway through:
            # in WAL mode a read-then-write transaction whose snapshot went stale fails with
            # "database is locked" at once, without waiting for the busy timeout. Read-only
            # transactions (Store.session(write=False)) begin deferred: they take no lock, so
            # they neither wait for writers nor hold them up.
            if conn.get_execution_options().get("vitatouch_read_only"):
                conn.exec_driver_sql("BEGIN")
            else:
                conn.exec_driver_sql("BEGIN IMMEDIATE")

        return engine
    return create_engine(url, pool_pre_ping=True)


def _alembic_config(connection=None):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to ``revision`` (default: the newest)."""
    from alembic import command

    with engine.begin() as conn:
        command.upgrade(_alembic_config(conn), revision)


def downgrade(engine: Engine, revision: str) -> None:
    """Take the schema back to ``revision`` ("base": empty)."""
    from alembic import command

    with engine.begin() as conn:
        command.downgrade(_alembic_config(conn), revision)


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
