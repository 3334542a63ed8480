"""Import datasets into the store: the ``folder`` manifest, VitaSim output, and the TVL layout.

Every format comes down to rows of (rgb, tactile, tactile_background, part, labels). A row is
all-or-nothing: its paths, part and labels are checked before anything of it is stored, then its
images are validated and its sample and labels written; or it is reported (with its line number
and why) and skipped while the rest still imports. Label classes come only from rows whose cells
and paths pass. Importing the same files again adds nothing: samples are found by their content,
and a label already current is not written twice. Paths must stay inside the dataset's folder
(for TVL, paths in a CSV are relative to that CSV's folder, as in the TVL loaders).

A touch may be a press clip: the folder manifest's ``tactile`` may name a video file (mp4, mov,
avi, mkv) or a folder of frames, whose contact frame becomes the sample's tactile image, or a
``tactile_clip`` column names the clip beside a ``tactile`` frame. Clips are decoded by the
``clip_reader`` the caller gives (the store decodes no video), and checked whole before anything
of their row is stored.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from storage.errors import StorageError
from storage.repository import Store, name_problem

BASE_COLUMNS = ("rgb", "tactile", "tactile_background", "part_id", "tactile_clip")
#: What a ``tactile`` or ``tactile_clip`` cell names when it is a press clip rather than one
#: image (a folder of frames is one too): videos, and the station's clip container.
CLIP_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".zip")
#: Decodes a press clip: path -> (its contact frame as PNG, the clip's bytes to store, its info
#: {"frames", "fps", "width", "height", "format"}); raises StorageError for a clip it refuses.
ClipReader = Callable[[Path], tuple[bytes, bytes, dict]]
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
    clip: str | None = None  # the tactile_clip cell: a press clip beside the tactile frame


@dataclass
class ImportReport:
    rows: int = 0
    added: int = 0
    existing: int = 0
    labels_written: int = 0
    errors: list[str] = field(default_factory=list)
    total: int = 0  # the rows the dataset has (rows: those done so far)

    def as_dict(self) -> dict:
        return {"rows": self.rows, "added": self.added, "existing": self.existing,
                "labels_written": self.labels_written, "failed": len(self.errors),
                "errors": self.errors[:50]}


def _inside(root: Path, rel: str, what: str, check=None) -> Path:
    """``root / rel``, refusing absolute paths and paths that climb out of ``root``; then
    ``check(full, base, rel, what)`` (default: it is a file) refuses what else it must."""
    rel = rel.strip()
    p = Path(rel)
    if p.is_absolute() or rel.startswith(("/", "\\")):
        raise StorageError(f"{what} path {rel!r} is absolute; paths must be relative to the "
                           "manifest's folder")
    try:
        base = root.resolve()
        full = (root / p).resolve()
        if not full.is_relative_to(base):
            raise StorageError(f"{what} path {rel!r} leaves the manifest's folder")
        (check or _a_file)(full, base, rel, what)
    except (OSError, ValueError) as exc:  # a NUL byte, a loop of links, a name too long
        raise StorageError(f"{what} path {rel!r} cannot be used ({exc})") from None
    return full


def _a_file(full: Path, base: Path, rel: str, what: str) -> None:
    if not full.is_file():
        raise StorageError(f"{what} file {rel!r} does not exist")


def _is_clip(path: Path) -> bool:
    return path.is_dir() or path.suffix.lower() in CLIP_SUFFIXES


def _a_clip(full: Path, base: Path, rel: str, what: str) -> None:
    """A video or container file, or a folder of frames none of whose files is a link out of
    the manifest's folder."""
    if full.is_dir():
        for f in full.iterdir():
            if f.is_file() and not f.resolve().is_relative_to(base):
                raise StorageError(f"{what} folder {rel!r} holds {f.name!r}, a link out of "
                                   "the manifest's folder")
    elif not full.is_file():
        raise StorageError(f"{what} {rel!r} does not exist")
    elif full.suffix.lower() not in CLIP_SUFFIXES:
        raise StorageError(f"{what} {rel!r} is not a press clip (a video: "
                           f"{', '.join(CLIP_SUFFIXES[:-1])}, or a folder of frames)")


