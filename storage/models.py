"""The inspection store's schema: SQLAlchemy 2.0 typed ORM.

Nothing an operator does is overwritten. Turns keep the model's answer; corrections and labels are
append-only rows (who, when, what, why), and the current value of anything is the newest row of
its history. Label sets and their classes are data: a new defect class is a row, not code.
Images live in the content-addressed blob store; the database refers to them by sha256.
"""

from __future__ import annotations

import datetime as dt
import enum
from typing import ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator):
    """Timestamps in UTC, aware on the way out on every backend (SQLite keeps no time zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the store; use an aware (UTC) datetime")
        return value.astimezone(dt.UTC)

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    type_annotation_map: ClassVar = {dt.datetime: UTCDateTime(), dict: JSON, list: JSON}


class Role(enum.StrEnum):
    operator = "operator"
    engineer = "engineer"


class Source(enum.StrEnum):
    capture = "capture"
    upload = "upload"
    import_ = "import"


class LabelSource(enum.StrEnum):
    operator = "operator"
    model = "model"
    import_ = "import"


class RunStatus(enum.StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


def _enum(cls: type[enum.Enum], name: str) -> Enum:
    # Store the values (what humans and other tools read), as a VARCHAR with a CHECK constraint
    # (so raw SQL cannot write a value the ORM cannot read back); adding a member later is a
    # plain batch migration on SQLite and PostgreSQL alike.
    return Enum(cls, name=name, native_enum=False, values_callable=lambda e: [m.value for m in e],
                validate_strings=True, length=16, create_constraint=True)


class Operator(Base):
    __tablename__ = "operators"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(80), unique=True)
    role: Mapped[Role] = mapped_column(_enum(Role, "role"), default=Role.operator)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Station(Base):
    __tablename__ = "stations"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(80), unique=True)
    location: Mapped[str | None] = mapped_column(String(200))


class Sensor(Base):
    __tablename__ = "sensors"

    id: Mapped[int] = mapped_column(primary_key=True)
    station_id: Mapped[int | None] = mapped_column(ForeignKey("stations.id"))
    name: Mapped[str] = mapped_column(String(80), unique=True)
    kind: Mapped[str] = mapped_column(String(40))  # gelsight_mini, digit, custom, rgb_camera
    mm_per_px: Mapped[float | None] = mapped_column(Float)
    calibration_sha: Mapped[str | None] = mapped_column(ForeignKey("blobs.sha256"))
    spec: Mapped[dict | None] = mapped_column(JSON)


class Part(Base):
    __tablename__ = "parts"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    description: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Blob(Base):
    """An image (or file) stored once under ``blobs/ab/cdef...`` by its sha256."""

    __tablename__ = "blobs"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(BigInteger)
    format: Mapped[str] = mapped_column(String(16))  # png, jpeg, ..., clip-video, clip-frames or "bin"
    width: Mapped[int | None] = mapped_column(Integer)
    height: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Sample(Base):
    """One captured pair: RGB and/or tactile image, optional tactile background and press clip."""

    __tablename__ = "samples"
    __table_args__ = (
        Index("ix_samples_part_created", "part_id", "created_at", "id"),
        Index("ix_samples_operator_created", "operator_id", "created_at", "id"),
        Index("ix_samples_created", "created_at", "id"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    # Natural key of the content (hash of the image hashes and the part): makes imports
    # idempotent; NULL for live captures, which may legitimately repeat.
    content_key: Mapped[str | None] = mapped_column(String(64), unique=True)
    rgb_sha: Mapped[str | None] = mapped_column(ForeignKey("blobs.sha256"))
    tactile_sha: Mapped[str | None] = mapped_column(ForeignKey("blobs.sha256"))
    background_sha: Mapped[str | None] = mapped_column(ForeignKey("blobs.sha256"))
    # The press the tactile image is the contact frame of (a video, or the station's container
    # of frame files), its frame count and frame rate; NULL: one frame, no clip.
    tactile_clip_sha: Mapped[str | None] = mapped_column(ForeignKey("blobs.sha256"))
    clip_frames: Mapped[int | None] = mapped_column(Integer)
    clip_fps: Mapped[float | None] = mapped_column(Float)
    part_id: Mapped[int | None] = mapped_column(ForeignKey("parts.id"))
    sensor_id: Mapped[int | None] = mapped_column(ForeignKey("sensors.id"))
    operator_id: Mapped[int | None] = mapped_column(ForeignKey("operators.id"))
    source: Mapped[Source] = mapped_column(_enum(Source, "sample_source"))
    origin: Mapped[str | None] = mapped_column(String(500))  # import file and line, or device
    notes: Mapped[str | None] = mapped_column(Text)
    meta: Mapped[dict | None] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    part: Mapped[Part | None] = relationship()
    operator: Mapped[Operator | None] = relationship()


class Conversation(Base):
    __tablename__ = "conversations"

    id: Mapped[int] = mapped_column(primary_key=True)
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id"), index=True)
    operator_id: Mapped[int | None] = mapped_column(ForeignKey("operators.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    turns: Mapped[list[Turn]] = relationship(back_populates="conversation",
                                             order_by="Turn.id")


class Turn(Base):
    """One question and the model's answer, as the model gave it (never edited)."""

    __tablename__ = "turns"
    __table_args__ = (Index("ix_turns_review", "review_score", "id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    conversation_id: Mapped[int] = mapped_column(ForeignKey("conversations.id"), index=True)
    question: Mapped[str] = mapped_column(Text)
    answer: Mapped[str] = mapped_column(Text)
    task: Mapped[str] = mapped_column(String(16))  # hardness|roughness|material|defect|other
    label: Mapped[str | None] = mapped_column(String(120))
    confidence: Mapped[float | None] = mapped_column(Float)
    latency_ms: Mapped[float | None] = mapped_column(Float)
    model_id: Mapped[str | None] = mapped_column(String(120))
    adapter_id: Mapped[str | None] = mapped_column(String(120))
    feedback: Mapped[int | None] = mapped_column(Integer)  # +1 like, -1 dislike, newest wins
    # Whether the pair was like what the answering model learnt (vitatouch.familiarity); NULL:
    # not judged.
    familiar: Mapped[bool | None] = mapped_column(Boolean)
    # Review order, kept up to date so the queue is one index scan: the confidence, minus 4 when
    # the pair was unfamiliar, minus 2 when disliked; liked: 2 plus the confidence, 10 once
    # corrected (both out of the queue).
    review_score: Mapped[float] = mapped_column(Float, default=0.5)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    conversation: Mapped[Conversation] = relationship(back_populates="turns")
    corrections: Mapped[list[Correction]] = relationship(order_by="Correction.id")


class Correction(Base):
    """An operator's correction of a turn's answer: append-only."""

    __tablename__ = "corrections"

    id: Mapped[int] = mapped_column(primary_key=True)
    turn_id: Mapped[int] = mapped_column(ForeignKey("turns.id"), index=True)
    operator_id: Mapped[int] = mapped_column(ForeignKey("operators.id"))
    old_answer: Mapped[str] = mapped_column(Text)
    new_answer: Mapped[str] = mapped_column(Text)
    new_label: Mapped[str | None] = mapped_column(String(120))
    reason: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    operator: Mapped[Operator] = relationship()


class LabelSet(Base):
    """A closed set of classes: hardness, roughness, defect, defect_v2..."""

    __tablename__ = "label_sets"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(80), unique=True)
    description: Mapped[str | None] = mapped_column(Text)
    # Free text (the material descriptors) rather than a closed set of classes.
    open_vocabulary: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    classes: Mapped[list[LabelClass]] = relationship(order_by="LabelClass.id",
                                                     back_populates="label_set")


class LabelClass(Base):
    __tablename__ = "label_classes"
    __table_args__ = (UniqueConstraint("label_set_id", "name"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    label_set_id: Mapped[int] = mapped_column(ForeignKey("label_sets.id"))
    name: Mapped[str] = mapped_column(String(120))
    description: Mapped[str | None] = mapped_column(Text)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("operators.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    label_set: Mapped[LabelSet] = relationship(back_populates="classes")


class Label(Base):
    """A sample's value in a label set, as of ``created_at``; append-only history."""

    __tablename__ = "labels"
    __table_args__ = (Index("ix_labels_sample_set", "sample_id", "label_set_id", "id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id"))
    label_set_id: Mapped[int] = mapped_column(ForeignKey("label_sets.id"))
    value: Mapped[str | None] = mapped_column(String(500))  # None: the label was withdrawn
    source: Mapped[LabelSource] = mapped_column(_enum(LabelSource, "label_source"))
    operator_id: Mapped[int | None] = mapped_column(ForeignKey("operators.id"))
    turn_id: Mapped[int | None] = mapped_column(ForeignKey("turns.id"))
    reason: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class CurrentLabel(Base):
    """The newest value of each (sample, label set): derived from ``labels``, kept in step by the
    store in the same transaction, so filters and counts are index lookups instead of a
    newest-row search through the whole history."""

    __tablename__ = "current_labels"
    __table_args__ = (Index("ix_current_labels_set_value", "label_set_id", "value", "sample_id"),)

    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id"), primary_key=True)
    label_set_id: Mapped[int] = mapped_column(ForeignKey("label_sets.id"), primary_key=True)
    value: Mapped[str | None] = mapped_column(String(500))  # None: withdrawn
    label_id: Mapped[int] = mapped_column(ForeignKey("labels.id"))


class AdaptationRun(Base):
    __tablename__ = "adaptation_runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    label_set_id: Mapped[int] = mapped_column(ForeignKey("label_sets.id"))
    status: Mapped[RunStatus] = mapped_column(_enum(RunStatus, "run_status"),
                                              default=RunStatus.queued, index=True)
    base_model: Mapped[str] = mapped_column(String(120))
    hyperparameters: Mapped[dict] = mapped_column(JSON, default=dict)
    progress: Mapped[dict] = mapped_column(JSON, default=dict)  # step, total, loss, eta_s
    metrics_before: Mapped[dict | None] = mapped_column(JSON)
    metrics_after: Mapped[dict | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    requested_by: Mapped[int | None] = mapped_column(ForeignKey("operators.id"))
    worker_pid: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column()
    finished_at: Mapped[dt.datetime | None] = mapped_column()

    samples: Mapped[list[RunSample]] = relationship(order_by="RunSample.sample_id")


class RunSample(Base):
    """The immutable snapshot of what a run trained and validated on."""

    __tablename__ = "run_samples"

    run_id: Mapped[int] = mapped_column(ForeignKey("adaptation_runs.id"), primary_key=True)
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id"), primary_key=True)
    split: Mapped[str] = mapped_column(String(8))  # train | val | test
    label: Mapped[str] = mapped_column(String(500))  # the value used, frozen at snapshot time


class Adapter(Base):
    __tablename__ = "adapters"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("adaptation_runs.id"), unique=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    base_model: Mapped[str] = mapped_column(String(120))
    path: Mapped[str] = mapped_column(String(500))  # relative to the data dir
    sha256: Mapped[str] = mapped_column(String(64))  # of the adapter folder's contents
    metrics: Mapped[dict | None] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Activation(Base):
    """Which adapter is active for a base model, as an append-only log (None: no adapter)."""

    __tablename__ = "activations"

    id: Mapped[int] = mapped_column(primary_key=True)
    base_model: Mapped[str] = mapped_column(String(120), index=True)
    adapter_id: Mapped[int | None] = mapped_column(ForeignKey("adapters.id"))
    operator_id: Mapped[int | None] = mapped_column(ForeignKey("operators.id"))
    reason: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class LoginBackoff(Base):
    """A login back-off that began: too many failed logins for a user name, or from a client
    address, so the next try waits ``seconds`` (append-only; the audit history shows them).
    The name is the one tried, known to the auth file or not."""

    __tablename__ = "login_backoffs"

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(200))
    address: Mapped[str] = mapped_column(String(64))
    backed_off: Mapped[str] = mapped_column(String(16))  # "user" or "address"
    failures: Mapped[int] = mapped_column(Integer)
    seconds: Mapped[float] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)


class RobotRequest(Base):
    """A robot cell's ``/inspect``: the sample it stored and the reply it was given. Under the
    client's key (its part and attempt id, unique per user) a retry gets the first reply and
    stores nothing new; without one (``client_key`` NULL) the row lets a repeat of the same
    images be answered alike. Written with the sample, in its transaction; ``reply`` once
    answered (NULL: the station died in between, and the reply is made again from the sample)."""

    __tablename__ = "robot_requests"
    __table_args__ = (UniqueConstraint("operator", "client_key", name="uq_robot_requests_key"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    operator: Mapped[str] = mapped_column(String(80))
    client_key: Mapped[str | None] = mapped_column(String(200))
    sample_id: Mapped[int] = mapped_column(ForeignKey("samples.id"), index=True)
    reply: Mapped[dict | None] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
