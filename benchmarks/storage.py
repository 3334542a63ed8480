"""Store figures: insert rate of sample pairs, and the review-queue and page queries at scale.

Insert: whole ``Store.add_sample`` calls (validate, hash, atomic fsynced blob writes, one
transaction) on 320x240 JPEG pairs. Queries: a database of ``rows`` samples (default 100,000)
with parts, operators, one turn each and defect labels on half of them, bulk-loaded; then the
median of repeated warm calls of the queries the app makes. Target: under 50 ms each.
"""

from __future__ import annotations

import io
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from sqlalchemy import insert

from storage.models import (
    Blob,
    Conversation,
    CurrentLabel,
    Label,
    LabelSource,
    Operator,
    Part,
    Role,
    Sample,
    Source,
    Turn,
    utcnow,
)
from storage.repository import SampleFilter, Store


def _jpeg(rng: np.random.Generator) -> bytes:
    base = rng.uniform(40, 200, 3)
    _, xx = np.mgrid[0:240, 0:320]
    img = base + 30 * np.sin(xx / rng.uniform(5, 40))[..., None] + rng.normal(0, 4, (240, 320, 3))
    buf = io.BytesIO()
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(buf, "JPEG", quality=90)
    return buf.getvalue()


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm the caches, as a running station is
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e3, 2)


def _populate(store: Store, rows: int, rng: np.random.Generator) -> None:
    now = utcnow()
    batch = 20_000
    with store.session() as s:
        s.execute(insert(Operator), [{"id": i + 1, "name": f"op{i}", "role": Role.operator,
                                      "created_at": now} for i in range(8)])
        s.execute(insert(Part), [{"id": i + 1, "name": f"part{i:04d}", "created_at": now}
                                 for i in range(2000)])
        s.execute(insert(Blob), [{"sha256": f"{i:064x}", "size": 1, "format": "jpeg",
                                  "width": 320, "height": 240, "created_at": now}
                                 for i in range(1, 201)])
    store.create_label_set("defect", ["Normal", "Scratch", "Dent"])
    ls_id = 1
    for start in range(0, rows, batch):
        ids = range(start + 1, min(rows, start + batch) + 1)
        with store.session() as s:
            s.execute(insert(Sample), [{
                "id": i, "rgb_sha": f"{(i % 200) + 1:064x}", "tactile_sha": f"{(i * 7 % 200) + 1:064x}",
                "part_id": int(rng.integers(1, 2001)), "operator_id": int(rng.integers(1, 9)),
                "source": Source.capture, "created_at": now} for i in ids])
            s.execute(insert(Conversation), [{"id": i, "sample_id": i, "created_at": now}
                                             for i in ids])
            conf = rng.random(len(ids))
            s.execute(insert(Turn), [{
                "id": i, "conversation_id": i, "question": "Any defect?", "answer": "Normal",
                "task": "defect", "label": "Normal", "confidence": float(c),
                "review_score": float(c) - (2.0 if c < 0.02 else 0.0), "created_at": now}
                for i, c in zip(ids, conf, strict=True)])
            labelled = [i for i in ids if i % 2 == 0]
            s.execute(insert(Label), [{
                "id": i, "sample_id": i, "label_set_id": ls_id,
                "value": ("Normal", "Scratch", "Dent")[i % 3], "source": LabelSource.import_,
                "created_at": now} for i in labelled])
            s.execute(insert(CurrentLabel), [{
                "sample_id": i, "label_set_id": ls_id, "label_id": i,
                "value": ("Normal", "Scratch", "Dent")[i % 3]} for i in labelled])


def run(*, quick: bool = False, rows: int | None = None) -> dict:
    rows = rows or (5_000 if quick else 100_000)
    inserts = 30 if quick else 300
    repeats = 5 if quick else 20
    rng = np.random.default_rng(0)
    out: dict = {"rows": rows}
    with tempfile.TemporaryDirectory(prefix="vt-bench-") as tmp:
        with Store(Path(tmp) / "ins") as store:
            pairs = [(_jpeg(rng), _jpeg(rng)) for _ in range(inserts)]
            t0 = time.perf_counter()
            for k, (a, b) in enumerate(pairs):
                store.add_sample(rgb=a, tactile=b, part=f"part{k % 20}", operator="bench",
                                 source="capture")
            dt_s = time.perf_counter() - t0
            out["insert"] = {"pairs": inserts, "seconds": round(dt_s, 2),
                             "pairs_per_s": round(inserts / dt_s, 1),
                             "bytes_per_pair": int(np.mean([len(a) + len(b) for a, b in pairs]))}
        with Store(Path(tmp) / "big") as store:
            t0 = time.perf_counter()
            _populate(store, rows, rng)
            store.optimize()  # what every Store open and close does on a running station
            out["populate_s"] = round(time.perf_counter() - t0, 1)
            queries = {
                "review_queue": lambda: store.review_queue(limit=50),
                "review_queue_by_part": lambda: store.review_queue(SampleFilter(part="part0042"),
                                                                   limit=50),
                "review_queue_by_operator": lambda: store.review_queue(
                    SampleFilter(operator="op3"), limit=50),
                "page_1": lambda: store.page_samples(per_page=50),
                "page_100": lambda: store.page_samples(per_page=50, page=100),
                "page_by_part": lambda: store.page_samples(SampleFilter(part="part0042")),
                "page_by_label": lambda: store.page_samples(
                    SampleFilter(label_set="defect", label_value="Dent")),
                "class_counts": lambda: store.class_counts("defect"),
            }
            out["queries_ms"] = {name: _median_ms(fn, repeats) for name, fn in queries.items()}
            out["target_ms"] = 50
            out["all_under_target"] = all(v < 50 for v in out["queries_ms"].values())
    return out
