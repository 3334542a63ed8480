"""The paper's defect-adaptation table, measured here (``vitatouch bench adapt``).

Data: a VitaSim defect set of objects not used in pretraining (``VITATOUCH_BENCH_DEFECT_DATA``,
else generated into a temporary folder: 120 objects x 7 pairs, seed 7, 80% defective, scratches
and dents). Three label spaces: 2 categories (``defect_presence``: Normal / Defective), 3
(``defect``: Normal / Scratch / Dent) and 5 (``defect_site``: Normal and each type at centre or
edge). Few-shot sets take K = 5, 15, 50 examples per class from the sim's train and validation
objects (validation examples from other objects, as :func:`finetune.jobs.plan_run` does); the
test split's objects are held out, balanced per class (14 pairs each). Variants: the full model, vision only,
touch only (the same LoRA code on the unimodal prefix), and a prototypical network on the same
frozen pooled embeddings.

Wall time of a cell: what an operator's run costs, measured the same way: encoding its training
and validation pairs (at the encode rate measured here), the frozen-bottom pass, training with
early stopping, and the validation pass that calibrates the confidence.
"""

from __future__ import annotations

import copy
import json
import os
import random
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

PAPER = {  # Table: LoRA-based defect adaptation, VitaTouch rows (accuracy, %)
    2: {5: 90.0, 15: 96.7, 50: 100.0},
    3: {5: 85.0, 15: 88.9, 50: 96.0},
    5: {5: 72.0, 15: 85.3, 50: 92.0},
}
LABEL_SETS = {2: "defect_presence", 3: "defect", 5: "defect_site"}
WALL_TARGETS_S = {(5, 5): 60.0, (5, 50): 300.0}


def _dataset() -> tuple[Path, object]:
    env = os.environ.get("VITATOUCH_BENCH_DEFECT_DATA")
    if env:
        return Path(env), None
    from vitatouch.sim.writer import SimConfig, write_dataset

    tmp = tempfile.TemporaryDirectory(prefix="vitatouch-bench-adapt-")
    out = Path(tmp.name) / "defects"
    write_dataset(
        out,
        SimConfig(
            objects=120,
            pairs_per_object=7,
            seed=7,
            defect_rate=0.8,
            defect_types=("scratch", "dent"),
            baselines=False,
        ),
        progress=False,
    )
    return out, tmp


def pair_rows(data: Path) -> list[dict]:
    """A VitaSim folder's ``pairs.jsonl`` rows (labels, split, physical truth)."""
    return [json.loads(line) for line in open(data / "pairs.jsonl", encoding="utf-8") if line.strip()]


def _background(data: Path, row: dict):
    """A pair's tactile background (one per sensor unit, read once), or None."""
    from vitatouch.data import read_background

    rel = row.get("tactile_background")
    return read_background(data / rel) if rel else None


def _order(classes: set[str]) -> list[str]:
    return sorted(classes, key=lambda c: (c != "Normal", c))


def _split(rows: list[dict], label_set: str, k: int, seed: int) -> tuple[list[dict], list[dict]]:
    """K per class for training and up to val_per_class(K) from other objects for validation."""
    from finetune.jobs import val_per_class

    rng = random.Random(seed)
    by_obj: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_obj[r["object_id"]].append(r)
    objs = sorted(by_obj)
    rng.shuffle(objs)
    train, val = [], []
    for c in _order({r["labels"][label_set] for r in rows}):
        got, vcount = 0, 0
        for o in (o for o in objs if by_obj[o][0]["labels"][label_set] == c):
            if got < k:
                take = by_obj[o][: k - got]
                train += take
                got += len(take)
            elif vcount < val_per_class(k):
                take = by_obj[o][: val_per_class(k) - vcount]
                val += take
                vcount += len(take)
        if got < k or vcount == 0:
            raise RuntimeError(f"the bench data has too few examples of {c!r} for K={k}")
    return train, val


TEST_PER_CLASS = 14  # test pairs per class (balanced): all the 5-category set has of its rarest


def _balanced(rows: list[dict], label_set: str, seed: int) -> list[dict]:
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups[r["labels"][label_set]].append(r)
    n = min(TEST_PER_CLASS, *(len(g) for g in groups.values()))
    rng = random.Random(seed)
    out = []
    for c in _order(set(groups)):
        out += rng.sample(groups[c], n)
    return out


