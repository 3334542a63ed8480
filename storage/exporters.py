"""Export the store for people and other tools: JSON lines + images, or parquet tables.

``jsonl``: ``OUT/samples.jsonl`` (one sample per line with its current labels, the full label
history and every turn with its corrections), ``OUT/images/<sha256>.<ext>``, and
``OUT/manifest.csv`` in the folder import format (so an export imports back into a store).
A sample's press clip is written back as it came: a video as ``OUT/tactile_clip/<sha256>.<ext>``
(its own bytes), a frame folder as ``OUT/tactile_clip/<sha256>/`` (its frames' own names and
bytes, and the ``clip.json`` with their order, rate and forces); the manifest names it in its
``tactile_clip`` column, beside the contact frame in ``tactile``.
``parquet``: ``OUT`` (one row per sample, a column per label set: ``pd.read_parquet(OUT)``),
plus ``OUT``'s siblings ``*.labels.parquet`` (the label history) and ``*.corrections.parquet``.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import zipfile
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import select

from storage.blobs import CLIP_INDEX, clip_names, video_kind
from storage.errors import IntegrityProblem, StorageError
from storage.models import (
    Blob,
    Conversation,
    Correction,
    CurrentLabel,
    Label,
    LabelSet,
    Operator,
    Part,
    Sample,
    Turn,
)
from storage.repository import Store

FORMATS = ("jsonl", "parquet")
# Pillow names many camera JPEGs "mpo" (a JPEG with a second, embedded frame).
_EXT = {"jpeg": "jpg", "mpo": "jpg", "png": "png", "bmp": "bmp", "webp": "webp", "tiff": "tif",
        "gif": "gif"}


def _make_dir(path: Path) -> None:
    """``mkdir -p``, saying which file is in the way rather than "File exists"."""
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise StorageError(f"{p} is a file, not a folder: cannot export to {path}")
            break
    path.mkdir(parents=True, exist_ok=True)


def _tables(store: Store) -> tuple[list[dict], list[dict], list[dict], dict[int, dict]]:
    """Samples, label history, corrections and current labels, read in one snapshot (a
    read-only transaction: an export never holds the station's write lock)."""
    with store.session(write=False) as s:
        ops = dict(s.execute(select(Operator.id, Operator.name)).all())
        sets = dict(s.execute(select(LabelSet.id, LabelSet.name)).all())
        parts = dict(s.execute(select(Part.id, Part.name)).all())
        samples = [{
            "sample_id": x.id, "rgb_sha256": x.rgb_sha, "tactile_sha256": x.tactile_sha,
            "background_sha256": x.background_sha, "tactile_clip_sha256": x.tactile_clip_sha,
            "clip_frames": x.clip_frames, "clip_fps": x.clip_fps, "part": parts.get(x.part_id),
            "operator": ops.get(x.operator_id), "source": x.source.value, "origin": x.origin,
            "notes": x.notes, "meta": json.dumps(x.meta) if x.meta else None,
            "created_at": x.created_at.isoformat()} for x in s.scalars(select(Sample)
                                                                       .order_by(Sample.id))]
        labels = [{
            "label_id": lab.id, "sample_id": lab.sample_id, "label_set": sets[lab.label_set_id],
            "value": lab.value, "source": lab.source.value, "operator": ops.get(lab.operator_id),
            "turn_id": lab.turn_id, "reason": lab.reason, "created_at": lab.created_at.isoformat()}
            for lab in s.scalars(select(Label).order_by(Label.id))]
        corrections = [{
            "correction_id": c.id, "turn_id": c.turn_id, "sample_id": sid,
            "question": q, "model_answer": a, "task": task, "old_answer": c.old_answer,
            "new_answer": c.new_answer, "new_label": c.new_label, "reason": c.reason,
            "operator": ops.get(c.operator_id), "created_at": c.created_at.isoformat()}
            for c, sid, q, a, task in s.execute(
                select(Correction, Conversation.sample_id, Turn.question, Turn.answer, Turn.task)
                .join(Turn, Turn.id == Correction.turn_id)
                .join(Conversation, Conversation.id == Turn.conversation_id)
                .order_by(Correction.id))]
        current: dict[int, dict[str, str]] = {}
        for sid, name, value in s.execute(
                select(CurrentLabel.sample_id, LabelSet.name, CurrentLabel.value)
                .join(LabelSet, LabelSet.id == CurrentLabel.label_set_id)
                .where(CurrentLabel.value.is_not(None))):
            current.setdefault(sid, {})[name] = value
    return samples, labels, corrections, current


def export_parquet(store: Store, out: str | Path,
                   progress: Callable[[int, int], None] | None = None) -> dict:
    import pandas as pd

    out = Path(out)
    if out.suffix != ".parquet":
        out = out.with_suffix(".parquet")
    samples, labels, corrections, current = _tables(store)
    n_corr = Counter(c["sample_id"] for c in corrections)
    for row in samples:
        row.update({f"label_{k}": v for k, v in current.get(row["sample_id"], {}).items()})
        row["n_corrections"] = n_corr[row["sample_id"]]
    if out.is_dir():
        raise StorageError(f"{out} is a folder; parquet export writes a file")
    _make_dir(out.parent)
    written = []
    if progress is not None:
        progress(0, len(samples))
    for frame, path in ((pd.DataFrame(samples), out),
                        (pd.DataFrame(labels), out.with_suffix(".labels.parquet")),
                        (pd.DataFrame(corrections), out.with_suffix(".corrections.parquet"))):
        tmp = path.with_name(path.name + ".tmp")
        frame.to_parquet(tmp, index=False)
        os.replace(tmp, path)
        written.append(str(path))
    if progress is not None:
        progress(len(samples), len(samples))
    return {"format": "parquet", "samples": len(samples), "labels": len(labels),
            "corrections": len(corrections), "files": written}


def export_jsonl(store: Store, out: str | Path,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise StorageError(f"{out} is a file; jsonl export writes a folder")
    images = out / "images"
    _make_dir(images)
    samples, labels, corrections, current = _tables(store)
    with store.session(write=False) as s:
        fmt = dict(s.execute(select(Blob.sha256, Blob.format)).all())
        turns: dict[int, list[dict]] = {}
        for t, sid in s.execute(select(Turn, Conversation.sample_id)
                                .join(Conversation, Conversation.id == Turn.conversation_id)
                                .order_by(Turn.id)):
            turns.setdefault(sid, []).append({
                "turn_id": t.id, "question": t.question, "answer": t.answer, "task": t.task,
                "label": t.label, "confidence": t.confidence, "model": t.model_id,
                "adapter": t.adapter_id, "feedback": t.feedback,
                "created_at": t.created_at.isoformat()})
    by_turn: dict[int, list[dict]] = {}
    for c in corrections:
        by_turn.setdefault(c["turn_id"], []).append(c)
    history: dict[int, list[dict]] = {}
    for lab in labels:
        history.setdefault(lab["sample_id"], []).append(lab)
    n_images = n_clips = 0
    tmp = out / "samples.jsonl.tmp"
    with open(tmp, "w") as f:
        for done, row in enumerate(samples):
            if progress is not None and done % 50 == 0:
                progress(done, len(samples))
            for key in ("rgb", "tactile", "background"):
                sha = row.pop(f"{key}_sha256")
                rel = None
                if sha:
                    rel = f"images/{sha}.{_EXT.get(fmt.get(sha, ''), 'bin')}"
                    dest = out / rel
                    if not dest.is_file():
                        # Through a temp file: an interrupted export leaves no half image that
                        # the next export would take for a whole one.
                        part = dest.with_name(dest.name + ".tmp")
                        src = store.blobs.path(sha)
                        if not src.is_file():
                            raise IntegrityProblem(f"sample {row['sample_id']}: its {key} image "
                                                   f"{sha[:12]} is missing from the blob store")
                        shutil.copyfile(src, part)
                        os.replace(part, dest)
                        n_images += 1
                row[key] = rel
            clip_sha = row.pop("tactile_clip_sha256")
            row["tactile_clip"] = None
            if clip_sha:
                row["tactile_clip"], copied = _write_clip(store, out, clip_sha, fmt.get(clip_sha),
                                                          row["sample_id"])
                n_clips += copied
            row["labels"] = current.get(row["sample_id"], {})
            row["label_history"] = history.get(row["sample_id"], [])
            row["turns"] = [dict(t, corrections=by_turn.get(t["turn_id"], []))
                            for t in turns.get(row["sample_id"], [])]
            row["meta"] = json.loads(row["meta"]) if row["meta"] else None
            f.write(json.dumps(row) + "\n")
    os.replace(tmp, out / "samples.jsonl")
    _write_manifest(out)
    if progress is not None:
        progress(len(samples), len(samples))
    return {"format": "jsonl", "samples": len(samples), "images_copied": n_images,
            "clips_copied": n_clips, "labels": len(labels), "corrections": len(corrections),
            "files": [str(out / "samples.jsonl"), str(out / "manifest.csv"), str(images)]}


def _write_clip(store: Store, out: Path, sha: str, fmt: str | None,
                sample_id: int) -> tuple[str, int]:
    """Write a stored press clip back as it came; (its path in the export, 1 if written now).

    A video keeps its bytes, under the extension its magic bytes give; a frame container is
    unpacked into a folder of its frame files and its index. Both go through a temporary name:
    an interrupted export leaves nothing the next one would take for a whole clip."""
    src = store.blobs.path(sha)
    if not src.is_file():
        raise IntegrityProblem(f"sample {sample_id}: its tactile clip {sha[:12]} is missing from "
                               "the blob store")
    clips = out / "tactile_clip"
    _make_dir(clips)
    if fmt != "clip-frames":
        with open(src, "rb") as f:
            ext = video_kind(f.read(16)) or "bin"
        rel = f"tactile_clip/{sha}.{ext}"
        dest = out / rel
        if dest.is_file():
            return rel, 0
        part = dest.with_name(dest.name + ".tmp")
        shutil.copyfile(src, part)
        os.replace(part, dest)
        return rel, 1
    rel = f"tactile_clip/{sha}"
    dest = out / rel
    if dest.is_dir():
        return rel, 0
    part = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir()
    try:
        data = store.blobs.read(sha)
        # Only the frames the index names and the index itself, once each, checked as the
        # store checks a clip it takes: a member nothing names is never written out.
        names = clip_names(data, what=f"sample {sample_id}'s tactile clip {sha[:12]}")
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            for member in dict.fromkeys([*names, CLIP_INDEX]):
                name = Path(member).name  # never a path out of the clip's folder
                if name in ("", ".", ".."):
                    continue
                (part / name).write_bytes(z.read(member))
    except StorageError as exc:
        shutil.rmtree(part, ignore_errors=True)
        raise IntegrityProblem(str(exc)) from None
    except (zipfile.BadZipFile, KeyError, ValueError, EOFError) as exc:
        shutil.rmtree(part, ignore_errors=True)
        raise IntegrityProblem(f"sample {sample_id}: its tactile clip {sha[:12]} is a damaged "
                               f"container ({exc.__class__.__name__})") from None
    if not (part / CLIP_INDEX).is_file():
        shutil.rmtree(part, ignore_errors=True)
        raise IntegrityProblem(f"sample {sample_id}: its tactile clip {sha[:12]} has no "
                               f"{CLIP_INDEX}")
    os.replace(part, dest)
    return rel, 1


def _write_manifest(out: Path) -> None:
    """``manifest.csv`` in the folder import format, so an export imports back as it was."""
    rows = [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]
    sets = sorted({k for r in rows for k in r["labels"]})
    tmp = out / "manifest.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["rgb", "tactile", "tactile_background", "part_id", "tactile_clip", *sets])
        for r in rows:
            w.writerow([r["rgb"] or "", r["tactile"] or "", r["background"] or "",
                        r["part"] or "", r.get("tactile_clip") or "",
                        *(r["labels"].get(k, "") for k in sets)])
    os.replace(tmp, out / "manifest.csv")


def export(store: Store, fmt: str, out: str | Path,
           progress: Callable[[int, int], None] | None = None) -> dict:
    """Export the store; ``progress(done, total)`` is called as samples are written."""
    if fmt == "jsonl":
        return export_jsonl(store, out, progress)
    if fmt == "parquet":
        return export_parquet(store, out, progress)
    raise StorageError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
