"""The store's service API: what ``app`` and ``finetune`` call. No SQL leaves this module.

A :class:`Store` owns an engine, a session factory and the blob store of one data dir. Every
public method is one short transaction; values handed back are plain dataclasses, not ORM
objects, so callers never hold a session.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import os
from collections.abc import Collection, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import func, insert, select, update
from sqlalchemy.exc import DatabaseError, DataError, IntegrityError, OperationalError
from sqlalchemy.orm import Session, joinedload, selectinload

from storage.blobs import BlobInfo, BlobStore, inspect_clip, inspect_image
from storage.db import default_url, make_engine, session_factory, upgrade
from storage.errors import NotFound, StorageError
from storage.models import (
    Activation,
    AdaptationRun,
    Adapter,
    Blob,
    Conversation,
    Correction,
    CurrentLabel,
    Label,
    LabelClass,
    LabelSet,
    LabelSource,
    LoginBackoff,
    Operator,
    Part,
    RobotRequest,
    Role,
    RunSample,
    RunStatus,
    Sample,
    Sensor,
    Source,
    Turn,
    utcnow,
)

#: Review-queue priority offsets: disliked answers come first, liked and corrected ones leave.
_DISLIKED, _LIKED, _RESOLVED, _UNFAMILIAR = -2.0, 2.0, 10.0, -4.0


def _review_score(confidence: float | None, familiar: bool | None, liked: bool | None) -> float:
    """A turn's place in the review queue (lowest first): answers about unfamiliar pairs first,
    disliked ones next, then by confidence; a liked answer leaves the queue."""
    base = confidence if confidence is not None else 0.5
    if liked:
        return _LIKED + base
    return base + (_UNFAMILIAR if familiar is False else 0.0) + (_DISLIKED if liked is False else 0.0)
#: Below this many matching samples a part/operator filter drives the review-queue query.
_SELECTIVE = 5000
#: Allowed run status changes: a finished run stays finished (a late "succeeded" from a worker
#: must not overwrite an operator's "cancelled").
_TRANSITIONS = {
    RunStatus.queued: {RunStatus.running, RunStatus.cancelled, RunStatus.failed},
    RunStatus.running: {RunStatus.succeeded, RunStatus.failed, RunStatus.cancelled},
    RunStatus.succeeded: set(), RunStatus.failed: set(), RunStatus.cancelled: set(),
}


# --------------------------------------------------------------------------------------------
# Values handed to callers


@dataclass(frozen=True)
class SampleView:
    id: int
    rgb_sha: str | None
    tactile_sha: str | None
    background_sha: str | None
    part: str | None
    operator: str | None
    source: str
    origin: str | None
    notes: str | None
    created_at: dt.datetime
    labels: dict[str, str] = field(default_factory=dict)
    meta: dict | None = None
    # The press clip the tactile image is the contact frame of: {"frames", "fps", "format"
    # ("video" or "frames"), "width", "height", "sha256"}; None: one frame, no clip.
    clip: dict | None = None


@dataclass(frozen=True)
class LabelEvent:
    value: str | None
    source: str
    operator: str | None
    reason: str | None
    turn_id: int | None
    created_at: dt.datetime


@dataclass(frozen=True)
class AuditEvent:
    """One change an operator or engineer made, for the audit history."""

    when: dt.datetime
    operator: str | None
    action: str  # label | correction | new class | adaptation | activation | login back-off
    target: str  # what it changed: "sample 12 / defect", "turn 40", "adapter 3" ...
    detail: str
    reason: str | None


@dataclass(frozen=True)
class LabelSetView:
    name: str
    description: str | None
    open_vocabulary: bool
    classes: tuple[str, ...]


@dataclass(frozen=True)
class TurnView:
    id: int
    conversation_id: int
    sample_id: int
    question: str
    answer: str  # the current answer: the newest correction, else the model's
    model_answer: str
    task: str
    label: str | None
    confidence: float | None
    feedback: int | None
    corrected: bool
    model_id: str | None
    adapter_id: str | None
    created_at: dt.datetime
    familiar: bool | None = None  # the pair was like what the model learnt (None: not judged)


@dataclass(frozen=True)
class CorrectionView:
    id: int
    turn_id: int
    operator: str
    old_answer: str
    new_answer: str
    new_label: str | None
    reason: str | None
    created_at: dt.datetime


@dataclass(frozen=True)
class Page:
    items: list
    total: int
    page: int
    per_page: int


@dataclass(frozen=True)
class SampleFilter:
    """Filters shared by the sample browser and the review queue (all optional)."""

    part: str | None = None
    operator: str | None = None
    label_set: str | None = None  # samples with a current label in this set
    label_value: str | None = None  # ... equal to this value
    since: dt.datetime | None = None
    until: dt.datetime | None = None


@dataclass(frozen=True)
class RunView:
    id: int
    label_set: str
    status: str
    base_model: str
    hyperparameters: dict
    progress: dict
    metrics_before: dict | None
    metrics_after: dict | None
    error: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    adapter_id: int | None
    samples: tuple[tuple[int, str, str], ...] = ()  # (sample id, split, label)


@dataclass(frozen=True)
class AdapterView:
    id: int
    name: str
    base_model: str
    path: str
    sha256: str
    run_id: int | None
    metrics: dict | None
    created_at: dt.datetime


def _of_station(run, station: str | None) -> bool:
    """Whether a run belongs to ``station`` (any run when None; a run that names no station,
    queued before stations were recorded, belongs to every one)."""
    if station is None:
        return True
    named = (run.hyperparameters or {}).get("station")
    return named is None or named == station


def content_key(rgb: str | None, tactile: str | None, background: str | None,
                part: str | None, clip: str | None = None) -> str:
    """Identity of a sample's content: the same images (and press clip) of the same part are
    the same sample. Without a clip the key is what it was before clips, so keys stored then
    still find their samples."""
    fields = (rgb, tactile, background, part) + ((clip,) if clip else ())
    return hashlib.sha256("|".join(x or "" for x in fields).encode()).hexdigest()


def _clip_info(sample: Sample, blob: Blob | None) -> dict | None:
    """What the store tells of a sample's press clip (None: it has none)."""
    if sample.tactile_clip_sha is None:
        return None
    fmt = blob.format if blob is not None else ""
    return {"frames": sample.clip_frames, "fps": sample.clip_fps,
            "format": fmt.removeprefix("clip-") or None,
            "width": blob.width if blob is not None else None,
            "height": blob.height if blob is not None else None,
            "sha256": sample.tactile_clip_sha}


#: What the audit history lists, by kind of change (:meth:`Store.audit`).
AUDIT_ACTIONS = ("label", "correction", "new class", "adaptation", "activation",
                 "login back-off")


