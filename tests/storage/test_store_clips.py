"""Press clips in the store: a video and a frame folder import, store, export and come back
identical; a bad clip is its row's one-line error and stores nothing."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from sqlalchemy import func, inspect, select, text

from app.services import read_clip_for_store
from storage import db
from storage.backup import backup
from storage.errors import StorageError
from storage.exporters import export
from storage.importers import import_dataset, vitaset_rows
from storage.models import Blob, Sample
from storage.repository import Store, content_key
from tests.storage.conftest import png_bytes
from vitatouch.tactile.clip import for_store, pack_files


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _frames(n: int, seed: int, size: tuple[int, int] = (64, 64)) -> list[np.ndarray]:
    """A press: a blob that grows frame by frame on a textured background (RGB uint8)."""
    w, h = size
    rng = np.random.default_rng(seed)
    base = (rng.random((h, w, 3)) * 120 + 60).astype(np.uint8)
    yy, xx = np.mgrid[:h, :w]
    out = []
    for i in range(n):
        r = 3 + i * min(w, h) / (2.5 * max(n, 1))
        f = base.copy()
        f[(yy - h / 2) ** 2 + (xx - w / 2) ** 2 < r * r] = (200, 40 + 10 * i % 200, 90)
        out.append(f)
    return out


def _write_avi(path: Path, frames: list[np.ndarray], fps: float = 25.0) -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path.read_bytes()


def _write_folder(folder: Path, frames: list[np.ndarray], ext: str = "png") -> dict[str, bytes]:
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"frame_{i}.{ext}"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return _files(folder)


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _manifest(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _decode(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _blob_files(store: Store) -> set[str]:
    return set(store.blobs)


def _sample_count(store: Store) -> int:
    with store.session(write=False) as s:
        return s.scalar(select(func.count()).select_from(Sample))


def _clip_dataset(root: Path) -> dict:
    """A folder dataset: a video press, a PNG frame folder, a JPEG folder beside its contact
    frame (VitaSim's layout), and a pair with one frame and no clip."""
    root.mkdir(parents=True)
    for i in range(4):
        (root / f"rgb{i}.png").write_bytes(png_bytes(500 + i, (48, 40)))
    video = _write_avi(root / "clips" / "press.avi", _frames(8, 1))
    folder = _write_folder(root / "frames" / "press2", _frames(6, 2))
    jpegs = _write_folder(root / "tactile_clip" / "p3", _frames(5, 3), "jpg")
    (root / "tactile").mkdir()
    contact3 = jpegs["frame_4.jpg"]
    (root / "tactile" / "p3.jpg").write_bytes(contact3)
    (root / "tactile" / "p4.png").write_bytes(png_bytes(600))
    _manifest(
        root / "manifest.csv",
        ["rgb", "tactile", "tactile_background", "part_id", "tactile_clip", "hardness"],
        [
            ["rgb0.png", "clips/press.avi", "", "P1", "", "Soft"],
            ["rgb1.png", "frames/press2", "", "P2", "", "Hard"],
            ["rgb2.png", "tactile/p3.jpg", "", "P3", "tactile_clip/p3", "Soft"],
            ["rgb3.png", "tactile/p4.png", "", "P4", "", "Hard"],
        ],
    )
    return {"video": video, "folder": folder, "jpegs": jpegs, "contact3": contact3}


def _by_part(store: Store) -> dict:
    return {v.part: v for v in store.page_samples(per_page=100).items}


def test_clips_import_store_export_and_come_back_identical(store, tmp_path) -> None:
    src = tmp_path / "ds"
    made = _clip_dataset(src)
    report = import_dataset(store, "folder", src, clip_reader=read_clip_for_store)
    assert report.errors == [] and report.added == 4

    samples = _by_part(store)
    # The video keeps its own bytes; its contact frame (the last) is the tactile image.
    video, info = store.sample_clip(samples["P1"].id)
    assert video == made["video"]
    assert info == {
        "frames": 8,
        "fps": 25.0,
        "format": "video",
        "width": 64,
        "height": 64,
        "sha256": sha(made["video"]),
    }
    assert samples["P1"].clip == info
    assert store.image(samples["P1"].tactile_sha) == for_store(src / "clips" / "press.avi")[0]
    # The frame folder is stored as the container of its frames' own bytes; its contact frame
    # is the last PNG, pixel for pixel.
    container, info2 = store.sample_clip(samples["P2"].id)
    assert info2["format"] == "frames" and info2["frames"] == 6 and info2["fps"] is None
    with zipfile.ZipFile(io.BytesIO(container)) as z:
        assert json.loads(z.read("clip.json"))["names"] == [f"frame_{i}.png" for i in range(6)]
        assert {n: z.read(n) for n in z.namelist() if n != "clip.json"} == made["folder"]
    assert np.array_equal(
        _decode(store.image(samples["P2"].tactile_sha)), _decode(made["folder"]["frame_5.png"])
    )
    # A tactile_clip beside its contact frame: the frame is the one the row names.
    assert samples["P3"].tactile_sha == sha(made["contact3"])
    assert store.sample_clip(samples["P3"].id)[1]["frames"] == 5
    assert store.sample_clip(samples["P4"].id) is None and samples["P4"].clip is None
    assert store.get_sample(samples["P2"].id).clip == info2
    with store.session(write=False) as s:
        formats = {b.sha256: (b.format, b.width, b.height) for b in s.scalars(select(Blob))}
    assert formats[info["sha256"]] == ("clip-video", 64, 64)
    assert formats[info2["sha256"]] == ("clip-frames", 64, 64)

    out = tmp_path / "export"
    summary = export(store, "jsonl", out)
    assert summary["clips_copied"] == 3
    rows = {r["part"]: r for r in map(json.loads, (out / "samples.jsonl").read_text().splitlines())}
    assert rows["P1"]["tactile_clip"] == f"tactile_clip/{info['sha256']}.avi"
    assert (out / rows["P1"]["tactile_clip"]).read_bytes() == made["video"]
    assert (rows["P1"]["clip_frames"], rows["P1"]["clip_fps"]) == (8, 25.0)
    exported = _files(out / rows["P2"]["tactile_clip"])
    assert exported.pop("clip.json") and exported == made["folder"]
    exported3 = _files(out / rows["P3"]["tactile_clip"])
    assert exported3.pop("clip.json") and exported3 == made["jpegs"]
    assert rows["P4"]["tactile_clip"] is None and rows["P4"]["clip_frames"] is None
    with open(out / "manifest.csv", newline="") as f:
        manifest = {r["part_id"]: r for r in csv.DictReader(f)}
    assert manifest["P1"]["tactile_clip"] == rows["P1"]["tactile_clip"]
    assert manifest["P4"]["tactile_clip"] == ""

    # The export imports back as the same samples: into this store it adds nothing ...
    again = import_dataset(store, "folder", out, clip_reader=read_clip_for_store)
    assert again.errors == [] and (again.added, again.existing) == (0, 4)

    # ... and a fresh store gets the same images, clips and labels.
    def content(st: Store) -> set:
        return {
            (
                v.rgb_sha,
                v.tactile_sha,
                v.part,
                json.dumps(v.clip, sort_keys=True),
                json.dumps(v.labels, sort_keys=True),
            )
            for v in st.page_samples(per_page=100).items
        }

    with Store(tmp_path / "fresh") as fresh:
        back = import_dataset(fresh, "folder", out, clip_reader=read_clip_for_store)
        assert back.errors == [] and back.added == 4
        assert content(fresh) == content(store)
        for part, v in _by_part(fresh).items():
            assert fresh.sample_clip(v.id) == store.sample_clip(samples[part].id)


def test_a_bad_clip_is_one_line_and_stores_nothing(sqlite_store, tmp_path) -> None:
    root = tmp_path / "bad"
    root.mkdir()
    (root / "rgb.png").write_bytes(png_bytes(700))
    (root / "rgb_bad.png").write_bytes(png_bytes(701))
    (root / "contact.png").write_bytes(png_bytes(702))
    (root / "empty.avi").write_bytes(b"")
    good = _write_avi(root / "good.avi", _frames(4, 9))
    (root / "corrupt.avi").write_bytes(
        good[:12] + bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8))
    )
    (root / "none").mkdir()
    many = root / "thousand"
    many.mkdir()
    tiny = png_bytes(703, (32, 32))
    for i in range(1000):
        (many / f"{i:04d}.png").write_bytes(tiny)
    _write_avi(root / "thousand.avi", [np.zeros((32, 32, 3), np.uint8)] * 1000)
    mixed = root / "mixed"
    _write_folder(mixed, _frames(3, 4))
    cv2.imwrite(str(mixed / "frame_9.png"), np.zeros((48, 48, 3), np.uint8))
    _write_folder(root / "badindex", _frames(2, 4))
    (root / "badindex" / "clip.json").write_text('{"fps": 25,')
    _manifest(
        root / "manifest.csv",
        ["rgb", "tactile", "part_id", "tactile_clip"],
        [
            ["rgb_bad.png", "corrupt.avi", "B1", ""],  # line 2
            ["rgb_bad.png", "empty.avi", "B2", ""],
            ["rgb_bad.png", "none", "B3", ""],
            ["rgb_bad.png", "thousand", "B4", ""],
            ["rgb_bad.png", "thousand.avi", "B5", ""],
            ["rgb_bad.png", "mixed", "B6", ""],
            ["rgb_bad.png", "contact.png", "B7", "corrupt.avi"],  # beside its contact frame
            ["rgb_bad.png", "badindex", "B8", ""],
            ["rgb.png", "good.avi", "G1", ""],  # line 10
        ],
    )
    report = import_dataset(sqlite_store, "folder", root, clip_reader=read_clip_for_store)
    assert report.added == 1 and len(report.errors) == 8
    for err in report.errors:
        assert "\n" not in err and str(root) not in err, err
    why = dict(e.split(": ", 1) for e in report.errors)
    assert "decoded" in why["manifest.csv line 2"] or "read" in why["manifest.csv line 2"]
    assert "empty" in why["manifest.csv line 3"]
    assert "no image frames" in why["manifest.csv line 4"]
    assert "1000 frames" in why["manifest.csv line 5"] and "at most 300" in why["manifest.csv line 5"]
    assert "1000 frames" in why["manifest.csv line 6"]
    assert "different sizes" in why["manifest.csv line 7"]
    assert "corrupt.avi" in why["manifest.csv line 8"]
    assert "damaged clip.json" in why["manifest.csv line 9"]
    # Nothing of a bad row is stored: no sample, no blob file (not its rgb, not its contact frame).
    assert _sample_count(sqlite_store) == 1
    (g,) = sqlite_store.page_samples().items
    assert _blob_files(sqlite_store) == {g.rgb_sha, g.tactile_sha, g.clip["sha256"]}
    assert sha(png_bytes(701)) not in _blob_files(sqlite_store)


