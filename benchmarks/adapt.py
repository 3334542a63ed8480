"""The paper's defect-adaptation table, measured here (``vitatouch bench adapt``).

Data: a VitaSim defect set of objects not used in pretraining (``--defect-data``, else
generated into a temporary folder: 120 objects x 7 pairs, seed 7, 80% defective, scratches
and dents). Three label spaces: 2 categories (``defect_presence``: Normal / Defective), 3
(``defect``: Normal / Scratch / Dent) and 5 (``defect_site``: Normal and each type at centre or
edge). Few-shot sets take K = 5, 15, 50 examples per class from the sim's train and validation
objects, from as many parts as a class has, one touch of each in turn (K=5 is five parts; a part
gives examples to one split only, validation from other parts: the fixed split the station's
runs had until 2026-12-25, which now train on all K and cross-validate, :mod:`finetune.crossval`;
not re-measured so); the test split's objects are held out, balanced per class (14 pairs each). Variants:
the full model, vision only, touch only (the same LoRA code on the unimodal prefix), and a
prototypical network on the same frozen pooled embeddings.

Wall time of a cell: what an operator's run cost under that fixed split, measured the same way:
encoding its training and validation pairs (at the encode rate measured here), the frozen-bottom
pass, training with early stopping, and the validation pass that calibrates the confidence. A
station run now trains four LoRAs (three folds and the final one): ``bench real`` measures it at
about three times the fixed split's wall time.
"""

from __future__ import annotations

import copy
import json
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from benchmarks.defect_sets import (
    DEFAULT_LINES,
    background,
    balanced_test,
    class_order,
    defect_set,
    pair_rows,
    split_k,
)

PAPER = {  # Table: LoRA-based defect adaptation, VitaTouch rows (accuracy, %)
    2: {5: 90.0, 15: 96.7, 50: 100.0},
    3: {5: 85.0, 15: 88.9, 50: 96.0},
    5: {5: 72.0, 15: 85.3, 50: 92.0},
}
LABEL_SETS = {2: "defect_presence", 3: "defect", 5: "defect_site"}
WALL_TARGETS_S = {(5, 5): 60.0, (5, 50): 300.0}
EPS = 1e-9  # accuracies closer than this are equal (float sums of the same fractions)


def _felt_by_touch(rows: list[dict]) -> float | None:
    """Share of the defective ``rows`` whose defect the tactile frame shows at all (VitaSim's
    ``truth.defect_footprint_px`` > 0): what bounds touch alone. None where the data does not say."""
    defective = [r for r in rows if r["labels"]["defect"] != "Normal"]
    if not defective or any("defect_footprint_px" not in r.get("truth", {}) for r in defective):
        return None
    return round(sum(r["truth"]["defect_footprint_px"] > 0 for r in defective) / len(defective), 3)


def encode_pairs(model, data: Path, needed: dict[str, dict]) -> tuple[dict[str, dict], float]:
    """Every pair of ``needed`` (pair id -> its ``pairs.jsonl`` row) encoded once per modality
    (:func:`finetune.lora.encode_examples`), and the seconds it took a pair."""
    from finetune.lora import encode_examples
    from vitatouch.imageio import load_rgb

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
                background(data, needed[pid]) if mod == "tactile" else None,
            )
            for pid in ids
        ]
        per_mod[mod] = {e.key: e for e in encode_examples(model, items, modalities=(mod,))}
    return per_mod, (time.perf_counter() - t0) / max(1, len(ids))