class Store:
    """The inspection store of one data dir.

    Args:
        data_dir: holds ``vitatouch.db`` (the SQLite default), ``blobs/`` and ``adapters/``.
        url: any SQLAlchemy URL (PostgreSQL for several stations); default: SQLite in data_dir.
        migrate: bring the schema to the newest revision on open.
    """

    def __init__(self, data_dir: str | os.PathLike = "data", url: str | None = None, *,
                 migrate: bool = True) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.url = url or default_url(self.data_dir)
        self.engine = make_engine(self.url)
        if migrate:
            try:
                upgrade(self.engine)
            except (OperationalError, DatabaseError) as exc:
                self.engine.dispose()
                reason = " ".join(str(exc.orig).split())  # drivers add hints on extra lines
                raise StorageError(f"cannot open the database {self._safe_url()}: "
                                   f"{reason}") from None
        self.blobs = BlobStore(self.data_dir / "blobs")
        self._sessions = session_factory(self.engine)
        if migrate:
            self.optimize()

    def _safe_url(self) -> str:
        from sqlalchemy.engine import make_url

        return make_url(self.url).render_as_string(hide_password=True)

    def optimize(self) -> None:
        """Refresh the query planner's statistics where they went stale.

        SQLite chooses between the review-queue index and the per-operator index by them (4x
        apart at 100,000 samples); its advice is to run this on open and before closing. Cheap
        when nothing changed. PostgreSQL's autovacuum does the same by itself.
        """
        if self.engine.dialect.name == "sqlite":
            try:
                with self.engine.begin() as conn:
                    # A bounded ANALYZE: each index is sampled, not read whole (milliseconds
                    # at 100,000 samples). PRAGMA optimize alone skips tables this connection
                    # has not queried, which at start-up is all of them.
                    conn.exec_driver_sql("PRAGMA analysis_limit=1000")
                    conn.exec_driver_sql("ANALYZE")
            except OperationalError:
                pass  # busy: the next open or close will do it

    def close(self) -> None:
        self.optimize()
        self.engine.dispose()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextmanager
    def session(self, *, write: bool = True):
        """One transaction: committed on success, rolled back on any error.

        ``write=False`` marks a read-only transaction: on SQLite it starts deferred, so it takes
        no write lock and neither blocks writers nor waits for them (WAL).
        """
        s = self._sessions()
        if not write:
            s.connection(execution_options={"vitatouch_read_only": True})
        try:
            yield s
            s.commit()
        except (IntegrityError, DataError) as exc:
            s.rollback()
            raise StorageError(f"the store refused the change: {_one_line(exc.orig)}") from None
        except OperationalError as exc:
            s.rollback()
            if "locked" in str(exc.orig).lower():
                raise StorageError("the database is busy (locked by another writer); "
                                   "try again") from None
            if "disk" in str(exc.orig).lower() or "full" in str(exc.orig).lower():
                raise StorageError("the disk is full: nothing was saved") from None
            raise
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    # ---------------------------------------------------------------- people, parts, sensors

    def ensure_operator(self, name: str, role: str | None = None) -> int:
        """The operator's id, creating the operator on first use."""
        name = _clean_name(name, "operator name", max_len=80)
        role_ = _enum_value(Role, role or "operator", "role")
        with self.session() as s:
            op_id = self._operator_id(s, name, role_)
            if role is not None:
                s.execute(update(Operator).where(Operator.id == op_id).values(role=role_))
            return op_id

    def _operator_id(self, s: Session, name: str | None, role: Role = Role.operator
                     ) -> int | None:
        if name is None:
            return None
        name = _clean_name(name, "operator name", max_len=80)
        return _get_or_create(s, Operator, Operator.name, name,
                              {"name": name, "role": role, "created_at": utcnow()})

    def _part_id(self, s: Session, name: str | None) -> int | None:
        if not name:
            return None
        name = _clean_name(name, "part id")
        return _get_or_create(s, Part, Part.name, name, {"name": name, "created_at": utcnow()})

    def ensure_sensor(self, name: str, kind: str, mm_per_px: float | None = None,
                      spec: dict | None = None) -> int:
        with self.session() as s:
            sensor = s.scalar(select(Sensor).where(Sensor.name == name))
            if sensor is None:
                sensor = Sensor(name=name, kind=kind, mm_per_px=mm_per_px, spec=spec)
                s.add(sensor)
                s.flush()
            return sensor.id

    # ---------------------------------------------------------------- blobs and samples

    def _inspect(self, data: bytes, what: str) -> BlobInfo:
        """Validate an image (decoding it), or recall a blob validated when first stored."""
        sha = hashlib.sha256(data).hexdigest()
        with self.session(write=False) as s:
            known = s.get(Blob, sha)
            if known is not None and self.blobs.exists(sha):
                return BlobInfo(sha, known.size, known.format, known.width, known.height)
        return inspect_image(data, what=what, sha256=sha)

    def add_sample(self, **kwargs) -> tuple[int, bool]:
        """Store a pair and return (id, created); the arguments of :meth:`add_labelled_sample`."""
        sample_id, created, _ = self.add_labelled_sample(**kwargs)
        return sample_id, created

    def add_labelled_sample(self, *, rgb: bytes | None = None, tactile: bytes | None = None,
                            background: bytes | None = None, part: str | None = None,
                            source: str = "upload", operator: str | None = None,
                            sensor: str | None = None, origin: str | None = None,
                            notes: str | None = None, meta: dict | None = None,
                            dedupe: bool | None = None, labels: dict[str, str] | None = None,
                            label_source: str | None = None, label_reason: str | None = None,
                            robot_request: bool = False, client_key: str | None = None,
                            tactile_clip: bytes | None = None, clip_info: dict | None = None
                            ) -> tuple[int, bool, int]:
        """Store a pair (either image may be missing, not both) with its labels.

        Returns (id, created, labels written). With ``dedupe`` (the default for imports), a
        sample with the same images and part is found rather than added again. ``labels`` are
        written in the same transaction: the sample and its labels are stored together or not
        at all. A label an earlier import already recorded is not written again, so a re-import
        never undoes an operator's correction. With ``robot_request``, a robot cell's request
        row (:meth:`robot_request`, under ``client_key`` if given) is written in the same
        transaction: a sample the robot's retry could not find is never committed.

        ``tactile_clip``: the press the tactile image is the contact frame of (a video's bytes,
        or the station's container of frame files), with ``clip_info`` from the reader that
        decoded it (frames, fps, width, height). The store does not decode clips: it checks the
        container and the info (:func:`storage.blobs.inspect_clip`). A clip needs its tactile
        image (pass the reader's contact frame where the press came without one).
        """
        if rgb is None and tactile is None:
            raise StorageError("a sample needs an RGB image, a tactile image, or both")
        if tactile_clip is not None and tactile is None:
            raise StorageError("a tactile clip needs its tactile image (the clip's contact frame)")
        if tactile_clip is None and clip_info is not None:
            raise StorageError("clip info was given without a tactile clip")
        # Every argument is checked before any file is written: a refusal leaves nothing.
        source_ = _enum_value(Source, source, "source")
        label_source = label_source or ("import" if source_ is Source.import_ else "operator")
        _enum_value(LabelSource, label_source, "label source")
        part = _clean_name(part, "part id") if part else None
        if operator is not None:
            operator = _clean_name(operator, "operator name", max_len=80)
        dedupe = (source_ is Source.import_) if dedupe is None else dedupe
        if robot_request:
            if operator is None:
                raise StorageError("a robot request needs its operator")
            if client_key is not None:
                client_key = _clean_name(client_key, "client key", max_len=200)
        images = (("rgb", rgb, "RGB image"), ("tactile", tactile, "tactile image"),
                  ("background", background, "tactile background"))
        infos: dict[str, BlobInfo | None] = {
            key: self._inspect(data, what) if data is not None else None
            for key, data, what in images}
        if tactile_clip is not None:
            images += (("clip", tactile_clip, "tactile clip"),)
            infos["clip"] = inspect_clip(tactile_clip, clip_info, what="tactile clip")
        with self.session(write=False) as s:
            sensor_id = None
            if sensor:
                sensor_id = s.scalar(select(Sensor.id).where(Sensor.name == sensor))
                if sensor_id is None:
                    raise NotFound(f"unknown sensor {sensor!r}")
            for name in labels or {}:
                self._label_set(s, name)
        for key, data, _ in images:
            if data is not None:
                self.blobs.put(data, infos[key].sha256)
        sha = {k: (v.sha256 if v else None) for k, v in infos.items()}
        key = content_key(sha["rgb"], sha["tactile"], sha["background"], part,
                          sha.get("clip")) if dedupe else None
        with self.session() as s:
            for info in infos.values():
                if info is not None:
                    _insert_ignore(s, Blob, {"sha256": info.sha256, "size": info.size,
                                             "format": info.format, "width": info.width,
                                             "height": info.height, "created_at": utcnow()})
            values = {"content_key": key, "rgb_sha": sha["rgb"], "tactile_sha": sha["tactile"],
                      "background_sha": sha["background"], "tactile_clip_sha": sha.get("clip"),
                      "clip_frames": clip_info["frames"] if tactile_clip is not None else None,
                      "clip_fps": _clip_fps(clip_info) if tactile_clip is not None else None,
                      "part_id": self._part_id(s, part),
                      "sensor_id": sensor_id, "operator_id": self._operator_id(s, operator),
                      "source": source_, "origin": origin, "notes": notes, "meta": meta,
                      "created_at": utcnow()}
            if key is None:
                sample_id = s.execute(insert(Sample.__table__).values(**values)
                                      .returning(Sample.id)).scalar_one()
                created = True
            else:
                # Content seen before (or being added by another writer right now): one row.
                created = _insert_ignore(s, Sample, values, conflict=[Sample.content_key])
                sample_id = s.scalar(select(Sample.id).where(Sample.content_key == key))
            written = sum(self._set_label(s, sample_id, name, value, source=label_source,
                                          operator=operator, reason=label_reason,
                                          turn_id=None, skip_if_recorded=not created)
                          for name, value in (labels or {}).items())
            if robot_request and not _insert_ignore(
                    s, RobotRequest, {"operator": operator, "client_key": client_key,
                                      "sample_id": sample_id, "created_at": utcnow()},
                    conflict=[RobotRequest.operator, RobotRequest.client_key]):
                # The same key from a concurrent retry, committed first: this sample goes back
                # (its files are swept as orphans) and the caller answers with that one's.
                raise StorageError(f"client key {client_key!r} is being inspected already")
            return sample_id, created, written

    def robot_request(self, operator: str, client_key: str) -> tuple[int, dict | None] | None:
        """(sample id, reply or None) of the robot request ``operator`` sent under
        ``client_key``, or None if there is none."""
        with self.session(write=False) as s:
            row = s.scalar(select(RobotRequest).where(RobotRequest.operator == operator,
                                                      RobotRequest.client_key == client_key))
            return None if row is None else (row.sample_id, row.reply)

    def recent_robot_request(self, operator: str, *, rgb: str | None, tactile: str | None,
                             background: str | None, part: str | None,
                             since: dt.datetime) -> tuple[int, dict | None] | None:
        """(sample id, reply or None) of ``operator``'s newest robot request since ``since``
        whose sample has these images (by sha256) of this part, or None."""
        def same(column, value):
            return column.is_(None) if value is None else column == value

        with self.session(write=False) as s:
            q = (select(RobotRequest).join(Sample, Sample.id == RobotRequest.sample_id)
                 .outerjoin(Part, Part.id == Sample.part_id)
                 .where(RobotRequest.operator == operator, RobotRequest.created_at >= since,
                        same(Sample.rgb_sha, rgb), same(Sample.tactile_sha, tactile),
                        same(Sample.background_sha, background), same(Part.name, part))
                 .order_by(RobotRequest.id.desc()).limit(1))
            row = s.scalar(q)
            return None if row is None else (row.sample_id, row.reply)

    def save_robot_reply(self, sample_id: int, reply: dict) -> None:
        """Keep the reply a robot request's sample was given (for its retries)."""
        with self.session() as s:
            s.execute(update(RobotRequest).where(RobotRequest.sample_id == sample_id,
                                                 RobotRequest.reply.is_(None))
                      .values(reply=reply))

    def image(self, sha256: str, *, verify: bool = True) -> bytes:
        """A stored image's bytes (hash-checked by default)."""
        return self.blobs.read(sha256, verify=verify)

    def sample_clip(self, sample_id: int) -> tuple[bytes, dict] | None:
        """A sample's press clip: (its bytes, hash-checked, and {"frames", "fps", "format",
        "width", "height", "sha256"}), or None when the sample has no clip.

        Raises:
            NotFound: no such sample.
            IntegrityProblem: the clip's file is missing or does not match its hash.
        """
        with self.session(write=False) as s:
            sample = s.get(Sample, sample_id)
            if sample is None:
                raise NotFound(f"no sample {sample_id}")
            if sample.tactile_clip_sha is None:
                return None
            info = _clip_info(sample, s.get(Blob, sample.tactile_clip_sha))
        return self.blobs.read(info["sha256"], verify=True), info

    def get_sample(self, sample_id: int) -> SampleView:
        with self.session(write=False) as s:
            sample = s.get(Sample, sample_id)
            if sample is None:
                raise NotFound(f"no sample {sample_id}")
            return self._sample_view(s, sample, self._current_labels(s, [sample_id])
                                     .get(sample_id, {}))

    @staticmethod
    def _sample_view(s: Session, sample: Sample, labels: dict[str, str],
                     clip_blobs: dict[str, Blob] | None = None) -> SampleView:
        clip_sha = sample.tactile_clip_sha
        blob = None
        if clip_sha is not None:
            blob = clip_blobs.get(clip_sha) if clip_blobs is not None else s.get(Blob, clip_sha)
        return SampleView(sample.id, sample.rgb_sha, sample.tactile_sha, sample.background_sha,
                          sample.part.name if sample.part else None,
                          sample.operator.name if sample.operator else None,
                          sample.source.value, sample.origin, sample.notes, sample.created_at,
                          labels, sample.meta, _clip_info(sample, blob))

    def _filtered(self, s: Session, f: SampleFilter | None, *, for_count: bool = False,
                  by_sample_index: bool = True):
        """WHERE clauses on Sample for a filter.

        A page is fastest walking samples newest first and testing each (EXISTS); a count is
        fastest starting from the label index (IN). ``for_count`` picks the second form.
        ``by_sample_index=False`` keeps the planner off the per-part and per-operator indexes
        (``x + 0`` is not a column): the review queue must walk its own index in review order
        and stop after a page, not gather a whole operator's samples and sort them.
        """
        f = f or SampleFilter()
        for when in (f.since, f.until):
            if when is not None and when.tzinfo is None:
                raise StorageError("dates in a filter need a time zone (use UTC)")
        where = []
        part_col = Sample.part_id if by_sample_index else Sample.part_id + 0
        op_col = Sample.operator_id if by_sample_index else Sample.operator_id + 0
        if f.part:
            where.append(part_col == select(Part.id).where(Part.name == f.part)
                         .scalar_subquery())
        if f.operator:
            where.append(op_col == select(Operator.id)
                         .where(Operator.name == f.operator).scalar_subquery())
        if f.since:
            where.append(Sample.created_at >= f.since)
        if f.until:
            where.append(Sample.created_at < f.until)
        if f.label_set:
            ls_id = self._label_set(s, f.label_set).id
            # EXISTS (not IN): the planner then walks samples newest first and stops at a page,
            # instead of collecting every match and sorting it.
            value = CurrentLabel.value == f.label_value if f.label_value is not None \
                else CurrentLabel.value.is_not(None)
            labelled = select(CurrentLabel.sample_id).where(CurrentLabel.label_set_id == ls_id,
                                                            value)
            where.append(Sample.id.in_(labelled) if for_count else
                         labelled.where(CurrentLabel.sample_id == Sample.id).exists())
        return where

    def page_samples(self, f: SampleFilter | None = None, *, page: int = 1,
                     per_page: int = 50, count: bool = True) -> Page:
        """Samples newest first, ``per_page`` at a time, with their current labels."""
        if page < 1 or not 1 <= per_page <= 1000:
            raise StorageError("page must be >= 1 and per_page between 1 and 1000")
        with self.session(write=False) as s:
            where = self._filtered(s, f)
            q = (select(Sample).where(*where).order_by(Sample.created_at.desc(), Sample.id.desc())
                 .options(selectinload(Sample.part), selectinload(Sample.operator))
                 .limit(per_page).offset((page - 1) * per_page))
            samples = list(s.scalars(q))
            labels = self._current_labels(s, [x.id for x in samples])
            clips = {x.tactile_clip_sha for x in samples if x.tactile_clip_sha}
            clip_blobs = {b.sha256: b for b in s.scalars(
                select(Blob).where(Blob.sha256.in_(clips)))} if clips else {}
            total = s.scalar(select(func.count()).select_from(Sample).where(
                *self._filtered(s, f, for_count=True))) if count else -1
            return Page([self._sample_view(s, x, labels.get(x.id, {}), clip_blobs)
                         for x in samples], int(total), page, per_page)

    # ---------------------------------------------------------------- label sets and labels

    def _label_set(self, s: Session, name: str) -> LabelSet:
        ls = s.scalar(select(LabelSet).where(LabelSet.name == name))
        if ls is None:
            known = ", ".join(s.scalars(select(LabelSet.name).order_by(LabelSet.name))) or "none"
            raise NotFound(f"unknown label set {name!r} (known: {known})")
        return ls

    def create_label_set(self, name: str, classes: Iterable[str] = (), *,
                         description: str | None = None, open_vocabulary: bool = False,
                         operator: str | None = None, exist_ok: bool = False) -> LabelSetView:
        """A new label set (``defect_v2``...) with its first classes."""
        name = _clean_name(name, "label set name", max_len=80)
        classes = [_clean_name(c, "class name") for c in classes]
        with self.session() as s:
            created = _insert_ignore(s, LabelSet, {
                "name": name, "description": description, "open_vocabulary": open_vocabulary,
                "created_at": utcnow()}, conflict=[LabelSet.name])
            if not created and not exist_ok:
                raise StorageError(f"label set {name!r} already exists")
            ls = s.scalar(select(LabelSet).where(LabelSet.name == name))
            op_id = self._operator_id(s, operator)
            for c in dict.fromkeys(classes):
                _insert_ignore(s, LabelClass, {"label_set_id": ls.id, "name": c,
                                               "created_by": op_id, "created_at": utcnow()},
                               conflict=[LabelClass.label_set_id, LabelClass.name])
            s.expire(ls)
            return _label_set_view(ls)

    def add_class(self, label_set: str, name: str, *, description: str | None = None,
                  operator: str | None = None) -> LabelSetView:
        """Add a class (a new defect type) to a label set; no code changes needed."""
        name = _clean_name(name, "class name")
        with self.session() as s:
            ls = self._label_set(s, label_set)
            if any(c.name == name for c in ls.classes):
                raise StorageError(f"label set {label_set!r} already has class {name!r}")
            # "chatter MARK" beside "Chatter mark" is the same class in other letters.
            alike = next((c.name for c in ls.classes if c.name.casefold() == name.casefold()), None)
            if alike is not None:
                raise StorageError(f"label set {label_set!r} already has class {alike!r} (the same "
                                   "name in other letters): label with it, or choose another name")
            s.add(LabelClass(label_set_id=ls.id, name=name, description=description,
                             created_by=self._operator_id(s, operator)))
            s.flush()
            s.refresh(ls)
            return _label_set_view(ls)

    def label_sets(self) -> list[LabelSetView]:
        with self.session(write=False) as s:
            return [_label_set_view(ls) for ls in s.scalars(select(LabelSet).order_by(LabelSet.id))]

    def label_set(self, name: str) -> LabelSetView:
        with self.session(write=False) as s:
            return _label_set_view(self._label_set(s, name))

    def set_label(self, sample_id: int, label_set: str, value: str | None, *,
                  source: str = "operator", operator: str | None = None,
                  reason: str | None = None, turn_id: int | None = None) -> bool:
        """Record a sample's label (``None`` withdraws it). Returns False if it was already so.

        Raises:
            NotFound: no such sample or label set.
            StorageError: the value is not a class of a closed label set.
        """
        with self.session() as s:
            return self._set_label(s, sample_id, label_set, value, source=source,
                                   operator=operator, reason=reason, turn_id=turn_id)

    def _set_label(self, s: Session, sample_id: int, label_set: str, value: str | None, *,
                   source: str, operator: str | None, reason: str | None,
                   turn_id: int | None, skip_if_recorded: bool = False) -> bool:
        # Lock the sample (PostgreSQL; SQLite transactions are already serialised) so two
        # writers labelling it at once see each other's label, not both "no change yet".
        if s.get(Sample, sample_id, with_for_update=True) is None:
            raise NotFound(f"no sample {sample_id}")
        source_ = _enum_value(LabelSource, source, "label source")
        ls = self._label_set(s, label_set)
        if value is not None:
            value = value.strip()
            if not value:
                raise StorageError("a label cannot be empty (withdraw it instead)")
            classes = [c.name for c in ls.classes]
            if not ls.open_vocabulary and value not in classes:
                raise StorageError(f"unknown class {value!r} in label set {label_set!r} "
                                   f"(known: {', '.join(classes) or 'none'})")
        current = s.get(CurrentLabel, (sample_id, ls.id))
        if (current is not None and current.value == value) or (current is None and value is None):
            return False
        if skip_if_recorded and s.scalar(select(Label.id).where(
                Label.sample_id == sample_id, Label.label_set_id == ls.id,
                Label.value == value, Label.source == source_).limit(1)) is not None:
            return False  # recorded by an earlier import; someone has changed it since
        label = Label(sample_id=sample_id, label_set_id=ls.id, value=value,
                      source=source_, operator_id=self._operator_id(s, operator),
                      reason=reason, turn_id=turn_id)
        s.add(label)
        s.flush()
        _upsert_current(s, sample_id, ls.id, value, label.id)
        if current is not None:
            s.expire(current)  # the upsert changed the row behind the ORM's back
        return True

    def _current_labels(self, s: Session, sample_ids: Sequence[int]) -> dict[int, dict[str, str]]:
        if not sample_ids:
            return {}
        rows = s.execute(select(CurrentLabel.sample_id, LabelSet.name, CurrentLabel.value)
                         .join(LabelSet, LabelSet.id == CurrentLabel.label_set_id)
                         .where(CurrentLabel.sample_id.in_(list(sample_ids)),
                                CurrentLabel.value.is_not(None)))
        out: dict[int, dict[str, str]] = {}
        for sid, name, value in rows:
            out.setdefault(sid, {})[name] = value
        return out

    def current_labels(self, sample_id: int) -> dict[str, str]:
        with self.session(write=False) as s:
            return self._current_labels(s, [sample_id]).get(sample_id, {})

    def label_history(self, sample_id: int, label_set: str) -> list[LabelEvent]:
        """Every value the label has had, oldest first, with who and why."""
        with self.session(write=False) as s:
            ls = self._label_set(s, label_set)
            rows = s.execute(select(Label, Operator.name).outerjoin(
                Operator, Operator.id == Label.operator_id).where(
                Label.sample_id == sample_id, Label.label_set_id == ls.id).order_by(Label.id))
            return [LabelEvent(lab.value, lab.source.value, name, lab.reason, lab.turn_id,
                               lab.created_at) for lab, name in rows]

    def class_counts(self, label_set: str, *, classes: Sequence[str] | None = None
                     ) -> dict[str, int]:
        """How many samples currently carry each class (zero for classes nobody used yet)."""
        with self.session(write=False) as s:
            ls = self._label_set(s, label_set)
            rows = dict(s.execute(select(CurrentLabel.value, func.count())
                                  .where(CurrentLabel.label_set_id == ls.id,
                                         CurrentLabel.value.is_not(None))
                                  .group_by(CurrentLabel.value)).all())
            names = list(classes) if classes is not None else [c.name for c in ls.classes]
            out = {c: int(rows.get(c, 0)) for c in names}
            if ls.open_vocabulary and classes is None:
                out = {k: int(v) for k, v in rows.items()}
            return out

    def labelled_samples(self, label_set: str, classes: Sequence[str] | None = None
                         ) -> list[tuple[int, str | None, str]]:
        """(sample id, part, current value) of every sample labelled in the set."""
        with self.session(write=False) as s:
            ls = self._label_set(s, label_set)
            q = (select(CurrentLabel.sample_id, Part.name, CurrentLabel.value)
                 .join(Sample, Sample.id == CurrentLabel.sample_id)
                 .outerjoin(Part, Part.id == Sample.part_id)
                 .where(CurrentLabel.label_set_id == ls.id, CurrentLabel.value.is_not(None))
                 .order_by(CurrentLabel.sample_id))
            if classes is not None:
                q = q.where(CurrentLabel.value.in_(list(classes)))
            return [(sid, part, value) for sid, part, value in s.execute(q)]

    # ---------------------------------------------------------------- conversations and turns

    def start_conversation(self, sample_id: int, operator: str | None = None) -> int:
        with self.session() as s:
            if s.get(Sample, sample_id) is None:
                raise NotFound(f"no sample {sample_id}")
            conv = Conversation(sample_id=sample_id, operator_id=self._operator_id(s, operator))
            s.add(conv)
            s.flush()
            return conv.id

    def record_turn(self, conversation_id: int, *, question: str, answer: str, task: str,
                    label: str | None = None, confidence: float | None = None,
                    latency_ms: float | None = None, model_id: str | None = None,
                    adapter_id: str | None = None, familiar: bool | None = None) -> int:
        """Keep one question and the model's answer; returns the turn id. ``familiar``: whether
        the pair was like what the answering model learnt (None: not judged)."""
        if confidence is not None and not 0.0 <= confidence <= 1.0:
            raise StorageError(f"confidence must be within 0..1, got {confidence}")
        with self.session() as s:
            if s.get(Conversation, conversation_id) is None:
                raise NotFound(f"no conversation {conversation_id}")
            turn = Turn(conversation_id=conversation_id, question=question, answer=answer,
                        task=task, label=label, confidence=confidence, latency_ms=latency_ms,
                        model_id=model_id, adapter_id=adapter_id, familiar=familiar,
                        review_score=_review_score(confidence, familiar, None))
            s.add(turn)
            s.flush()
            return turn.id

    def set_feedback(self, turn_id: int, liked: bool | None) -> None:
        """Like (True), dislike (False) or clear (None) an answer; dislikes go to review first."""
        with self.session() as s:
            turn = s.get(Turn, turn_id)
            if turn is None:
                raise NotFound(f"no turn {turn_id}")
            turn.feedback = None if liked is None else (1 if liked else -1)
            if not turn.corrections:
                turn.review_score = _review_score(turn.confidence, turn.familiar, liked)

    def correct_turn(self, turn_id: int, new_answer: str, *, operator: str,
                     reason: str | None = None, new_label: str | None = None,
                     label_set: str | None = None) -> int:
        """Append a correction of a turn's answer (and, with ``new_label``, the sample's label).

        Returns the correction's id. Nothing is overwritten: the model's answer stays on the turn
        and every earlier correction stays in the history. The same correction saved again by the
        same operator (a double click) is the one already there: its id, no second row.
        """
        new_answer = (new_answer or "").strip()
        if not new_answer:
            raise StorageError("a correction needs the right answer")
        with self.session() as s:
            turn = s.get(Turn, turn_id)
            if turn is None:
                raise NotFound(f"no turn {turn_id}")
            old = turn.corrections[-1].new_answer if turn.corrections else turn.answer
            op_id = self._operator_id(s, operator)
            last = turn.corrections[-1] if turn.corrections else None
            if last is not None and (last.operator_id, last.new_answer, last.new_label,
                                     last.reason) == (op_id, new_answer, new_label, reason):
                return last.id
            corr = Correction(turn_id=turn_id, operator_id=op_id, old_answer=old,
                              new_answer=new_answer, new_label=new_label, reason=reason)
            s.add(corr)
            turn.review_score = _RESOLVED
            if new_label is not None:
                self._set_label(s, turn.conversation.sample_id, label_set or turn.task,
                                new_label, source="operator", operator=operator, reason=reason,
                                turn_id=turn_id)
            s.flush()
            return corr.id

    def corrections(self, turn_id: int) -> list[CorrectionView]:
        with self.session(write=False) as s:
            rows = s.execute(select(Correction, Operator.name).join(
                Operator, Operator.id == Correction.operator_id)
                .where(Correction.turn_id == turn_id).order_by(Correction.id))
            return [CorrectionView(c.id, c.turn_id, name, c.old_answer, c.new_answer,
                                   c.new_label, c.reason, c.created_at) for c, name in rows]

    def get_turn(self, turn_id: int) -> TurnView:
        with self.session(write=False) as s:
            turn = s.get(Turn, turn_id)
            if turn is None:
                raise NotFound(f"no turn {turn_id}")
            return _turn_view(turn)

    def conversation(self, conversation_id: int) -> list[TurnView]:
        with self.session(write=False) as s:
            conv = s.get(Conversation, conversation_id)
            if conv is None:
                raise NotFound(f"no conversation {conversation_id}")
            return [_turn_view(t) for t in conv.turns]

    def review_queue(self, f: SampleFilter | None = None, *, task: str | None = None,
                     limit: int = 50, offset: int = 0) -> list[TurnView]:
        """Answers to review: about unfamiliar pairs first, disliked next, then lowest
        confidence; corrected and liked ones drop out."""
        if not 1 <= limit <= 1000 or offset < 0:
            raise StorageError("limit must be between 1 and 1000 and offset >= 0")
        with self.session(write=False) as s:
            # Walk the queue's own index unless the part/operator filter is selective: then
            # gathering those few samples first is faster than scanning the queue for them.
            by_sample_index = False
            if f is not None and (f.part or f.operator):
                narrow = SampleFilter(part=f.part, operator=f.operator)
                matching = s.scalar(select(func.count()).select_from(Sample)
                                    .where(*self._filtered(s, narrow)))
                by_sample_index = matching < _SELECTIVE
            q = (select(Turn).join(Conversation, Conversation.id == Turn.conversation_id)
                 .join(Sample, Sample.id == Conversation.sample_id)
                 .where(Turn.review_score < _LIKED - 1e-9,
                        *self._filtered(s, f, by_sample_index=by_sample_index))
                 .order_by(Turn.review_score, Turn.id).limit(limit).offset(offset)
                 .options(selectinload(Turn.corrections), joinedload(Turn.conversation)))
            if task:
                q = q.where(Turn.task == task)
            return [_turn_view(t) for t in s.scalars(q)]

    # ---------------------------------------------------------------- adaptation runs, adapters

    def create_run(self, label_set: str, *, base_model: str, samples: Iterable[tuple[int, str]],
                   hyperparameters: dict, operator: str | None = None) -> int:
        """Queue a run with its immutable snapshot: each (sample id, split) with its label now."""
        with self.session() as s:
            ls = self._label_set(s, label_set)
            pairs = list(samples)
            if not pairs:
                raise StorageError("an adaptation run needs at least one sample")
            if len({sid for sid, _ in pairs}) != len(pairs):
                raise StorageError("a sample appears twice in the run's snapshot")
            bad = {split for _, split in pairs} - {"train", "val", "test"}
            if bad:
                raise StorageError(f"snapshot splits must be train, val or test, got {sorted(bad)}")
            labels = self._current_labels(s, [sid for sid, _ in pairs])
            run = AdaptationRun(label_set_id=ls.id, base_model=base_model,
                                hyperparameters=dict(hyperparameters),
                                requested_by=self._operator_id(s, operator))
            s.add(run)
            s.flush()
            for sid, split in pairs:
                value = labels.get(sid, {}).get(label_set)
                if value is None:
                    raise StorageError(f"sample {sid} has no {label_set!r} label")
                s.add(RunSample(run_id=run.id, sample_id=sid, split=split, label=value))
            return run.id

    def update_run(self, run_id: int, *, status: str | None = None, progress: dict | None = None,
                   metrics_before: dict | None = None, metrics_after: dict | None = None,
                   error: str | None = None, worker_pid: int | None = None) -> None:
        with self.session() as s:
            run = s.get(AdaptationRun, run_id, with_for_update=True)
            if run is None:
                raise NotFound(f"no adaptation run {run_id}")
            if status is not None:
                new = _enum_value(RunStatus, status, "run status")
                if new is not run.status and new not in _TRANSITIONS[run.status]:
                    raise StorageError(f"run {run_id} is {run.status.value}; it cannot become "
                                       f"{new.value}")
                run.status = new
                if status == "running" and run.started_at is None:
                    run.started_at = utcnow()
                if status in {"succeeded", "failed", "cancelled"}:
                    run.finished_at = utcnow()
            if progress is not None:
                run.progress = dict(progress)
            if metrics_before is not None:
                run.metrics_before = metrics_before
            if metrics_after is not None:
                run.metrics_after = metrics_after
            if error is not None:
                run.error = error
            if worker_pid is not None:
                run.worker_pid = worker_pid

    def fail_interrupted_runs(self, reason: str = "interrupted: the worker stopped", *,
                              station: str | None = None) -> list[int]:
        """Mark runs left 'running' by a dead worker as failed (call when a worker starts).
        With ``station``, only that station's runs (and runs that name no station): stations
        that share a database each recover their own."""
        with self.session() as s:
            runs = s.scalars(select(AdaptationRun).where(AdaptationRun.status == RunStatus.running))
            ids = [r.id for r in runs if _of_station(r, station)]
            if ids:
                s.execute(update(AdaptationRun).where(AdaptationRun.id.in_(ids)).values(
                    status=RunStatus.failed, error=reason, finished_at=utcnow()))
            return ids

    def next_queued_run(self, base_model: str | None = None, *,
                        station: str | None = None) -> RunView | None:
        """The oldest queued run (of a base model, of a station): the worker's queue is the
        table itself."""
        with self.session(write=False) as s:
            q = select(AdaptationRun).where(AdaptationRun.status == RunStatus.queued)
            if base_model:
                q = q.where(AdaptationRun.base_model == base_model)
            for run in s.scalars(q.order_by(AdaptationRun.id)):
                if _of_station(run, station):
                    return self._run_view(s, run, True)
            return None

    def open_runs(self, base_model: str | None = None, *,
                  station: str | None = None) -> list[RunView]:
        """Runs queued or running (of a base model, of a station), oldest first."""
        with self.session(write=False) as s:
            q = select(AdaptationRun).where(
                AdaptationRun.status.in_([RunStatus.queued, RunStatus.running]))
            if base_model:
                q = q.where(AdaptationRun.base_model == base_model)
            return [self._run_view(s, run, False)
                    for run in s.scalars(q.order_by(AdaptationRun.id)) if _of_station(run, station)]

    def claim_run(self, run_id: int, worker_pid: int) -> bool:
        """Queued -> running for one worker, atomically: False if someone else (or a cancel)
        got there first."""
        with self.session() as s:
            n = s.execute(update(AdaptationRun).where(
                AdaptationRun.id == run_id, AdaptationRun.status == RunStatus.queued).values(
                status=RunStatus.running, worker_pid=worker_pid, started_at=utcnow(),
                progress={"phase": "loading"})).rowcount
            return n == 1

    def complete_run(self, run_id: int, *, name: str, path: str, sha256: str,
                     metrics_after: dict, progress: dict | None = None) -> int:
        """Register a run's adapter and mark the run succeeded, in one transaction: a run is
        never succeeded without its adapter, and an adapter never outlives a cancel that came
        first (a run no longer running cannot complete). Returns the adapter's id."""
        with self.session() as s:
            run = s.get(AdaptationRun, run_id, with_for_update=True)
            if run is None:
                raise NotFound(f"no adaptation run {run_id}")
            if run.status is not RunStatus.running:
                raise StorageError(f"run {run_id} is {run.status.value}; it cannot complete")
            run.status = RunStatus.succeeded
            run.finished_at = utcnow()
            run.metrics_after = metrics_after
            if progress is not None:
                run.progress = dict(progress)
            return _add_adapter(s, name=name, base_model=run.base_model, path=path, sha256=sha256,
                                run_id=run_id, metrics=metrics_after)

    def get_run(self, run_id: int, *, with_samples: bool = False) -> RunView:
        with self.session(write=False) as s:
            run = s.get(AdaptationRun, run_id)
            if run is None:
                raise NotFound(f"no adaptation run {run_id}")
            return self._run_view(s, run, with_samples)

    def runs(self, limit: int = 50) -> list[RunView]:
        with self.session(write=False) as s:
            return [self._run_view(s, r, False) for r in s.scalars(
                select(AdaptationRun).order_by(AdaptationRun.id.desc()).limit(limit))]

    @staticmethod
    def _run_view(s: Session, run: AdaptationRun, with_samples: bool) -> RunView:
        adapter_id = s.scalar(select(Adapter.id).where(Adapter.run_id == run.id))
        ls_name = s.scalar(select(LabelSet.name).where(LabelSet.id == run.label_set_id))
        samples = tuple((r.sample_id, r.split, r.label) for r in run.samples) if with_samples \
            else ()
        return RunView(run.id, ls_name, run.status.value, run.base_model,
                       dict(run.hyperparameters or {}), dict(run.progress or {}),
                       run.metrics_before, run.metrics_after, run.error, run.created_at,
                       run.started_at, run.finished_at, adapter_id, samples)

    def register_adapter(self, *, name: str, base_model: str, path: str, sha256: str,
                         run_id: int | None = None, metrics: dict | None = None) -> int:
        with self.session() as s:
            if run_id is not None and s.get(AdaptationRun, run_id) is None:
                raise NotFound(f"no adaptation run {run_id}")
            return _add_adapter(s, name=name, base_model=base_model, path=path, sha256=sha256,
                                run_id=run_id, metrics=metrics)

    def adapters(self, base_model: str | None = None) -> list[AdapterView]:
        with self.session(write=False) as s:
            q = select(Adapter).order_by(Adapter.id.desc())
            if base_model:
                q = q.where(Adapter.base_model == base_model)
            return [_adapter_view(a) for a in s.scalars(q)]

    def get_adapter(self, adapter_id: int) -> AdapterView:
        with self.session(write=False) as s:
            a = s.get(Adapter, adapter_id)
            if a is None:
                raise NotFound(f"no adapter {adapter_id}")
            return _adapter_view(a)

    def activate_adapter(self, base_model: str, adapter_id: int | None, *,
                         operator: str | None = None, reason: str | None = None) -> None:
        """Make an adapter the active one for a base model (``None``: run without adapter)."""
        with self.session() as s:
            if adapter_id is not None:
                a = s.get(Adapter, adapter_id)
                if a is None:
                    raise NotFound(f"no adapter {adapter_id}")
                if a.base_model != base_model:
                    raise StorageError(f"adapter {adapter_id} was trained on {a.base_model}, "
                                       f"not {base_model}")
            s.add(Activation(base_model=base_model, adapter_id=adapter_id,
                             operator_id=self._operator_id(s, operator), reason=reason))

    def active_adapter(self, base_model: str) -> AdapterView | None:
        with self.session(write=False) as s:
            adapter_id = s.scalar(select(Activation.adapter_id).where(
                Activation.base_model == base_model).order_by(Activation.id.desc()).limit(1))
            return None if adapter_id is None else _adapter_view(s.get(Adapter, adapter_id))

    def activations(self, base_model: str) -> list[tuple[int | None, str | None]]:
        """(adapter id or None, reason) of every activation of a base model, oldest first."""
        with self.session(write=False) as s:
            return [tuple(r) for r in s.execute(
                select(Activation.adapter_id, Activation.reason)
                .where(Activation.base_model == base_model).order_by(Activation.id))]

    def activation_history(self, base_model: str) -> list[tuple[int | None, str | None,
                                                                 dt.datetime]]:
        with self.session(write=False) as s:
            rows = s.execute(select(Activation.adapter_id, Operator.name, Activation.created_at)
                             .outerjoin(Operator, Operator.id == Activation.operator_id)
                             .where(Activation.base_model == base_model).order_by(Activation.id))
            return [tuple(r) for r in rows]

    # ---------------------------------------------------------------- audit

    def record_login_backoff(self, username: str, address: str, backed_off: str, failures: int,
                             seconds: float) -> None:
        """Record that failed logins made a user name (``backed_off="user"``) or a client
        address (``"address"``) wait ``seconds`` before its next try."""
        with self.session() as s:
            s.add(LoginBackoff(username=_one_line(username)[:200], address=str(address)[:64],
                               backed_off=backed_off, failures=int(failures),
                               seconds=float(seconds)))

    def audit(self, *, limit: int = 200, operator: str | None = None,
              since: dt.datetime | None = None,
              actions: Collection[str] | None = None) -> list[AuditEvent]:
        """The newest changes first, from every append-only table: labels set or withdrawn,
        corrections, classes created, adaptation runs requested and adapters activated
        (``actions``: only these of :data:`AUDIT_ACTIONS`).

        Nothing here is a separate log that could drift: each event is the row that made the
        change, so the history is exactly what the store holds.
        """
        if limit < 1:
            raise StorageError(f"limit must be at least 1, got {limit}")
        wanted = set(AUDIT_ACTIONS if actions is None else actions)
        unknown = wanted - set(AUDIT_ACTIONS)
        if unknown:
            raise StorageError(f"unknown audit action(s) {', '.join(sorted(unknown))}"
                               f"; known: {', '.join(AUDIT_ACTIONS)}")
        events: list[AuditEvent] = []
        with self.session(write=False) as s:
            def rows(action, q, model, who):
                """The newest ``limit`` rows of one kind of change (none if not wanted)."""
                if action not in wanted:
                    return ()
                if operator:
                    q = q.where(Operator.name == operator)
                if since is not None:
                    q = q.where(model.created_at >= since)
                return s.execute(q.outerjoin(Operator, Operator.id == who).order_by(
                    model.id.desc()).limit(limit))

            # Every label and correction names the sample and the part it is about.
            for lab, name, ls, part in rows("label",
                    select(Label, Operator.name, LabelSet.name, Part.name)
                    .join(LabelSet, LabelSet.id == Label.label_set_id)
                    .join(Sample, Sample.id == Label.sample_id)
                    .outerjoin(Part, Part.id == Sample.part_id), Label, Label.operator_id):
                what = "withdrawn" if lab.value is None else f"= {lab.value}"
                events.append(AuditEvent(lab.created_at, name, "label",
                                         f"{_sample_words(lab.sample_id, part)} / {ls}",
                                         f"{what} ({lab.source.value})", lab.reason))
            for c, name, sid, part in rows("correction",
                    select(Correction, Operator.name, Conversation.sample_id, Part.name)
                    .join(Turn, Turn.id == Correction.turn_id)
                    .join(Conversation, Conversation.id == Turn.conversation_id)
                    .join(Sample, Sample.id == Conversation.sample_id)
                    .outerjoin(Part, Part.id == Sample.part_id), Correction,
                    Correction.operator_id):
                label = f" [{c.new_label}]" if c.new_label else ""
                events.append(AuditEvent(c.created_at, name, "correction",
                                         f"turn {c.turn_id} of {_sample_words(sid, part)}",
                                         f"{_clip(c.old_answer)} -> {_clip(c.new_answer)}{label}",
                                         c.reason))
            for cls, name, ls in rows("new class",
                    select(LabelClass, Operator.name, LabelSet.name)
                    .join(LabelSet, LabelSet.id == LabelClass.label_set_id), LabelClass,
                    LabelClass.created_by):
                events.append(AuditEvent(cls.created_at, name, "new class", f"label set {ls}",
                                         cls.name, cls.description))
            for run, name, ls in rows("adaptation",
                    select(AdaptationRun, Operator.name, LabelSet.name)
                    .join(LabelSet, LabelSet.id == AdaptationRun.label_set_id), AdaptationRun,
                    AdaptationRun.requested_by):
                events.append(AuditEvent(run.created_at, name, "adaptation", f"run {run.id}",
                                         f"{ls}: {run.status.value}", run.error))
            for act, name, adapter in rows("activation",
                    select(Activation, Operator.name, Adapter.name)
                    .outerjoin(Adapter, Adapter.id == Activation.adapter_id), Activation,
                    Activation.operator_id):
                events.append(AuditEvent(act.created_at, name, "activation", act.base_model,
                                         adapter or "no adapter", act.reason))
            if "login back-off" in wanted:
                # No operator did this: the name is the one tried (filtering by an operator shows
                # the tries on that name).
                q = select(LoginBackoff)
                if operator:
                    q = q.where(LoginBackoff.username == operator)
                if since is not None:
                    q = q.where(LoginBackoff.created_at >= since)
                for b in s.scalars(q.order_by(LoginBackoff.id.desc()).limit(limit)):
                    events.append(AuditEvent(
                        b.created_at, None, "login back-off",
                        f"{b.backed_off} {b.username!r} from {b.address}"
                        if b.backed_off == "user" else f"address {b.address} (user {b.username!r})",
                        f"{b.failures} failed logins: next try in {b.seconds:.0f} s", None))
        events.sort(key=lambda e: e.when, reverse=True)
        return events[:limit]

    # ---------------------------------------------------------------- integrity

    def referenced_blobs(self) -> set[str]:
        with self.session(write=False) as s:
            return set(s.scalars(select(Blob.sha256)))

    def sweep(self, *, min_age_s: float = 60.0) -> dict:
        """Remove what a crash left behind: blob files no row refers to and half-written temp
        files, if older than ``min_age_s`` (a writer in another process may be mid-sample)."""
        return self.blobs.sweep(self.referenced_blobs(), min_age_s=min_age_s)

    def check(self) -> dict:
        """Rows and files agree: every blob row has its file, and the files no row uses."""
        known = self.referenced_blobs()
        missing = [sha for sha in known if not self.blobs.exists(sha)]
        report = {"blobs": len(known), "missing_files": missing,
                  "orphan_files": self.blobs.orphans(known),
                  "temp_files": [str(p) for p in self.blobs.temp_files()]}
        if self.engine.dialect.name == "sqlite":
            with self.engine.connect() as conn:
                report["integrity_check"] = conn.exec_driver_sql(
                    "PRAGMA integrity_check").scalar()
        return report