def test_without_a_clip_reader_a_clip_row_is_refused_in_one_line(sqlite_store, tmp_path) -> None:
    root = tmp_path / "ds"
    made = _clip_dataset(root)
    report = import_dataset(sqlite_store, "folder", root)
    assert report.added == 1  # the pair without a clip
    assert len(report.errors) == 3
    for err in report.errors:
        assert "\n" not in err and "this import cannot read press clips" in err
    assert _blob_files(sqlite_store) == {sha(png_bytes(503, (48, 40))), sha(png_bytes(600))}
    assert sha(made["video"]) not in _blob_files(sqlite_store)


def test_clip_paths_stay_inside_the_dataset(sqlite_store, tmp_path) -> None:
    outside = tmp_path / "outside"
    _write_folder(outside, _frames(3, 5))
    root = tmp_path / "ds"
    root.mkdir()
    (root / "rgb.png").write_bytes(png_bytes(710))
    linked = root / "linked"
    linked.mkdir()
    (linked / "frame_0.png").symlink_to(outside / "frame_0.png")
    _manifest(
        root / "manifest.csv",
        ["rgb", "tactile", "tactile_clip"],
        [
            ["rgb.png", "../outside", ""],
            ["rgb.png", "linked", ""],
            ["rgb.png", "", "/etc"],
            ["rgb.png", "", "rgb.png"],
        ],
    )
    report = import_dataset(sqlite_store, "folder", root, clip_reader=read_clip_for_store)
    assert report.added == 0 and len(report.errors) == 4
    assert "leaves the manifest's folder" in report.errors[0]
    assert "a link out of" in report.errors[1]
    assert "absolute" in report.errors[2]
    assert "not a press clip" in report.errors[3]
    assert _blob_files(sqlite_store) == set()