def _felt_by_touch(rows: list[dict]) -> float | None:
    """Share of the defective ``rows`` whose defect the tactile frame shows at all (VitaSim's
    ``truth.defect_footprint_px`` > 0): what bounds touch alone. None where the data does not say."""
    defective = [r for r in rows if r["labels"]["defect"] != "Normal"]
    if not defective or any("defect_footprint_px" not in r.get("truth", {}) for r in defective):
        return None
    return round(sum(r["truth"]["defect_footprint_px"] > 0 for r in defective) / len(defective), 3)


def run(
    *,
    quick: bool = False,
    checkpoint: str | None = None,
    out_dir: str | Path | None = None,
    categories: tuple[int, ...] = (2, 3, 5),
    ks: tuple[int, ...] = (5, 15, 50),
    variants: tuple[str, ...] = ("full", "vision", "tactile"),
    partial_json: str | Path | None = None,
) -> dict:
    """The table. ``partial_json`` (or ``$VITATOUCH_BENCH_PARTIAL``): rewritten after every cell,
    so a long run that is stopped keeps what it measured; progress goes to stderr."""
    import torch

    from finetune.evaluation import evaluate_examples, prototype_metrics
    from finetune.lora import Example, LoraSettings, encode_examples, fit_temperature, train_lora
    from vitatouch.imageio import load_rgb
    from vitatouch.inference import Engine

    if quick:
        categories, ks = (2,), (2,)
    data, tmp = _dataset()
    rows = pair_rows(data)
    pool = [r for r in rows if r["split"] != "test"]
    test_rows = [r for r in rows if r["split"] == "test"]
    if quick:
        test_rows = test_rows[:8]
    engine = Engine.load(checkpoint, default_adapter=False)
    model = engine.model
    # Adapters are trained from a copy that is never wrapped (loading one into the engine
    # injects its layers into the engine's LLM in place).
    clean_llm = copy.deepcopy(model.llm)
    settings = LoraSettings(max_epochs=2, min_epochs=1, top_layers=1) if quick else LoraSettings()

    # Encode every pair needed once per modality; the full model's prefix is the two side by
    # side (vision then touch), as the model builds it, and its embedding their normalised sum.
    needed: dict[str, dict] = {}
    splits = {}
    for c in categories:
        ls = LABEL_SETS[c]
        for k in ks:
            tr, va = _split(pool, ls, k, seed=k)
            splits[(c, k)] = (tr, va)
            for r in tr + va:
                needed[r["pair_id"]] = r
        for r in _balanced(test_rows, ls, seed=0) if not quick else test_rows:
            needed[r["pair_id"]] = r
    ids = sorted(needed)
    t0 = time.perf_counter()
    per_mod = {}
    for mod, key in (("vision", "rgb"), ("tactile", "tactile")):
        items = [
            (
                pid,
                "",
                load_rgb(data / needed[pid][key]) if mod == "vision" else None,
                load_rgb(data / needed[pid][key]) if mod == "tactile" else None,
                _background(data, needed[pid]) if mod == "tactile" else None,
            )
            for pid in ids
        ]
        per_mod[mod] = {e.key: e for e in encode_examples(model, items, modalities=(mod,))}
    encode_s_per_pair = (time.perf_counter() - t0) / max(1, len(ids))

    def examples(rs: list[dict], label_set: str, variant: str) -> list[Example]:
        out = []
        for r in rs:
            v, t = per_mod["vision"][r["pair_id"]], per_mod["tactile"][r["pair_id"]]
            label = r["labels"][label_set]
            if variant == "vision":
                out.append(Example(r["pair_id"], label, v.prefix, v.embedding, ("vision",)))
            elif variant == "tactile":
                out.append(Example(r["pair_id"], label, t.prefix, t.embedding, ("tactile",)))
            else:
                z = torch.nn.functional.normalize(v.embedding + t.embedding, dim=-1)
                out.append(
                    Example(r["pair_id"], label, torch.cat([v.prefix, t.prefix]), z, ("vision", "tactile"))
                )
        return out

    cells = []
    work = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="vitatouch-adapters-"))
    for c in categories:
        ls = LABEL_SETS[c]
        classes = _order({r["labels"][ls] for r in rows})
        test_sel = _balanced(test_rows, ls, seed=0) if not quick else test_rows
        for k in ks:
            tr, va = splits[(c, k)]
            cell = {
                "categories": c,
                "label_set": ls,
                "k": k,
                "train_n": len(tr),
                "val_n": len(va),
                "test_n": len(test_sel),
                "test_defects_felt_by_touch": _felt_by_touch(test_sel),
                "paper": PAPER.get(c, {}).get(k),
            }
            for variant in variants:
                train, val = examples(tr, ls, variant), examples(va, ls, variant)
                test = examples(test_sel, ls, variant)
                folder = work / f"{ls}-k{k}-{variant}"
                t1 = time.perf_counter()
                engine.set_adapter(None)
                served, model.llm = model.llm, clean_llm
                try:
                    result = train_lora(model, train, val, "defect", classes, folder, settings)
                finally:
                    model.llm = served
                engine.set_adapter(folder, adapter_id=folder.name)
                val_m, raw, truth = evaluate_examples(engine, val, "defect", classes)
                fit_temperature(raw, truth)
                wall = time.perf_counter() - t1 + encode_s_per_pair * (len(tr) + len(va))
                test_m, _, _ = evaluate_examples(engine, test, "defect", classes)
                cell[variant] = {
                    "accuracy": test_m["accuracy"],
                    "per_class_recall": test_m["per_class_recall"],
                    "confusion": test_m["confusion"],
                    "val_accuracy": val_m["accuracy"],
                    "best_epoch": result.best_epoch,
                    "epochs": len(result.history) - 1,
                    "wall_s": round(wall, 1),
                }
                engine.set_adapter(None)
            if "full" in variants:
                proto = prototype_metrics(examples(tr, ls, "full"), examples(test_sel, ls, "full"), classes)
                cell["prototype"] = {
                    "accuracy": proto["accuracy"],
                    "per_class_recall": proto["per_class_recall"],
                }
                others = [cell[v]["accuracy"] for v in ("vision", "tactile") if v in cell] + [
                    proto["accuracy"]
                ]
                cell["full_ahead"] = all(cell["full"]["accuracy"] > o for o in others)
                if cell["paper"] is not None:
                    cell["meets_paper"] = 100 * cell["full"]["accuracy"] >= cell["paper"]
            cells.append(cell)
            print(
                f"bench adapt: {c} categories, K={k}: "
                + ", ".join(
                    f"{v} {100 * cell[v]['accuracy']:.1f}%" for v in (*variants, "prototype") if v in cell
                ),
                file=sys.stderr,
                flush=True,
            )
            partial = partial_json or os.environ.get("VITATOUCH_BENCH_PARTIAL")
            if partial:
                Path(partial).write_text(json.dumps({"cells": cells, "markdown": markdown(cells)}, indent=2))
    engine.set_adapter(None)
    walls = {
        f"{c}x{k}": {
            "wall_s": cell["full"]["wall_s"],
            "target_s": WALL_TARGETS_S[(c, k)],
            "met": cell["full"]["wall_s"] <= WALL_TARGETS_S[(c, k)],
        }
        for cell in cells
        for c, k in [(cell["categories"], cell["k"])]
        if (c, k) in WALL_TARGETS_S and "full" in cell
    }
    report = {
        "data": str(data) if tmp is None else "generated (120 objects x 7, seed 7)",
        "checkpoint": engine.meta.get("id"),
        "settings": settings.to_dict(),
        "encode_s_per_pair": round(encode_s_per_pair, 3),
        "cells": cells,
        "wall_targets": walls,
        "markdown": markdown(cells),
    }
    if tmp is not None:
        tmp.cleanup()
    return report


def markdown(cells: list[dict]) -> str:
    """The table as the paper prints it, with the paper's figure and the wall time."""
    lines = [
        "| categories | K | full | vision only | touch only | prototypes | paper (full) | full wall "
        "| test defects touch can feel |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(cell: dict, key: str) -> str:
        return f"{100 * cell[key]['accuracy']:.1f}%" if key in cell else "-"

    for c in cells:
        paper = f"{c['paper']:.1f}%" if c.get("paper") is not None else "-"
        wall = f"{c['full']['wall_s']:.0f} s" if "full" in c else "-"
        felt = c.get("test_defects_felt_by_touch")
        felt = f"{100 * felt:.0f}%" if felt is not None else "-"
        lines.append(
            f"| {c['categories']} | {c['k']} | {pct(c, 'full')} | {pct(c, 'vision')} | "
            f"{pct(c, 'tactile')} | {pct(c, 'prototype')} | {paper} | {wall} | {felt} |"
        )
    return "\n".join(lines)
