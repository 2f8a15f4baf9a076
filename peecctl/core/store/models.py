"""The tables of runs.db as SQLAlchemy 2.x ORM classes (the schema at the newest migration).

Any change here needs a new revision in ``migrations/versions/``; a test checks that the
migrations and these classes describe the same schema.

Times are naive UTC ``DateTime`` columns (both SQLite and PostgreSQL store them as given);
list-like per-episode fields are JSON; per-step sigma series are little-endian float32 bytes
(4 bytes a step, a fifth of their JSON size), decoded to NumPy arrays by :class:`Store`.
"""

from __future__ import annotations

import enum
from datetime import datetime

import sqlalchemy as sa
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Named constraints, so that Alembic's batch mode on SQLite can find and alter them.
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

# An integer primary key that is SQLite's rowid (autoincrementing) and a BIGINT elsewhere.
BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
# JSON whose Python None is SQL NULL (not the JSON text 'null').
Json = sa.JSON(none_as_null=True)


class RunStatus(str, enum.Enum):
    """Where a run is in its life: RUNNING, then exactly one of FINISHED, FAILED, KILLED."""

    RUNNING = "RUNNING"
    FINISHED = "FINISHED"
    FAILED = "FAILED"
    KILLED = "KILLED"

    def __str__(self) -> str:
        return self.value


RUN_STATUSES = tuple(s.value for s in RunStatus)


class Base(DeclarativeBase):
    metadata = sa.MetaData(naming_convention=NAMING_CONVENTION)


class Experiment(Base):
    """A named group of runs (e.g. "table2", "ablation-lstm"); soft-deleted, never dropped."""

    __tablename__ = "experiments"

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(sa.DateTime())
    deleted: Mapped[bool] = mapped_column(sa.Boolean(), default=False, server_default=sa.false())


class Run(Base):
    """One training (or evaluation-only) run: what was run, where, by which code, and how it ended."""

    __tablename__ = "runs"
    __table_args__ = (
        sa.CheckConstraint(
            "status IN ('RUNNING', 'FINISHED', 'FAILED', 'KILLED')", name="status_known"
        ),
    )

    id: Mapped[str] = mapped_column(sa.String(32), primary_key=True)
    name: Mapped[str] = mapped_column(sa.String(200), index=True)
    experiment_id: Mapped[int] = mapped_column(
        sa.ForeignKey("experiments.id", ondelete="RESTRICT"), index=True
    )
    method: Mapped[str] = mapped_column(sa.String(100), index=True)
    status: Mapped[str] = mapped_column(sa.String(16), index=True)
    config: Mapped[dict] = mapped_column(Json)  # the resolved config, nested (config.to_dict)
    config_hash: Mapped[str | None] = mapped_column(sa.String(64), index=True)
    # config.CONFIG_SCHEMA when the run was stored; NULL: stored before configs had a schema
    config_schema: Mapped[int | None] = mapped_column(sa.Integer())
    seed: Mapped[int | None] = mapped_column(sa.BigInteger())
    device: Mapped[str | None] = mapped_column(sa.String(100))
    git_commit: Mapped[str | None] = mapped_column(sa.String(40))
    git_dirty: Mapped[bool | None] = mapped_column(sa.Boolean())
    host: Mapped[str | None] = mapped_column(sa.String(255))
    pid: Mapped[int | None] = mapped_column(sa.Integer())
    python_version: Mapped[str | None] = mapped_column(sa.String(50))
    torch_version: Mapped[str | None] = mapped_column(sa.String(50))
    numpy_version: Mapped[str | None] = mapped_column(sa.String(50))
    command: Mapped[str | None] = mapped_column(sa.Text())
    created_at: Mapped[datetime] = mapped_column(sa.DateTime())
    started_at: Mapped[datetime | None] = mapped_column(sa.DateTime())
    ended_at: Mapped[datetime | None] = mapped_column(sa.DateTime())
    heartbeat_at: Mapped[datetime | None] = mapped_column(sa.DateTime())
    retry_of: Mapped[str | None] = mapped_column(sa.ForeignKey("runs.id", ondelete="SET NULL"))
    error: Mapped[str | None] = mapped_column(sa.Text())
    deleted: Mapped[bool] = mapped_column(sa.Boolean(), default=False, server_default=sa.false())