def test_the_store_checks_a_clip_before_writing_anything(store) -> None:
    video = _write_avi_bytes(_frames(3, 6))
    info = {"frames": 3, "fps": 25.0, "width": 64, "height": 64, "format": "video"}
    contact = png_bytes(720, (64, 64))
    frames = [(f"{i}.png", png_bytes(730 + i, (64, 64))) for i in range(2)]
    container = pack_files(frames, fps=30.0)
    no_index = io.BytesIO()
    with zipfile.ZipFile(no_index, "w") as z:
        z.writestr("0.png", frames[0][1])
    missing = io.BytesIO()
    with zipfile.ZipFile(missing, "w") as z:
        z.writestr("clip.json", json.dumps({"names": ["0.png", "1.png"]}))
        z.writestr("0.png", frames[0][1])
    bad = [
        ({"tactile_clip": video, "clip_info": info}, "needs its tactile image"),
        ({"tactile": contact, "tactile_clip": b"", "clip_info": info}, "empty"),
        ({"tactile": contact, "tactile_clip": png_bytes(1), "clip_info": info}, "neither a video"),
        ({"tactile": contact, "tactile_clip": video}, "without its info"),
        ({"tactile": contact, "tactile_clip": video, "clip_info": {**info, "frames": 0}}, "at least 1"),
        ({"tactile": contact, "tactile_clip": video, "clip_info": {**info, "frames": 1000}}, "at most 300"),
        ({"tactile": contact, "tactile_clip": video, "clip_info": {**info, "fps": -1}}, "frame rate"),
        (
            {"tactile": contact, "tactile_clip": no_index.getvalue(), "clip_info": info},
            "without its clip.json",
        ),
        (
            {"tactile": contact, "tactile_clip": missing.getvalue(), "clip_info": info},
            "lacks its frame '1.png'",
        ),
        ({"tactile": contact, "tactile_clip": container[:-30], "clip_info": info}, "damaged"),
        (
            {"tactile": contact, "tactile_clip": container, "clip_info": info},
            "holds 2 frames but its info says 3",
        ),
        ({"tactile": contact, "clip_info": info}, "without a tactile clip"),
    ]
    for kwargs, message in bad:
        with pytest.raises(StorageError, match=message) as caught:
            store.add_sample(rgb=png_bytes(721), part="X", **kwargs)
        assert "\n" not in str(caught.value)
    assert _blob_files(store) == set() and _sample_count(store) == 0

    sid, created = store.add_sample(
        tactile=contact,
        tactile_clip=container,
        clip_info={**info, "frames": 2, "fps": 30.0, "format": "frames"},
    )
    assert created
    assert store.sample_clip(sid) == (
        container,
        {"frames": 2, "fps": 30.0, "format": "frames", "width": 64, "height": 64, "sha256": sha(container)},
    )
    # The clip is part of the sample's identity: the same frame with another clip, or none, is
    # another sample; the same frame and clip again is the same one.
    args = {"tactile": contact, "source": "import"}
    first, _ = store.add_sample(**args, tactile_clip=video, clip_info=info)
    assert store.add_sample(**args, tactile_clip=video, clip_info=info) == (first, False)
    assert store.add_sample(**args)[0] != first
    assert store.add_sample(**args, tactile_clip=container, clip_info={**info, "frames": 2})[0] != first