def make_examples(per_mod: dict[str, dict], rows: list[dict], label_set: str, variant: str) -> list:
    """The :class:`finetune.lora.Example` of each row for a variant: ``vision`` or ``tactile``
    (one image's prefix and features), else the pair (the prefix is the two side by side,
    vision then touch, as the model builds it, and the embedding their normalised sum)."""
    import torch

    from finetune.lora import Example

    out = []
    for r in rows:
        v, t = per_mod["vision"][r["pair_id"]], per_mod["tactile"][r["pair_id"]]
        label, part = r["labels"][label_set], r["object_id"]
        if variant == "vision":
            out.append(
                Example(r["pair_id"], label, v.prefix, v.embedding, ("vision",), v.features, group=part)
            )
        elif variant == "tactile":
            out.append(
                Example(r["pair_id"], label, t.prefix, t.embedding, ("tactile",), t.features, group=part)
            )
        else:
            z = torch.nn.functional.normalize(v.embedding + t.embedding, dim=-1)
            # The pair's own shared feature is its joint embedding, not either modality's.
            feats = {**v.features, **t.features, "shared": z}
            pair_prefix = torch.cat([v.prefix, t.prefix])
            out.append(Example(r["pair_id"], label, pair_prefix, z, ("vision", "tactile"), feats, group=part))
    return out