def _read_manifest(path: Path) -> Iterator[Row]:
    try:
        f = open(path, newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise StorageError(f"cannot read {path}: {exc.strerror}") from None
    with f:
        reader = csv.DictReader(f)
        try:
            # "rgb, tactile" (a space after the comma, as spreadsheets write) is "tactile".
            header = reader.fieldnames = [(c or "").strip() for c in reader.fieldnames or []]
        except (csv.Error, UnicodeDecodeError) as exc:
            raise StorageError(f"{path.name} is not a readable CSV ({exc})") from None
        missing = [c for c in ("rgb", "tactile") if c not in header]
        if missing:
            raise StorageError(f"{path.name} lacks the column(s) {', '.join(missing)} (the "
                               "folder format has rgb and tactile, optionally "
                               "tactile_background and part_id, and a column per label set)")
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
                          {k: v for k, v in labels.items() if v},
                          clip=(row.get("tactile_clip") or "").strip() or None)
        except (csv.Error, UnicodeDecodeError) as exc:
            raise StorageError(f"{path.name} is not a readable CSV ({exc})") from None


def folder_rows(src: Path) -> tuple[Path, Iterator[Row]]:
    manifest = src / "manifest.csv" if src.is_dir() else src
    if not manifest.is_file():
        raise StorageError(f"{src} has no manifest.csv")
    if src.is_dir():
        _inside(src, "manifest.csv", "manifest")  # a link out of the folder is not its manifest
    return manifest.parent, _read_manifest(manifest)


def vitaset_rows(src: Path) -> tuple[Path, Iterator[Row]]:
    """VitaSim output: its manifest, plus split and pair id from pairs.jsonl as metadata (and
    the press clip a pair names there, where its manifest row names none)."""
    root, rows = folder_rows(src)
    meta: dict[str, dict] = {}
    clips: dict[str, str] = {}
    pairs = root / "pairs.jsonl"
    if pairs.is_file():
        pairs = _inside(root, "pairs.jsonl", "pairs.jsonl")
        for line in pairs.read_text().splitlines():
            try:
                p = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(p, dict):
                continue
            meta[p.get("rgb", "")] = {"split": p.get("split"), "pair_id": p.get("pair_id"),
                                      "dataset": "vitasim"}
            if isinstance(p.get("tactile_clip"), str) and p["tactile_clip"].strip():
                clips[p.get("rgb", "")] = p["tactile_clip"].strip()

    def gen() -> Iterator[Row]:
        for r in rows:
            r.meta.update(meta.get(r.rgb or "", {}))
            if r.clip is None and "error" not in r.meta:
                r.clip = clips.get(r.rgb or "")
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
            try:
                _inside(src, path.relative_to(src).as_posix(), "CSV")  # no link out of src
                yield from _tvl_csv(src, path)
            except (OSError, UnicodeDecodeError, csv.Error) as exc:
                raise StorageError(f"cannot read {path.relative_to(src)} ({exc})") from None

    return src, gen()


def _tvl_csv(src: Path, path: Path) -> Iterator[Row]:
    base = path.parent
    # The CSV's paths are relative to its own folder (ssvtp/, hct/data1/), not to src.
    prefix = base.relative_to(src).as_posix()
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
            return
        for row in reader:
            vis, tac = (row.get(v) or "").strip(), (row.get(t) or "").strip()
            back = (row.get(bg) or "").strip() if bg else ""
            # Some public rows have the two folders swapped (TVL issue #9).
            if "/tactile/" in f"/{vis}" and "/vision/" in f"/{tac}":
                vis, tac = tac, vis
            caption = (row.get(cap) or "").strip() if cap else ""
            if not caption:
                try:
                    caption = _ssvtp_caption(src, base, vis)
                except StorageError as exc:
                    yield Row(reader.line_num, f"{base.name}/{path.name}", None, None, None, None,
                              {}, {"error": str(exc)})
                    continue
            # hct frames live in per-episode folders (EPISODE/vision/FRAME.jpg): one
            # episode is one part. ssvtp's images_rgb/ is a folder of many parts.
            parts = Path(vis).parts
            episode = parts[0] if len(parts) >= 3 and parts[1] == "vision" else None
            yield Row(reader.line_num, f"{base.name}/{path.name}", _under(prefix, vis),
                      _under(prefix, tac), _under(prefix, back),
                      f"tvl-{base.name}-{episode}" if episode else None,
                      {"material": caption} if caption else {},
                      {"split": split, "dataset": f"tvl/{base.name}"})