def _write_avi_bytes(frames: list[np.ndarray]) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return _write_avi(Path(tmp) / "c.avi", frames)


def test_content_key_without_a_clip_is_unchanged() -> None:
    a, b = "a" * 64, "b" * 64
    assert content_key(a, b, None, "P1") == sha(f"{a}|{b}||P1".encode())
    assert content_key(a, b, None, "P1", None) == content_key(a, b, None, "P1")
    assert content_key(a, b, None, "P1", "c" * 64) != content_key(a, b, None, "P1")


def test_an_existing_database_upgrades_and_keeps_its_keys(tmp_path) -> None:
    # A station's database from before clips (revision 0004), with an imported sample.
    data = tmp_path / "data"
    data.mkdir()
    engine = db.make_engine(db.default_url(data))
    db.upgrade(engine, "0004")
    rgb = png_bytes(740)
    key = content_key(sha(rgb), None, None, None)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO blobs (sha256, size, format, width, height, created_at) "
                "VALUES (:s, :n, 'png', 40, 32, '2027-01-01 00:00:00')"
            ),
            {"s": sha(rgb), "n": len(rgb)},
        )
        conn.execute(
            text(
                "INSERT INTO samples (content_key, rgb_sha, source, created_at) "
                "VALUES (:k, :s, 'import', '2027-01-01 00:00:00')"
            ),
            {"k": key, "s": sha(rgb)},
        )
    engine.dispose()
    with Store(data) as st:
        assert db.current_revision(st.engine) == "0005"
        (old,) = st.page_samples().items
        assert old.clip is None and st.sample_clip(old.id) is None
        # Its key still finds it: the same image imported again is the same sample.
        assert st.add_sample(rgb=rgb, source="import") == (old.id, False)
        with st.session(write=False) as s:
            fks = {
                fk["referred_table"]
                for fk in inspect(s.connection()).get_foreign_keys("samples")
                if fk["constrained_columns"] == ["tactile_clip_sha"]
            }
        assert fks == {"blobs"}
        db.downgrade(st.engine, "0004")
        cols = {c["name"] for c in inspect(st.engine).get_columns("samples")}
        assert not {"tactile_clip_sha", "clip_frames", "clip_fps"} & cols
        db.upgrade(st.engine)