def _add_adapter(s: Session, **fields) -> int:
    """Insert an adapter row; a taken name (or a second adapter for one run) is refused."""
    a = Adapter(**fields)
    s.add(a)
    try:
        s.flush()
    except IntegrityError:
        raise StorageError(f"an adapter named {fields['name']!r} (or for run {fields['run_id']}) "
                           "exists") from None
    return a.id


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _clip_fps(info: dict | None) -> float | None:
    fps = (info or {}).get("fps")
    return None if fps is None else float(fps)


def _enum_value(cls, value, what: str):
    try:
        return cls(value)
    except ValueError:
        raise StorageError(f"unknown {what} {value!r}; use one of "
                           f"{', '.join(m.value for m in cls)}") from None


def _dialect_insert(s: Session):
    if s.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as dialect_insert
    else:
        from sqlalchemy.dialects.sqlite import insert as dialect_insert
    return dialect_insert


def _insert_ignore(s: Session, model, values: dict, conflict=None) -> bool:
    """INSERT ... ON CONFLICT DO NOTHING; True if the row was inserted.

    Concurrent writers creating the same row (a part, an operator, a blob) all succeed and end
    up with the one row, instead of all but one failing on the unique constraint.
    """
    stmt = _dialect_insert(s)(model.__table__).values(**values)
    stmt = stmt.on_conflict_do_nothing(index_elements=conflict) if conflict \
        else stmt.on_conflict_do_nothing()
    # RETURNING tells whether a row went in on both backends (rowcount is not reliable here).
    stmt = stmt.returning(*model.__table__.primary_key.columns)
    return s.execute(stmt).first() is not None