def _under(prefix: str, rel: str) -> str | None:
    """``rel`` (relative to a CSV's folder) as a path relative to the dataset's root."""
    if not rel:
        return None
    if prefix in ("", ".") or Path(rel).is_absolute() or rel.startswith(("/", "\\")):
        return rel  # an absolute path is refused later, with its own message
    return f"{prefix}/{rel}"


def _ssvtp_caption(src: Path, base: Path, vision: str) -> str:
    """ssvtp keeps captions in text/labels_{id}.txt beside images_rgb/image_{id}_rgb.jpg. The
    file must lie in the dataset's folder ``src``, as every image must: a caption linked to a
    file outside would become a label any operator reads."""
    name = Path(vision).name
    if name.startswith("image_") and "_rgb" in name:
        ident = name[len("image_"):name.index("_rgb")]
        p = base / "text" / f"labels_{ident}.txt"
        if p.is_file():
            rel = p.relative_to(src).as_posix()
            return _inside(src, rel, "caption").read_text(errors="replace").strip()
    return ""


_READERS: dict[str, Callable[[Path], tuple[Path, Iterator[Row]]]] = {
    "folder": folder_rows, "vitaset": vitaset_rows, "tvl": tvl_rows}


def import_dataset(store: Store, fmt: str, src: str | Path, *, operator: str | None = None,
                   add_classes: bool = False,
                   progress: Callable[[ImportReport], None] | None = None,
                   clip_reader: ClipReader | None = None) -> ImportReport:
    """Import a dataset; bad rows are reported and skipped, good ones committed one by one.

    Args:
        store: where to import.
        fmt: ``folder``, ``vitaset`` or ``tvl``.
        src: the manifest, or the dataset's folder.
        operator: recorded as the importer.
        add_classes: let values unknown to an existing closed label set become new classes
            (default: such a row is refused, so a typo does not invent a class).
        progress: called after every row with the report so far.
        clip_reader: decodes the press clips rows name (see :data:`ClipReader`; the command
            line gives ``vitatouch.tactile.clip.for_store``); without one a row with a clip is
            refused.
    """
    if fmt not in _READERS:
        raise StorageError(f"unknown import format {fmt!r}; use one of {', '.join(FORMATS)}")
    src = Path(src)
    if not src.exists():
        raise StorageError(f"{src} does not exist")
    root, rows = _READERS[fmt](src)
    rows = list(rows)
    report = ImportReport(total=len(rows))
    # The cheap checks first (cells, paths, names), so that a row refused for them invents no
    # label classes; the images are checked when the row is stored.
    problems: dict[int, str] = {}
    files: dict[int, dict[str, Path | None]] = {}
    for i, row in enumerate(rows):
        try:
            files[i] = _row_files(root, row)
            if files[i]["clip"] is not None and clip_reader is None:
                raise StorageError("this import cannot read press clips; import the dataset "
                                   "with `vitatouch import`, which reads videos and frame "
                                   "folders")
        except StorageError as exc:
            problems[i] = str(exc)
    _prepare_label_sets(store, [r for i, r in enumerate(rows) if i not in problems],
                        add_classes=add_classes, operator=operator)
    label_sets = {ls.name: ls for ls in store.label_sets()}
    for i, row in enumerate(rows):
        report.rows += 1
        where = f"{row.source} line {row.line}"
        try:
            if i in problems:
                raise StorageError(problems[i])
            # Refuse a row's labels before its sample is stored: a row is all or nothing.
            _check_labels(row.labels, label_sets)
            data = {key: _read(path, key) for key, path in files[i].items() if key != "clip"}
            clip = clip_info = None
            if files[i]["clip"] is not None:
                contact, clip, clip_info = _read_clip(clip_reader, files[i]["clip"], root)
                if data["tactile"] is None:
                    data["tactile"] = contact  # the press's contact frame is the tactile image
            # One transaction for the sample and its labels: the row is stored whole or not.
            _, created, written = store.add_labelled_sample(
                rgb=data["rgb"], tactile=data["tactile"], background=data["background"],
                part=row.part, source="import", operator=operator, origin=where,
                meta=row.meta or None, labels=row.labels, label_source="import",
                label_reason=f"import {where}", tactile_clip=clip, clip_info=clip_info)
        except StorageError as exc:
            report.errors.append(f"{where}: {' '.join(str(exc).split())}")
        else:
            report.added += created
            report.existing += not created
            report.labels_written += written
        if progress:
            progress(report)
    return report