def test_backup_and_sweep_keep_clip_blobs(sqlite_store, tmp_path) -> None:
    video = _write_avi_bytes(_frames(4, 7))
    sid, _ = sqlite_store.add_sample(
        tactile=png_bytes(750, (64, 64)),
        tactile_clip=video,
        clip_info={"frames": 4, "fps": 25.0, "width": 64, "height": 64},
    )
    assert sqlite_store.sweep(min_age_s=0) == {"orphan_files": [], "temp_files": []}
    assert sqlite_store.check()["orphan_files"] == []
    summary = backup(sqlite_store, tmp_path / "backup")
    assert summary["blobs"] == 2
    with Store(tmp_path / "backup") as restored:
        assert restored.sample_clip(sid) == sqlite_store.sample_clip(sid)


def test_parquet_export_carries_the_clip(sqlite_store, tmp_path) -> None:
    import pandas as pd

    video = _write_avi_bytes(_frames(4, 8))
    sid, _ = sqlite_store.add_sample(
        tactile=png_bytes(760, (64, 64)),
        tactile_clip=video,
        clip_info={"frames": 4, "fps": 25.0, "width": 64, "height": 64},
    )
    plain, _ = sqlite_store.add_sample(rgb=png_bytes(761))
    export(sqlite_store, "parquet", tmp_path / "t.parquet")
    df = pd.read_parquet(tmp_path / "t.parquet").set_index("sample_id")
    assert df.loc[sid, "tactile_clip_sha256"] == sha(video)
    assert (df.loc[sid, "clip_frames"], df.loc[sid, "clip_fps"]) == (4, 25.0)
    assert pd.isna(df.loc[plain, "tactile_clip_sha256"]) and pd.isna(df.loc[plain, "clip_frames"])


def test_vitaset_rows_take_the_clip_from_the_manifest_or_pairs(tmp_path) -> None:
    root = tmp_path / "vs"
    root.mkdir()
    _manifest(
        root / "manifest.csv",
        ["rgb", "tactile", "tactile_clip", "part_id"],
        [["rgb/a.jpg", "tactile/a.jpg", "tactile_clip/a", "A"], ["rgb/b.jpg", "tactile/b.jpg", "", "B"]],
    )
    (root / "pairs.jsonl").write_text(
        json.dumps({"rgb": "rgb/a.jpg", "pair_id": "a", "tactile_clip": "elsewhere/a"})
        + "\n"
        + json.dumps({"rgb": "rgb/b.jpg", "pair_id": "b", "tactile_clip": "tactile_clip/b"})
        + "\n"
    )
    _, rows = vitaset_rows(root)
    rows = list(rows)
    assert [(r.clip, r.meta["pair_id"]) for r in rows] == [("tactile_clip/a", "a"), ("tactile_clip/b", "b")]
    assert all("tactile_clip" not in r.labels for r in rows)


def test_cli_import_reads_clips_and_says_a_bad_one_in_one_line(tmp_path) -> None:
    from tests.storage.test_cli_store import vitatouch

    src = tmp_path / "ds"
    made = _clip_dataset(src)
    (src / "corrupt.avi").write_bytes(made["video"][:12] + b"\x00garbage" * 500)
    with open(src / "manifest.csv", "a", newline="") as f:
        csv.writer(f).writerow(["rgb0.png", "corrupt.avi", "", "P9", "", "Soft"])  # line 6
    data = tmp_path / "data"
    done = vitatouch("import", "--data-dir", str(data), "--format", "folder", str(src), cwd=tmp_path)
    assert done.returncode == 1, done.stderr
    assert json.loads(done.stdout)["added"] == 4
    lines = done.stderr.splitlines()
    assert len(lines) == 2, done.stderr  # the skipped row and the summary; no decoder chatter
    assert lines[0].startswith("vitatouch import: skipped manifest.csv line 6: tactile clip corrupt.avi")
    with Store(data) as st:
        assert sorted(v.clip["frames"] for v in st.page_samples().items if v.clip) == [5, 6, 8]