def _get_or_create(s: Session, model, column, key: str, values: dict) -> int:
    found = s.scalar(select(model.id).where(column == key))
    if found is not None:
        return found
    _insert_ignore(s, model, values, conflict=[column])
    return s.scalar(select(model.id).where(column == key))


def _upsert_current(s: Session, sample_id: int, ls_id: int, value: str | None,
                    label_id: int) -> None:
    """Point (sample, set) at its newest label row, on SQLite and PostgreSQL alike.

    The ``where`` keeps the newest row winning when two transactions label the same sample at
    once: an older label committed later does not overwrite a newer one.
    """
    stmt = _dialect_insert(s)(CurrentLabel).values(sample_id=sample_id, label_set_id=ls_id,
                                                   value=value, label_id=label_id)
    stmt = stmt.on_conflict_do_update(
        index_elements=[CurrentLabel.sample_id, CurrentLabel.label_set_id],
        set_={"value": stmt.excluded.value, "label_id": stmt.excluded.label_id},
        where=CurrentLabel.label_id < stmt.excluded.label_id)
    s.execute(stmt)


def name_problem(value: str, what: str, max_len: int = 120) -> str | None:
    """Why ``value`` cannot be stored as a name (part, operator, class, label set), or None."""
    if len(value) > max_len:
        return f"{what} is longer than {max_len} characters"
    if any(ord(ch) < 32 for ch in value):
        return f"{what} contains control characters"
    return None