class Param(Base):
    """The flattened config of a run, one row per dotted key, so runs filter and group by any setting.

    ``value`` is the JSON text of the value (``30.0``, ``"lstm"``, ``[25.0, 100.0]``), so equal
    settings compare equal as strings on every backend; ``value_num`` repeats numbers as floats
    for range queries.
    """

    __tablename__ = "params"
    __table_args__ = (sa.Index("ix_params_key_value", "key", "value"),)

    run_id: Mapped[str] = mapped_column(sa.ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    key: Mapped[str] = mapped_column(sa.String(255), primary_key=True)
    value: Mapped[str] = mapped_column(sa.Text())
    value_num: Mapped[float | None] = mapped_column(sa.Float())


class Metric(Base):
    """One point of a training or validation curve: ``key`` at training ``step`` (and episode)."""

    __tablename__ = "metrics"
    __table_args__ = (sa.Index("ix_metrics_run_id_key_step", "run_id", "key", "step"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    run_id: Mapped[str] = mapped_column(sa.ForeignKey("runs.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(sa.String(255))
    step: Mapped[int] = mapped_column(sa.BigInteger())
    episode: Mapped[int | None] = mapped_column(sa.BigInteger())
    value: Mapped[float | None] = mapped_column(sa.Float())  # NaN is stored as NULL
    wall_time: Mapped[float] = mapped_column(sa.Float())  # seconds since the Unix epoch


class Episode(Base):
    """One evaluation episode of a run: its parameters, outcome, queries, payoffs and costs.

    ``eval_set`` names the episode set (e.g. "heldout-500", "validation"); ``episode_index``
    is the episode's position in it, so two runs' episode ``i`` share a seed and compare pairwise.
    """

    __tablename__ = "episodes"
    __table_args__ = (sa.UniqueConstraint("run_id", "eval_set", "episode_index"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    run_id: Mapped[str] = mapped_column(sa.ForeignKey("runs.id", ondelete="CASCADE"))
    eval_set: Mapped[str] = mapped_column(sa.String(100))
    episode_index: Mapped[int] = mapped_column(sa.Integer())
    seed: Mapped[int | None] = mapped_column(sa.BigInteger())
    shooting_radius: Mapped[float | None] = mapped_column(sa.Float())  # r_sh (m)
    speed_ratio: Mapped[float | None] = mapped_column(sa.Float())  # rho = v_e / v_p
    outcome: Mapped[str] = mapped_column(sa.String(16))  # capture | shot | timeout
    length: Mapped[int | None] = mapped_column(sa.Integer())  # T_f (steps)
    queries: Mapped[int | None] = mapped_column(sa.Integer())  # N_Q
    query_steps: Mapped[list | None] = mapped_column(Json)  # steps at which the pursuer queried
    query_distances: Mapped[list | None] = mapped_column(Json)  # pursuer-evader distance (m) at each
    pursuer_payoff: Mapped[float | None] = mapped_column(sa.Float())  # P_p
    evader_payoff: Mapped[float | None] = mapped_column(sa.Float())
    steering_cost_pursuer: Mapped[float | None] = mapped_column(sa.Float())  # per-step mean |u|/U
    steering_cost_evader: Mapped[float | None] = mapped_column(sa.Float())
    # Added in revision 0002:
    sigma_pursuer: Mapped[bytes | None] = mapped_column(sa.LargeBinary())  # per-step sigma (m), float32
    sigma_evader: Mapped[bytes | None] = mapped_column(sa.LargeBinary())
    extra: Mapped[dict | None] = mapped_column(Json)  # anything later analyses need, JSON


class Artifact(Base):
    """A file a run wrote (a checkpoint, a figure), relative to the artifacts folder, with its hash."""

    __tablename__ = "artifacts"
    __table_args__ = (sa.UniqueConstraint("run_id", "path"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    run_id: Mapped[str] = mapped_column(sa.ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(sa.String(50))
    path: Mapped[str] = mapped_column(sa.String(1000))  # POSIX, relative to the artifacts folder
    sha256: Mapped[str] = mapped_column(sa.String(64))
    size: Mapped[int] = mapped_column(sa.BigInteger())
    step: Mapped[int | None] = mapped_column(sa.BigInteger())
    created_at: Mapped[datetime] = mapped_column(sa.DateTime())
