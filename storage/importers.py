"""Import datasets into the store: the ``folder`` manifest, VitaSim output, and the TVL layout.

Every format comes down to rows of (rgb, tactile, tactile_background, part, labels). A row is
all-or-nothing: its images are validated and stored and its sample and labels committed together,
or it is reported (with its line number and why) and skipped while the rest still imports.
Importing the same files again adds nothing: samples are found by their content, and a label
already current is not written twice. Paths must stay inside the dataset's folder.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from storage.errors import StorageError
from storage.repository import Store

BASE_COLUMNS = ("rgb", "tactile", "tactile_background", "part_id")
#: Label sets whose values are free text (descriptor lists), not closed classes.
OPEN_VOCABULARY = {"material", "caption"}
FORMATS = ("folder", "vitaset", "tvl")


@dataclass
class Row:
    line: int
    source: str  # file the row came from, for messages
    rgb: str | None
    tactile: str | None
    background: str | None
    part: str | None
    labels: dict[str, str]
    meta: dict = field(default_factory=dict)


@dataclass
class ImportReport:
    rows: int = 0
    added: int = 0
    existing: int = 0
    labels_written: int = 0
    errors: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"rows": self.rows, "added": self.added, "existing": self.existing,
                "labels_written": self.labels_written, "failed": len(self.errors),
                "errors": self.errors[:50]}


def _inside(root: Path, rel: str, what: str) -> Path:
    """``root / rel``, refusing absolute paths and paths that climb out of ``root``."""
    rel = rel.strip()
    p = Path(rel)
    if p.is_absolute() or rel.startswith(("/", "\\")):
        raise StorageError(f"{what} path {rel!r} is absolute; paths must be relative to the "
                           "manifest's folder")
    full = (root / p).resolve()
    if not full.is_relative_to(root.resolve()):
        raise StorageError(f"{what} path {rel!r} leaves the manifest's folder")
    if not full.is_file():
        raise StorageError(f"{what} file {rel!r} does not exist")
    return full


def _read_manifest(path: Path) -> Iterator[Row]:
    try:
        f = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise StorageError(f"cannot read {path}: {exc.strerror}") from None
    with f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        missing = [c for c in ("rgb", "tactile") if c not in header]
        if missing:
            raise StorageError(f"{path.name} has no column {', '.join(missing)} (the folder "
                               f"format needs {', '.join(BASE_COLUMNS)} and one column per "
                               "label set)")
        label_cols = [c for c in header if c and c not in BASE_COLUMNS]
        try:
            for row in reader:
                line = reader.line_num
                if None in row:  # more cells than the header has columns
                    yield Row(line, path.name, None, None, None, None, {},
                              {"error": "more cells than columns"})
                    continue
                labels = {c: (row.get(c) or "").strip() for c in label_cols}
                yield Row(line, path.name, (row.get("rgb") or "").strip() or None,
                          (row.get("tactile") or "").strip() or None,
                          (row.get("tactile_background") or "").strip() or None,
                          (row.get("part_id") or "").strip() or None,
                          {k: v for k, v in labels.items() if v})
        except (csv.Error, UnicodeDecodeError) as exc:
            raise StorageError(f"{path.name} is not a readable CSV ({exc})") from None


def folder_rows(src: Path) -> tuple[Path, Iterator[Row]]:
    manifest = src / "manifest.csv" if src.is_dir() else src
    if not manifest.is_file():
        raise StorageError(f"{src} has no manifest.csv")
    return manifest.parent, _read_manifest(manifest)


def vitaset_rows(src: Path) -> tuple[Path, Iterator[Row]]:
    """VitaSim output: its manifest, plus split and pair id from pairs.jsonl as metadata."""
    root, rows = folder_rows(src)
    meta: dict[str, dict] = {}
    pairs = root / "pairs.jsonl"
    if pairs.is_file():
        for line in pairs.read_text().splitlines():
            try:
                p = json.loads(line)
            except json.JSONDecodeError:
                continue
            meta[p.get("rgb", "")] = {"split": p.get("split"), "pair_id": p.get("pair_id"),
                                      "dataset": "vitasim"}

    def gen() -> Iterator[Row]:
        for r in rows:
            r.meta.update(meta.get(r.rgb or "", {}))
            yield r

    return root, gen()


_VISION_COLS = ("vision", "url", "rgb", "image", "image_path")
_TACTILE_COLS = ("tactile", "tac", "tactile_path")
_CAPTION_COLS = ("caption", "label", "labels", "text")


def tvl_rows(src: Path) -> tuple[Path, Iterator[Row]]:
    """The TVL dataset: ``ssvtp/`` (train/test CSVs of image, tactile, caption) and ``hct/``
    (``data*/`` folders with CSVs of vision, tactile, background, caption)."""
    if not src.is_dir():
        raise StorageError(f"{src} is not a folder")
    csvs = sorted(src.glob("ssvtp/*.csv")) + sorted(src.glob("hct/data*/*.csv"))
    if not csvs and (src.name == "ssvtp" or src.name.startswith("data")):
        csvs = sorted(src.glob("*.csv"))
    if not csvs:
        raise StorageError(f"{src} does not look like the TVL dataset (no ssvtp/*.csv or "
                           "hct/data*/*.csv)")

    def gen() -> Iterator[Row]:
        for path in csvs:
            base = path.parent
            split = path.stem  # train / test
            with open(path, newline="", encoding="utf-8-sig") as f:
                reader = csv.DictReader(f)
                cols = {c.lower().strip(): c for c in (reader.fieldnames or []) if c}
                v = next((cols[c] for c in _VISION_COLS if c in cols), None)
                t = next((cols[c] for c in _TACTILE_COLS if c in cols), None)
                cap = next((cols[c] for c in _CAPTION_COLS if c in cols), None)
                bg = cols.get("background")
                if v is None or t is None:
                    yield Row(1, f"{base.name}/{path.name}", None, None, None, None, {},
                              {"error": "no vision/tactile columns"})
                    continue
                for row in reader:
                    vis, tac = (row.get(v) or "").strip(), (row.get(t) or "").strip()
                    # Some public rows have the two folders swapped (TVL issue #9).
                    if "/tactile/" in f"/{vis}" and "/vision/" in f"/{tac}":
                        vis, tac = tac, vis
                    caption = (row.get(cap) or "").strip() if cap else ""
                    if not caption:
                        caption = _ssvtp_caption(base, vis)
                    episode = Path(vis).parts[0] if "/" in vis else None
                    yield Row(reader.line_num, f"{base.name}/{path.name}", vis or None,
                              tac or None, ((row.get(bg) or "").strip() or None) if bg else None,
                              f"tvl-{base.name}-{episode}" if episode else None,
                              {"material": caption} if caption else {},
                              {"split": split, "dataset": f"tvl/{base.name}"})

    return src, gen()


def _ssvtp_caption(base: Path, vision: str) -> str:
    # ssvtp keeps captions in text/labels_{id}.txt beside images_rgb/image_{id}_rgb.jpg.
    name = Path(vision).name
    if name.startswith("image_") and "_rgb" in name:
        ident = name[len("image_"):name.index("_rgb")]
        p = base / "text" / f"labels_{ident}.txt"
        if p.is_file():
            return p.read_text(errors="replace").strip()
    return ""


_READERS: dict[str, Callable[[Path], tuple[Path, Iterator[Row]]]] = {
    "folder": folder_rows, "vitaset": vitaset_rows, "tvl": tvl_rows}


def import_dataset(store: Store, fmt: str, src: str | Path, *, operator: str | None = None,
                   add_classes: bool = False,
                   progress: Callable[[ImportReport], None] | None = None) -> ImportReport:
    """Import a dataset; bad rows are reported and skipped, good ones committed one by one.

    Args:
        store: where to import.
        fmt: ``folder``, ``vitaset`` or ``tvl``.
        src: the manifest, or the dataset's folder.
        operator: recorded as the importer.
        add_classes: let values unknown to an existing closed label set become new classes
            (default: such a row is refused, so a typo does not invent a class).
        progress: called after every row with the report so far.
    """
    if fmt not in _READERS:
        raise StorageError(f"unknown import format {fmt!r}; use one of {', '.join(FORMATS)}")
    src = Path(src)
    if not src.exists():
        raise StorageError(f"{src} does not exist")
    root, rows = _READERS[fmt](src)
    rows = list(rows)
    report = ImportReport()
    _prepare_label_sets(store, rows, add_classes=add_classes, operator=operator)
    for row in rows:
        report.rows += 1
        where = f"{row.source} line {row.line}"
        try:
            if "error" in row.meta:
                raise StorageError(row.meta["error"])
            if not row.rgb and not row.tactile:
                raise StorageError("neither an rgb nor a tactile image")
            data = {}
            for key, rel, what in (("rgb", row.rgb, "rgb"), ("tactile", row.tactile, "tactile"),
                                   ("background", row.background, "tactile_background")):
                data[key] = _inside(root, rel, what).read_bytes() if rel else None
            sid, created = store.add_sample(
                rgb=data["rgb"], tactile=data["tactile"], background=data["background"],
                part=row.part, source="import", operator=operator, origin=where,
                meta=row.meta or None)
            written = 0
            for label_set, value in row.labels.items():
                written += store.set_label(sid, label_set, value, source="import",
                                           operator=operator, reason=f"import {where}")
        except StorageError as exc:
            report.errors.append(f"{where}: {exc}")
        else:
            report.added += created
            report.existing += not created
            report.labels_written += written
        if progress:
            progress(report)
    return report


def _prepare_label_sets(store: Store, rows: list[Row], *, add_classes: bool,
                        operator: str | None) -> None:
    values: dict[str, set[str]] = {}
    for r in rows:
        for k, v in r.labels.items():
            values.setdefault(k, set()).add(v)
    existing = {ls.name: ls for ls in store.label_sets()}
    for name, vals in values.items():
        if name not in existing:
            # A label set new to the store: its classes are what the dataset uses.
            store.create_label_set(name, [] if name in OPEN_VOCABULARY else sorted(vals),
                                   open_vocabulary=name in OPEN_VOCABULARY, operator=operator,
                                   description="created by import")
        elif add_classes and not existing[name].open_vocabulary:
            store.create_label_set(name, sorted(vals), exist_ok=True, operator=operator)
