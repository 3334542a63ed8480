"""Import (folder manifest, VitaSim, TVL) and export (jsonl, parquet), against a real store."""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from sqlalchemy import func, select

from app.services import read_clip_for_store
from storage.errors import StorageError
from storage.exporters import export
from storage.importers import import_dataset
from storage.models import Blob, Label, Sample
from storage.repository import Store
from tests.storage.conftest import png_bytes


def jpeg_bytes(seed: int, size: tuple[int, int] = (40, 32)) -> bytes:
    a = (np.random.default_rng(seed).random((size[1], size[0], 3)) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "JPEG", quality=90)
    return buf.getvalue()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write(path: Path, data: bytes) -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return data


def _manifest(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def _label_rows(store: Store) -> int:
    with store.session() as s:
        return s.scalar(select(func.count()).select_from(Label))


def _samples(store: Store) -> list:
    return store.page_samples(per_page=1000).items


def _by_images(store: Store) -> dict[tuple, object]:
    return {(v.rgb_sha, v.tactile_sha, v.background_sha): v for v in _samples(store)}


def _meta(store: Store) -> dict[int, dict | None]:
    with store.session() as s:
        return dict(s.execute(select(Sample.id, Sample.meta)).all())


# --------------------------------------------------------------------------- folder manifest

HEADER = ["rgb", "tactile", "tactile_background", "part_id", "hardness", "defect", "defect_v2"]


@pytest.fixture
def manifest_dir(tmp_path) -> tuple[Path, dict[str, bytes]]:
    root = tmp_path / "ds"
    img = {
        "a_rgb": _write(root / "a_rgb.png", png_bytes(1)),
        "a_tac": _write(root / "tac" / "a_tac.png", png_bytes(2)),
        "bg": _write(root / "tac" / "bg.png", png_bytes(3)),
        "b_rgb": _write(root / "b_rgb.jpg", jpeg_bytes(4)),
        "c_tac": _write(root / "tac" / "c_tac.png", png_bytes(5)),
        "d_tac": _write(root / "tac" / "d_tac.png", png_bytes(6)),
        "e_rgb": _write(root / "e_rgb.png", png_bytes(7)),
        "f_rgb": _write(root / "f_rgb.png", png_bytes(8)),
        "corrupt": _write(root / "corrupt.png", np.random.default_rng(9).bytes(300)),
    }
    _manifest(
        root / "manifest.csv",
        HEADER,
        [
            ["a_rgb.png", "tac/a_tac.png", "tac/bg.png", "P1", "Hard", "Normal", "Porosity"],  # 2
            ["b_rgb.jpg", "", "", "P2", "Soft", "", ""],  # 3: rgb only, one label
            ["", "tac/c_tac.png", "", "P3", "", "Scratch", "Normal"],  # 4: tactile only
            ["missing.png", "tac/a_tac.png", "", "P4", "Hard", "Crack", ""],  # 5: missing file
            ["corrupt.png", "tac/d_tac.png", "", "P5", "Soft", "Normal", ""],  # 6: corrupt rgb
            ["", "", "", "P6", "Hard", "Normal", ""],  # 7: no image at all
            ["../../etc/passwd", "tac/a_tac.png", "", "P7", "Hard", "Normal", ""],  # 8: traversal
            [str(root / "e_rgb.png"), "", "", "P8", "Hard", "", ""],  # 9: absolute (and exists)
            ["e_rgb.png", "", "", "P9", "Hard", "Normal", "", "extra"],  # 10: too many cells
            ["f_rgb.png", "corrupt.png", "", "P10", "Soft", "", ""],  # 11: corrupt tactile
        ],
    )
    return root, img


def test_folder_manifest_imports_good_rows_and_reports_bad_ones(store, manifest_dir) -> None:
    root, img = manifest_dir
    report = import_dataset(store, "folder", root, operator="importer")
    assert report.rows == 10
    assert (report.added, report.existing, report.labels_written) == (3, 0, 6)
    expected = {
        5: "rgb file 'missing.png' does not exist",
        6: "RGB image is not an image",
        7: "neither an rgb nor a tactile image",
        8: "rgb path '../../etc/passwd' leaves the manifest's folder",
        9: "is absolute",
        10: "more cells than columns",
        11: "tactile image is not an image",
    }
    assert len(report.errors) == len(expected), report.errors
    for err, (line, reason) in zip(report.errors, expected.items(), strict=True):
        assert err.startswith(f"manifest.csv line {line}: "), err
        assert reason in err, err
    assert report.as_dict()["failed"] == 7

    views = _by_images(store)
    assert set(views) == {
        (sha(img["a_rgb"]), sha(img["a_tac"]), sha(img["bg"])),
        (sha(img["b_rgb"]), None, None),
        (None, sha(img["c_tac"]), None),
    }
    a = views[(sha(img["a_rgb"]), sha(img["a_tac"]), sha(img["bg"]))]
    b = views[(sha(img["b_rgb"]), None, None)]
    c = views[(None, sha(img["c_tac"]), None)]
    assert (a.part, a.source, a.operator) == ("P1", "import", "importer")
    assert a.origin == "manifest.csv line 2" and c.origin == "manifest.csv line 4"
    assert a.labels == {"hardness": "Hard", "defect": "Normal", "defect_v2": "Porosity"}
    assert b.labels == {"hardness": "Soft"}  # empty cells are no label
    assert c.labels == {"defect": "Scratch", "defect_v2": "Normal"}
    assert store.image(a.background_sha) == img["bg"]
    assert store.image(b.rgb_sha) == img["b_rgb"]
    hist = store.label_history(a.id, "defect")
    assert [(e.value, e.source, e.operator) for e in hist] == [("Normal", "import", "importer")]

    # Nothing half-stored for the bad rows: no sample, no label, no blob row.
    assert _label_rows(store) == 6
    assert store.referenced_blobs() == {sha(img[k]) for k in ("a_rgb", "a_tac", "bg", "b_rgb", "c_tac")}
    assert {v.part for v in views.values()} == {"P1", "P2", "P3"}

    # The label sets hold the classes the (readable) rows use; a new set name is just a column.
    sets = {ls.name: ls for ls in store.label_sets()}
    assert set(sets) == {"hardness", "defect", "defect_v2"}
    assert set(sets["hardness"].classes) == {"Hard", "Soft"}
    assert set(sets["defect"].classes) == {"Normal", "Scratch"}  # "Crack" was on a missing row
    assert set(sets["defect_v2"].classes) == {"Normal", "Porosity"}
    assert not any(ls.open_vocabulary for ls in sets.values())

    # Importing the same files again adds nothing.
    again = import_dataset(store, "folder", root / "manifest.csv", operator="importer")
    assert (again.rows, again.added, again.existing, again.labels_written) == (10, 0, 3, 0)
    assert again.errors == report.errors
    assert len(_samples(store)) == 3 and _label_rows(store) == 6


def test_unknown_class_of_a_closed_set_is_refused_per_row(store, tmp_path) -> None:
    store.create_label_set("defect", ["Normal", "Scratch"])
    root = tmp_path / "new"
    g = _write(root / "g.png", png_bytes(20))
    h = _write(root / "h.png", png_bytes(21))
    _manifest(
        root / "manifest.csv",
        ["rgb", "tactile", "part_id", "defect", "hardness"],
        [
            ["g.png", "", "G", "Bubble", "Hard"],
            ["h.png", "", "H", "Normal", "Soft"],
        ],
    )
    report = import_dataset(store, "folder", root)
    assert (report.added, report.labels_written) == (1, 2)
    assert len(report.errors) == 1
    assert report.errors[0].startswith("manifest.csv line 2: ")
    assert "unknown class 'Bubble' in label set 'defect'" in report.errors[0]
    # It names the value and the flag, not every known class (issue 27: 69 lines each listed them).
    assert "--add-classes" in report.errors[0] and "Scratch" not in report.errors[0]
    assert store.label_set("defect").classes == ("Normal", "Scratch")  # no class invented
    # The refused row left nothing: no sample, no labels (not even its valid hardness).
    assert [v.rgb_sha for v in _samples(store)] == [sha(h)]
    assert _label_rows(store) == 2
    assert sha(g) not in store.referenced_blobs()

    fixed = import_dataset(store, "folder", root, add_classes=True)
    assert fixed.errors == []
    assert (fixed.added, fixed.existing, fixed.labels_written) == (1, 1, 2)
    assert store.label_set("defect").classes == ("Normal", "Scratch", "Bubble")
    new = next(v for v in _samples(store) if v.rgb_sha == sha(g))
    assert new.labels == {"defect": "Bubble", "hardness": "Hard"}


def test_bad_label_cells_are_refused_per_row_not_for_the_whole_import(sqlite_store, tmp_path) -> None:
    root = tmp_path / "cells"
    _write(root / "a.png", png_bytes(30))
    _write(root / "b.png", png_bytes(31))
    _write(root / "c.png", png_bytes(32))
    _manifest(
        root / "manifest.csv",
        ["rgb", "tactile", "part_id", "defect", "material"],
        [
            ["a.png", "", "A", "x" * 200, ""],  # too long for a class name
            ["b.png", "", "B", "Normal", "y" * 600],  # too long for any label value
            ["c.png", "", "C", "Normal", "smooth, glossy"],
        ],
    )
    report = import_dataset(sqlite_store, "folder", root)
    assert report.added == 1 and len(report.errors) == 2, report.errors
    assert report.errors[0].startswith("manifest.csv line 2: ")
    assert report.errors[1].startswith("manifest.csv line 3: ")
    assert [v.labels for v in _samples(sqlite_store)] == [{"defect": "Normal", "material": "smooth, glossy"}]
    assert sqlite_store.label_set("defect").classes == ("Normal",)
    assert sqlite_store.label_set("material").open_vocabulary


def test_import_refuses_what_is_not_a_dataset(sqlite_store, tmp_path) -> None:
    with pytest.raises(StorageError, match="does not exist"):
        import_dataset(sqlite_store, "folder", tmp_path / "nope")
    with pytest.raises(StorageError, match="unknown import format"):
        import_dataset(sqlite_store, "coco", tmp_path)
    with pytest.raises(StorageError, match=r"has no manifest\.csv"):
        import_dataset(sqlite_store, "folder", tmp_path)
    _manifest(tmp_path / "manifest.csv", ["image", "touch", "defect"], [["a.png", "b.png", "x"]])
    with pytest.raises(StorageError, match=r"lacks the column\(s\) rgb, tactile"):
        import_dataset(sqlite_store, "folder", tmp_path)
    with pytest.raises(StorageError, match="does not look like the TVL dataset"):
        import_dataset(sqlite_store, "tvl", tmp_path)
    latin1 = tmp_path / "latin1"
    latin1.mkdir()
    (latin1 / "manifest.csv").write_bytes("rgb,tactile,dur\xe9e\n".encode("latin-1"))
    with pytest.raises(StorageError, match="is not a readable CSV"):
        import_dataset(sqlite_store, "folder", latin1)
    (tmp_path / "ssvtp").mkdir()
    (tmp_path / "ssvtp" / "train.csv").write_bytes(b"url,tactile\n\xff\xfe,x\n")
    with pytest.raises(StorageError, match=r"cannot read ssvtp/train\.csv"):
        import_dataset(sqlite_store, "tvl", tmp_path)
    assert _samples(sqlite_store) == [] and sqlite_store.label_sets() == []


def test_manifest_header_with_spaces(sqlite_store, tmp_path) -> None:
    _write(tmp_path / "a.png", png_bytes(40))
    (tmp_path / "manifest.csv").write_text("rgb, tactile, part_id, defect\na.png,,A,Normal\n")
    report = import_dataset(sqlite_store, "folder", tmp_path)
    assert report.errors == [] and report.added == 1
    assert [(v.part, v.labels) for v in _samples(sqlite_store)] == [("A", {"defect": "Normal"})]


# --------------------------------------------------------------------------- VitaSim


@pytest.fixture(scope="module")
def vitaset(tmp_path_factory) -> Path:
    from vitatouch.sim.writer import SimConfig, write_dataset

    out = tmp_path_factory.mktemp("vitaset") / "ds"
    write_dataset(out, SimConfig(objects=4, pairs_per_object=1, workers=1, baselines=False), progress=False)
    return out


def test_vitaset_import(sqlite_store, vitaset) -> None:
    pairs = [json.loads(line) for line in (vitaset / "pairs.jsonl").read_text().splitlines()]
    report = import_dataset(sqlite_store, "vitaset", vitaset, clip_reader=read_clip_for_store)
    assert report.errors == []
    assert (report.rows, report.added) == (4, 4)
    views = {v.rgb_sha: v for v in _samples(sqlite_store)}
    meta = _meta(sqlite_store)
    assert len(views) == 4
    for p in pairs:
        v = views[sha((vitaset / p["rgb"]).read_bytes())]
        assert v.tactile_sha == sha((vitaset / p["tactile"]).read_bytes())
        assert v.background_sha == sha((vitaset / p["tactile_background"]).read_bytes())
        assert v.part == p["object_id"]
        assert v.labels == p["labels"]
        assert {"hardness", "roughness", "material", "defect"} <= set(v.labels)
        assert meta[v.id] == {"split": p["split"], "pair_id": p["pair_id"], "dataset": "vitasim"}
        if p.get("tactile_clip"):  # the press, beside its contact frame
            frames = [f for f in (vitaset / p["tactile_clip"]).iterdir() if f.name != "clip.json"]
            assert v.clip is not None and v.clip["frames"] == len(frames) and v.clip["format"] == "frames"
        else:
            assert v.clip is None
    assert sqlite_store.label_set("material").open_vocabulary
    for name in ("hardness", "roughness", "defect", "defect_presence"):
        ls = sqlite_store.label_set(name)
        assert not ls.open_vocabulary
        assert set(ls.classes) == {p["labels"][name] for p in pairs}
    again = import_dataset(sqlite_store, "vitaset", vitaset, clip_reader=read_clip_for_store)
    assert (again.added, again.existing, again.labels_written) == (0, 4, 0)


# --------------------------------------------------------------------------- TVL


@pytest.fixture
def tvl_tree(tmp_path) -> tuple[Path, dict[str, bytes]]:
    root = tmp_path / "tvl"
    ss = root / "ssvtp"
    img: dict[str, bytes] = {}
    for i in range(3):
        img[f"ss{i}_rgb"] = _write(ss / "images_rgb" / f"image_{i}_rgb.jpg", jpeg_bytes(100 + i))
        img[f"ss{i}_tac"] = _write(ss / "images_tac" / f"image_{i}_tac.jpg", jpeg_bytes(200 + i))
        (ss / "text").mkdir(exist_ok=True)
        (ss / "text" / f"labels_{i}.txt").write_text(f"from file {i}\n")
    (ss / "text" / "labels_1.txt").write_text("rough, matte, fibrous\n")
    head = ["url", "tactile", "caption"]
    _manifest(
        ss / "train.csv",
        head,
        [
            ["images_rgb/image_0_rgb.jpg", "images_tac/image_0_tac.jpg", "smooth, glossy, patterned"],
            ["images_rgb/image_1_rgb.jpg", "images_tac/image_1_tac.jpg", ""],  # caption from text/
        ],
    )
    _manifest(
        ss / "test.csv", head, [["images_rgb/image_2_rgb.jpg", "images_tac/image_2_tac.jpg", "hard, cold"]]
    )

    d1 = root / "hct" / "data1"
    ep0, ep1 = "0-1702507215.6", "1-1702507342.9"
    for e, (ep, frames) in enumerate(((ep0, ("225-0.035", "226-0.041")), (ep1, ("90-0.020",)))):
        img[f"{ep}/bg"] = _write(d1 / ep / "background.jpg", jpeg_bytes(500 + e))
        for k, fr in enumerate(frames):
            img[f"{ep}/vision/{fr}"] = _write(d1 / ep / "vision" / f"{fr}.jpg", jpeg_bytes(300 + 10 * e + k))
            img[f"{ep}/tactile/{fr}"] = _write(
                d1 / ep / "tactile" / f"{fr}.jpg", jpeg_bytes(400 + 10 * e + k)
            )
    (d1 / "contact.json").write_text(json.dumps([f"{ep0}/tactile/225-0.035.jpg"]))
    (d1 / "not_contact.json").write_text("[]")
    _manifest(
        d1 / "train.csv",
        ["vision", "tactile", "background", "caption"],
        [
            [
                f"{ep0}/vision/225-0.035.jpg",
                f"{ep0}/tactile/225-0.035.jpg",
                f"{ep0}/background.jpg",
                "soft, squishy",
            ],
            # TVL issue #9: the vision and tactile folders swapped in the CSV.
            [
                f"{ep0}/tactile/226-0.041.jpg",
                f"{ep0}/vision/226-0.041.jpg",
                f"{ep0}/background.jpg",
                "soft, smooth",
            ],
            [
                f"{ep1}/vision/90-0.020.jpg",
                f"{ep1}/tactile/90-0.020.jpg",
                f"{ep1}/background.jpg",
                "hard, metallic",
            ],
        ],
    )
    return root, img


def test_tvl_import(sqlite_store, tvl_tree) -> None:
    root, img = tvl_tree
    report = import_dataset(sqlite_store, "tvl", root)
    assert report.errors == []
    assert (report.rows, report.added, report.labels_written) == (6, 6, 6)
    views = {v.rgb_sha: v for v in _samples(sqlite_store)}
    meta = _meta(sqlite_store)

    def get(key: str):
        return views[sha(img[key])]

    ss = {i: get(f"ss{i}_rgb") for i in range(3)}
    for i, v in ss.items():
        assert v.tactile_sha == sha(img[f"ss{i}_tac"]) and v.background_sha is None
        assert v.part is None  # ssvtp has no episodes: its pairs are not one part
    assert ss[0].labels == {"material": "smooth, glossy, patterned"}
    assert ss[1].labels == {"material": "rough, matte, fibrous"}  # from text/labels_1.txt
    assert ss[2].labels == {"material": "hard, cold"}
    assert meta[ss[0].id] == {"split": "train", "dataset": "tvl/ssvtp"}
    assert meta[ss[2].id] == {"split": "test", "dataset": "tvl/ssvtp"}

    ep0, ep1 = "0-1702507215.6", "1-1702507342.9"
    normal = get(f"{ep0}/vision/225-0.035")
    assert normal.tactile_sha == sha(img[f"{ep0}/tactile/225-0.035"])
    assert normal.background_sha == sha(img[f"{ep0}/bg"])
    # The swapped row is un-swapped: the stored RGB is the vision image's bytes.
    swapped = get(f"{ep0}/vision/226-0.041")
    assert sqlite_store.image(swapped.rgb_sha) == img[f"{ep0}/vision/226-0.041"]
    assert sqlite_store.image(swapped.tactile_sha) == img[f"{ep0}/tactile/226-0.041"]
    assert swapped.labels == {"material": "soft, smooth"}
    other = get(f"{ep1}/vision/90-0.020")
    assert normal.part == swapped.part == f"tvl-data1-{ep0}"
    assert other.part == f"tvl-data1-{ep1}"
    assert meta[other.id] == {"split": "train", "dataset": "tvl/data1"}
    assert sqlite_store.label_set("material").open_vocabulary

    again = import_dataset(sqlite_store, "tvl", root)
    assert (again.added, again.existing, again.labels_written) == (0, 6, 0)


# --------------------------------------------------------------------------- export


def _populate(store: Store) -> dict[str, int]:
    store.create_label_set("defect", ["Normal", "Scratch", "Dent"])
    store.create_label_set("hardness", ["Soft", "Hard"])
    store.create_label_set("material", open_vocabulary=True)
    a, _ = store.add_sample(
        rgb=png_bytes(50),
        tactile=png_bytes(51),
        background=png_bytes(52),
        part="P1",
        operator="ana",
        meta={"note": "first"},
    )
    b, _ = store.add_sample(rgb=jpeg_bytes(53), part="P2", operator="ana")
    c, _ = store.add_sample(tactile=png_bytes(54), part="P1", operator="bob")
    d, _ = store.add_sample(rgb=png_bytes(55), tactile=png_bytes(56), operator="bob")
    store.set_label(a, "defect", "Scratch", operator="ana")
    store.set_label(a, "defect", "Dent", operator="bob", reason="deeper")  # history of two
    store.set_label(a, "hardness", "Hard", operator="ana")
    store.set_label(a, "material", "metallic, brushed", operator="ana")
    store.set_label(b, "hardness", "Soft", operator="ana")
    store.set_label(d, "defect", "Scratch", operator="bob")
    store.set_label(d, "defect", None, operator="bob", reason="withdrawn")  # no current label
    conv = store.start_conversation(c, operator="bob")
    t1 = store.record_turn(
        conv,
        question="Any defect?",
        answer="Normal",
        task="defect",
        label="Normal",
        confidence=0.4,
        model_id="m@1",
    )
    store.record_turn(
        conv,
        question="How hard?",
        answer="Soft",
        task="hardness",
        label="Soft",
        confidence=0.9,
        model_id="m@1",
    )
    store.correct_turn(t1, "Scratch", operator="bob", new_label="Scratch", reason="visible")
    return {"a": a, "b": b, "c": c, "d": d, "turn": t1}


def test_jsonl_export_imports_back(store, tmp_path) -> None:
    ids = _populate(store)
    out = tmp_path / "export"
    summary = export(store, "jsonl", out)
    assert summary["samples"] == 4 and summary["corrections"] == 1
    assert summary["images_copied"] == 7
    rows = {r["sample_id"]: r for r in map(json.loads, (out / "samples.jsonl").read_text().splitlines())}
    assert set(rows) == {ids[k] for k in "abcd"}
    a = rows[ids["a"]]
    assert a["labels"] == {"defect": "Dent", "hardness": "Hard", "material": "metallic, brushed"}
    assert [(h["label_set"], h["value"]) for h in a["label_history"]] == [
        ("defect", "Scratch"),
        ("defect", "Dent"),
        ("hardness", "Hard"),
        ("material", "metallic, brushed"),
    ]
    assert a["meta"] == {"note": "first"}
    assert (out / a["rgb"]).read_bytes() == png_bytes(50)
    assert rows[ids["d"]]["labels"] == {}
    turns = rows[ids["c"]]["turns"]
    assert [t["answer"] for t in turns] == ["Normal", "Soft"]  # the model's answers
    assert [(c["old_answer"], c["new_answer"], c["operator"]) for c in turns[0]["corrections"]] == [
        ("Normal", "Scratch", "bob")
    ]
    assert turns[1]["corrections"] == []

    with Store(tmp_path / "fresh") as fresh:
        report = import_dataset(fresh, "folder", out)
        assert report.errors == [] and report.added == 4
        before = {k: v.labels for k, v in _by_images(store).items()}
        after = {k: v.labels for k, v in _by_images(fresh).items()}
        assert after == before
        assert before[(None, sha(png_bytes(54)), None)] == {"defect": "Scratch"}
        assert fresh.label_set("material").open_vocabulary
        assert {v.part for v in _samples(fresh)} == {"P1", "P2", None}


def test_parquet_export(store, tmp_path) -> None:
    import pandas as pd

    ids = _populate(store)
    out = tmp_path / "tables" / "station.parquet"
    summary = export(store, "parquet", out)
    assert summary["samples"] == 4 and summary["labels"] == 8 and summary["corrections"] == 1
    df = pd.read_parquet(out).set_index("sample_id")
    assert len(df) == 4 and sorted(df.index) == sorted(ids[k] for k in "abcd")
    assert {"label_defect", "label_hardness", "label_material", "n_corrections"} <= set(df.columns)
    assert df.loc[ids["a"], "label_defect"] == "Dent"
    assert df.loc[ids["c"], "label_defect"] == "Scratch"
    assert df.loc[ids["a"], "label_material"] == "metallic, brushed"
    assert pd.isna(df.loc[ids["b"], "label_defect"]) and pd.isna(df.loc[ids["d"], "label_defect"])
    assert df.loc[ids["b"], "label_hardness"] == "Soft"
    assert df["n_corrections"].to_dict() == {ids["a"]: 0, ids["b"]: 0, ids["c"]: 1, ids["d"]: 0}
    assert df.loc[ids["a"], "rgb_sha256"] == sha(png_bytes(50))
    assert pd.isna(df.loc[ids["c"], "rgb_sha256"])

    labels = pd.read_parquet(tmp_path / "tables" / "station.labels.parquet")
    hist = labels[(labels.sample_id == ids["a"]) & (labels.label_set == "defect")]
    assert list(hist["value"]) == ["Scratch", "Dent"]
    assert list(hist["operator"]) == ["ana", "bob"]
    withdrawn = labels[labels.sample_id == ids["d"]]
    assert withdrawn["value"].iloc[0] == "Scratch" and pd.isna(withdrawn["value"].iloc[-1])
    corr = pd.read_parquet(tmp_path / "tables" / "station.corrections.parquet")
    assert len(corr) == 1
    row = corr.iloc[0]
    assert (row.turn_id, row.sample_id, row.model_answer, row.new_answer, row.new_label) == (
        ids["turn"],
        ids["c"],
        "Normal",
        "Scratch",
        "Scratch",
    )
    assert not list(out.parent.glob("*.tmp"))


def test_export_refuses_a_file_in_the_way(sqlite_store, tmp_path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(StorageError, match="is a file"):
        export(sqlite_store, "jsonl", blocker)
    with pytest.raises(StorageError, match="is a file"):
        export(sqlite_store, "jsonl", blocker / "sub")
    with pytest.raises(StorageError, match="is a file"):
        export(sqlite_store, "parquet", blocker / "x.parquet")
    with pytest.raises(StorageError, match="unknown export format"):
        export(sqlite_store, "csv", tmp_path / "x")


def test_empty_store_exports(sqlite_store, tmp_path) -> None:
    import pandas as pd

    assert export(sqlite_store, "jsonl", tmp_path / "j")["samples"] == 0
    assert (tmp_path / "j" / "manifest.csv").read_text().startswith("rgb,tactile")
    assert export(sqlite_store, "parquet", tmp_path / "p.parquet")["samples"] == 0
    assert len(pd.read_parquet(tmp_path / "p.parquet")) == 0


def test_blob_rows_follow_imports(sqlite_store, tmp_path) -> None:
    # One image shared by two rows is one blob row and one file.
    root = tmp_path / "shared"
    _write(root / "x.png", png_bytes(60))
    _write(root / "t1.png", png_bytes(61))
    _write(root / "t2.png", png_bytes(62))
    _manifest(root / "manifest.csv", ["rgb", "tactile"], [["x.png", "t1.png"], ["x.png", "t2.png"]])
    report = import_dataset(sqlite_store, "folder", root)
    assert report.added == 2
    with sqlite_store.session() as s:
        assert s.scalar(select(func.count()).select_from(Blob)) == 3


@pytest.mark.parametrize("fmt", ["jsonl", "parquet"])
def test_export_reports_progress_up_to_every_sample(sqlite_store, tmp_path, fmt) -> None:
    for i in range(3):
        sqlite_store.add_sample(rgb=png_bytes(200 + i), part=f"P{i}")
    seen: list[tuple[int, int]] = []
    target = tmp_path / ("out.parquet" if fmt == "parquet" else "out")
    export(sqlite_store, fmt, target, progress=lambda done, total: seen.append((done, total)))
    assert seen[0] == (0, 3) and seen[-1] == (3, 3)