def _clean_name(value: str, what: str, *, max_len: int = 120) -> str:
    value = (value or "").strip()
    if not value:
        raise StorageError(f"{what} must not be empty")
    if problem := name_problem(value, what, max_len):
        raise StorageError(problem)
    return value


def _label_set_view(ls: LabelSet) -> LabelSetView:
    return LabelSetView(ls.name, ls.description, ls.open_vocabulary,
                        tuple(c.name for c in ls.classes))


def _turn_view(t: Turn) -> TurnView:
    current = t.corrections[-1].new_answer if t.corrections else t.answer
    label = t.corrections[-1].new_label if t.corrections and t.corrections[-1].new_label \
        else t.label
    return TurnView(t.id, t.conversation_id, t.conversation.sample_id, t.question, current,
                    t.answer, t.task, label, t.confidence, t.feedback, bool(t.corrections),
                    t.model_id, t.adapter_id, t.created_at, t.familiar)


def _adapter_view(a: Adapter) -> AdapterView:
    return AdapterView(a.id, a.name, a.base_model, a.path, a.sha256, a.run_id, a.metrics,
                       a.created_at)


def _sample_words(sample_id: int, part: str | None) -> str:
    """How the audit history names a sample: by id, and by part where it has one."""
    return f"sample {sample_id} (part {part})" if part else f"sample {sample_id}"


def _clip(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[: n - 1] + "\u2026"