def _table(
    data: Path,
    engine,
    clean_llm,
    *,
    tag: str,
    quick: bool,
    categories: tuple[int, ...],
    ks: tuple[int, ...],
    variants: tuple[str, ...],
    settings,
    work: Path,
    partial=None,
    spread: bool = True,
) -> tuple[list[dict], float]:
    """One defect set's cells (``tag`` names it: a line, or ``mixed``), and its encode rate."""

    from finetune.evaluation import evaluate_examples, llm_only_metrics, prototype_metrics
    from finetune.heads import fit_adapter
    from finetune.lora import Example

    model = engine.model
    rows = pair_rows(data)
    pool = [r for r in rows if r["split"] != "test"]
    test_rows = [r for r in rows if r["split"] == "test"]
    if quick:
        test_rows = test_rows[:8]
    # Encode every pair needed once per modality; the full model's prefix is the two side by
    # side (vision then touch), as the model builds it, and its embedding their normalised sum.
    needed: dict[str, dict] = {}
    splits = {}
    for c in categories:
        ls = LABEL_SETS[c]
        for k in ks:
            tr, va = split_k(pool, ls, k, seed=k, spread=spread)
            splits[(c, k)] = (tr, va)
            for r in tr + va:
                needed[r["pair_id"]] = r
        for r in balanced_test(test_rows, ls, seed=0) if not quick else test_rows:
            needed[r["pair_id"]] = r
    per_mod, encode_s_per_pair = encode_pairs(model, data, needed)

    def examples(rs: list[dict], label_set: str, variant: str) -> list[Example]:
        return make_examples(per_mod, rs, label_set, variant)

    cells = []
    for c in categories:
        ls = LABEL_SETS[c]
        classes = class_order({r["labels"][ls] for r in rows})
        test_sel = balanced_test(test_rows, ls, seed=0) if not quick else test_rows
        for k in ks:
            tr, va = splits[(c, k)]
            cell = {
                "set": tag,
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
                folder = work / f"{tag}-{ls}-k{k}-{variant}"
                t1 = time.perf_counter()
                result, _, heads = fit_adapter(
                    engine, clean_llm, train, val, "defect", classes, folder, settings
                )
                wall = time.perf_counter() - t1 + encode_s_per_pair * (len(tr) + len(va))
                test_m, test_raw, _ = evaluate_examples(engine, test, "defect", classes)
                cell[variant] = {
                    "accuracy": test_m["accuracy"],
                    "per_class_recall": test_m["per_class_recall"],
                    "confusion": test_m["confusion"],
                    "fusion": heads.weights if heads is not None else {"llm": 1.0},
                    "best_epoch": result.best_epoch,
                    "epochs": len(result.history) - 1,
                    "wall_s": round(wall, 1),
                }
                if variant == "full":  # the paper's stage 3: the same LoRA, its scores alone
                    lora_m = llm_only_metrics(test_raw, test, classes)
                    cell["lora_only"] = {
                        "accuracy": lora_m["accuracy"],
                        "per_class_recall": lora_m["per_class_recall"],
                    }
                engine.set_adapter(None)
            if "full" in variants:
                # On every labelled example the run had, as the heads learn from both splits.
                labelled = examples(tr + va, ls, "full")
                proto = prototype_metrics(labelled, examples(test_sel, ls, "full"), classes)
                cell["prototype"] = {
                    "accuracy": proto["accuracy"],
                    "per_class_recall": proto["per_class_recall"],
                }
                others = [cell[v]["accuracy"] for v in ("vision", "tactile") if v in cell]
                cell["full_ahead"] = all(cell["full"]["accuracy"] > o + EPS for o in others)
                if cell["paper"] is not None:
                    cell["meets_paper"] = 100 * cell["full"]["accuracy"] >= cell["paper"] - EPS
            cells.append(cell)
            print(
                f"bench adapt: {tag}, {c} categories, K={k}: "
                + ", ".join(
                    f"{v} {100 * cell[v]['accuracy']:.1f}%"
                    for v in (*variants, "lora_only", "prototype")
                    if v in cell
                ),
                file=sys.stderr,
                flush=True,
            )
            if partial:
                partial(cell)
    return cells, encode_s_per_pair


ROW_KEYS = ("full", "lora_only", "vision", "tactile", "prototype")


def by_cell(cells: list[dict]) -> list[tuple[tuple[int, int], list[dict]]]:
    """The lines' cells grouped per (categories, K), in that order."""
    groups: dict[tuple[int, int], list[dict]] = defaultdict(list)
    for cell in cells:
        groups[(cell["categories"], cell["k"])].append(cell)
    return sorted(groups.items())


def average(cells: list[dict]) -> list[dict]:
    """The lines' cells averaged per (categories, K): the table the paper's is held against."""
    out = []
    for (c, k), group in by_cell(cells):
        avg = {"set": "lines", "categories": c, "k": k, "lines": [g["set"] for g in group],
               "paper": PAPER.get(c, {}).get(k)}  # fmt: skip
        for key in ROW_KEYS:
            vals = [g[key]["accuracy"] for g in group if key in g]
            if vals:
                avg[key] = {"accuracy": sum(vals) / len(vals)}
        walls = [g["full"]["wall_s"] for g in group if "full" in g]
        if walls:
            avg["full"]["wall_s"] = max(walls)
            others = [avg[v]["accuracy"] for v in ("vision", "tactile") if v in avg]
            # Means of the same fractions summed in another order differ in the last bits: a
            # tie is a tie, not a lead (EPS).
            avg["full_ahead"] = all(avg["full"]["accuracy"] > o + EPS for o in others)
            if avg["paper"] is not None:
                avg["meets_paper"] = 100 * avg["full"]["accuracy"] >= avg["paper"] - EPS
        out.append(avg)
    return out


def run(
    *,
    quick: bool = False,
    checkpoint: str | None = None,
    out_dir: str | Path | None = None,
    categories: tuple[int, ...] = (2, 3, 5),
    ks: tuple[int, ...] = (5, 15, 50),
    variants: tuple[str, ...] = ("full", "vision", "tactile"),
    lines: tuple[str, ...] | None = None,
    mixed: bool = True,
    partial_json: str | Path | None = None,
    spread: bool = True,
    defect_data: str | Path | None = None,
    lines_dir: str | Path | None = None,
) -> dict:
    """The table on each product line (``lines``, default :data:`DEFAULT_LINES`; ``--quick``:
    none), averaged over the lines, with the mixed-material set (``mixed``) as the hard row.
    ``partial_json``: rewritten after every cell, so a long run that is stopped keeps what it
    measured; progress goes to stderr. ``spread``: the K examples of a class come from as many
    parts as there are (:func:`benchmarks.defect_sets.split_k`); False is the protocol before
    2026-12-22, each part's touches first. ``defect_data``, ``lines_dir``: ready sets
    (:func:`benchmarks.defect_sets.defect_set`)."""
    from finetune.lora import LoraSettings
    from vitatouch.errors import VitaTouchError
    from vitatouch.inference import Engine

    if quick:
        categories, ks = (2,), (2,)
    if lines is None:
        lines = () if quick else DEFAULT_LINES
    if not lines and not mixed:
        raise VitaTouchError("bench adapt: --no-mixed without a product line leaves no set to measure")
    engine = Engine.load(checkpoint, default_adapter=False)
    # Adapters are trained from a copy that is never wrapped (loading one into the engine
    # injects its layers into the engine's LLM in place).
    clean_llm = copy.deepcopy(engine.model.llm)
    settings = LoraSettings(max_epochs=2, min_epochs=1, top_layers=1) if quick else LoraSettings()
    work = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="vitatouch-adapters-"))
    done: list[dict] = []
    target = partial_json

    def keep(cell: dict) -> None:
        done.append(cell)
        if target:
            Path(target).write_text(json.dumps({"cells": done, "markdown": markdown(done)}, indent=2))

    per_set: dict[str, list[dict]] = {}
    rates = {}
    for name in (*lines, *(["mixed"] if mixed else [])):
        data, tmp = defect_set(
            None if name == "mixed" else name, defect_data=defect_data, lines_dir=lines_dir
        )
        try:
            per_set[name], rates[name] = _table(
                data, engine, clean_llm, tag=name, quick=quick, categories=categories, ks=ks,
                variants=variants, settings=settings, work=work, partial=keep, spread=spread,
            )  # fmt: skip
        finally:
            if tmp is not None:
                tmp.cleanup()
    engine.set_adapter(None)
    line_cells = [c for n in lines for c in per_set.get(n, [])]
    table = average(line_cells) if line_cells else per_set.get("mixed", [])
    walls = {
        f"{c}x{k}": {
            "wall_s": max(x["full"]["wall_s"] for x in done if (x["categories"], x["k"]) == (c, k)),
            "target_s": WALL_TARGETS_S[(c, k)],
        }
        for c, k in WALL_TARGETS_S
        if any((x["categories"], x["k"]) == (c, k) and "full" in x for x in done)
    }
    for w in walls.values():
        w["met"] = w["wall_s"] <= w["target_s"]
    return {
        "data": "generated (120 objects x 7 per set, seed 7, 80% defective)",
        "examples": "K parts a class, one touch each in turn" if spread else "each part's touches first",
        "checkpoint": engine.revision,
        "settings": settings.to_dict(),
        "encode_s_per_pair": {k: round(v, 3) for k, v in rates.items()},
        "lines": list(lines),
        "cells": table,
        "sets": per_set,
        "wall_targets": walls,
        "markdown": markdown(table) + "".join(f"\n\n{n}:\n\n{markdown(cs)}" for n, cs in per_set.items()),
    }


def markdown(cells: list[dict]) -> str:
    """The table as the paper prints it, with the paper's LoRA-only row, the prototypes, the
    paper's figure and the wall time."""
    lines = [
        "| set | categories | K | full (fused) | LoRA only (paper's stage 3) | vision only | touch only "
        "| prototypes | paper (full) | full wall | test defects touch can feel |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(cell: dict, key: str) -> str:
        return f"{100 * cell[key]['accuracy']:.1f}%" if key in cell else "-"

    for c in cells:
        paper = f"{c['paper']:.1f}%" if c.get("paper") is not None else "-"
        wall = f"{c['full']['wall_s']:.0f} s" if "full" in c and "wall_s" in c["full"] else "-"
        felt = c.get("test_defects_felt_by_touch")
        felt = f"{100 * felt:.0f}%" if felt is not None else "-"
        lines.append(
            f"| {c.get('set', '')} | {c['categories']} | {c['k']} | {pct(c, 'full')} | "
            f"{pct(c, 'lora_only')} | {pct(c, 'vision')} | {pct(c, 'tactile')} | "
            f"{pct(c, 'prototype')} | {paper} | {wall} | {felt} |"
        )
    return "\n".join(lines)