#: Lengths of the columns names and labels are stored in (see storage.models).
_MAX_SET_NAME, _MAX_VALUE = 80, 500


def _row_files(root: Path, row: Row) -> dict[str, Path | None]:
    """The row's image files (checked to exist inside ``root``); refuses a malformed row."""
    if "error" in row.meta:
        raise StorageError(row.meta["error"])
    if not row.rgb and not row.tactile:
        raise StorageError("neither an rgb nor a tactile image")
    if row.part and (problem := name_problem(row.part, "part_id")):
        raise StorageError(problem)
    tactile, clip = row.tactile, row.clip
    if tactile and _is_clip(root / tactile.strip()):
        if clip:
            raise StorageError("the row names two press clips (tactile and tactile_clip); give "
                               "tactile its contact frame or leave tactile_clip empty")
        tactile, clip = None, tactile  # the contact frame comes from the clip
    files = {key: _inside(root, rel, what) if rel else None
             for key, rel, what in (("rgb", row.rgb, "rgb"), ("tactile", tactile, "tactile"),
                                    ("background", row.background, "tactile_background"))}
    what = "tactile clip" if clip == row.tactile else "tactile_clip"
    files["clip"] = _inside(root, clip, what, _a_clip) if clip else None
    return files


def _read_clip(reader: ClipReader, path: Path, root: Path) -> tuple[bytes, bytes, dict]:
    """The reader's (contact frame, clip bytes, info); its refusal as one line that names the
    clip by its path in the dataset."""
    try:
        return reader(path)
    except StorageError as exc:
        message = " ".join(str(exc).split())
    except OSError as exc:
        message = f"cannot read the tactile clip {path.name} ({exc.strerror or exc})"
    for prefix in (str(root.resolve()), str(root)):
        message = message.replace(prefix + "/", "")
    raise StorageError(message) from None


def _read(path: Path | None, what: str) -> bytes | None:
    if path is None:
        return None
    try:
        return path.read_bytes()
    except OSError as exc:
        raise StorageError(f"cannot read the {what} file {path.name} ({exc.strerror})") from None


def _check_labels(labels: dict[str, str], label_sets: dict) -> None:
    for name, value in labels.items():
        ls = label_sets.get(name)
        if ls is None:
            raise StorageError(f"unknown label set {name!r}")
        if len(value) > _MAX_VALUE:
            raise StorageError(f"the {name} label is longer than {_MAX_VALUE} characters")
        if not ls.open_vocabulary and value not in ls.classes:
            problem = name_problem(value, f"the {name} value")
            raise StorageError(problem or (
                f"unknown class {value!r} in label set {name!r} (not one of its "
                f"{len(ls.classes)} classes; import with --add-classes to add it)"))


def _prepare_label_sets(store: Store, rows: list[Row], *, add_classes: bool,
                        operator: str | None) -> None:
    values: dict[str, set[str]] = {}
    for r in rows:
        for k, v in r.labels.items():
            values.setdefault(k, set()).add(v)
    existing = {ls.name: ls for ls in store.label_sets()}
    for name, vals in values.items():
        if name not in existing and (problem := name_problem(name, f"label set name {name!r}",
                                                              _MAX_SET_NAME)):
            raise StorageError(f"column {problem}")
        # Values that cannot be class names are left out; their rows are refused one by one.
        vals = {v for v in vals if name_problem(v, "class") is None}
        if name not in existing:
            # A label set new to the store: its classes are what the dataset uses.
            store.create_label_set(name, [] if name in OPEN_VOCABULARY else sorted(vals),
                                   open_vocabulary=name in OPEN_VOCABULARY, operator=operator,
                                   description="created by import")
        elif add_classes and not existing[name].open_vocabulary:
            store.create_label_set(name, sorted(vals), exist_ok=True, operator=operator)
