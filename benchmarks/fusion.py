"""How the fusion's rule chooses among stage 3's heads (``vitatouch bench fusion``).

``bench adapt`` measures the whole adaptation, LoRA included, in about an hour for the four
product lines; a change to how the heads are weighed moves only part of it. This measures that
part alone, in minutes: on each product line's set (``benchmarks.adapt``'s, the same generator,
splits and balanced test pairs), for each cell (categories x K) and for ``draws`` draws of the
few-shot examples (the first is ``bench adapt``'s own; the others draw other parts of the same
pool), the heads are fitted once (:func:`finetune.heads.fit_heads`, out of fold over the training
and validation examples, as adaptation fits them) and each rule of
:data:`finetune.heads.RULES` weighs them; the fused heads' accuracy on the test pairs is the
figure. The LoRA-tuned LLM is left out (it joins the heads on validation in a real run), so a
cell where a rule weighs no head answers at chance here, where a run answers with the LLM:
``no_head`` counts them.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict
from pathlib import Path

from benchmarks.adapt import LABEL_SETS, PAPER, by_cell, encode_pairs, make_examples
from benchmarks.defect_sets import DEFAULT_LINES, balanced_test, class_order, defect_set, pair_rows, split_k

DRAW_SEED_STEP = 100  # a draw's seed is bench adapt's (K) plus this times the draw's index


def _line_cells(
    data, model, *, tag: str, categories, ks, draws: int, quick: bool
) -> tuple[list[dict], float]:
    import torch

    from finetune.heads import RULES, fit_heads, weigh

    rows = pair_rows(data)
    pool = [r for r in rows if r["split"] != "test"]
    test_rows = [r for r in rows if r["split"] == "test"]
    if quick:
        test_rows = test_rows[:8]
    needed: dict[str, dict] = {}
    splits = {}
    tests = {}
    for c in categories:
        ls = LABEL_SETS[c]
        tests[c] = balanced_test(test_rows, ls, seed=0) if not quick else test_rows
        for r in tests[c]:
            needed[r["pair_id"]] = r
        for k in ks:
            for d in range(draws):
                splits[(c, k, d)] = split_k(pool, ls, k, seed=k + DRAW_SEED_STEP * d)
                for r in [*splits[(c, k, d)][0], *splits[(c, k, d)][1]]:
                    needed[r["pair_id"]] = r
    t0 = time.perf_counter()
    per_mod, _ = encode_pairs(model, data, needed)
    encode_s = time.perf_counter() - t0
    cells = []
    for c in categories:
        ls = LABEL_SETS[c]
        classes = class_order({r["labels"][ls] for r in rows})
        test = make_examples(per_mod, tests[c], ls, "full")
        y_test = torch.tensor([classes.index(e.label) for e in test])
        for k in ks:
            acc: dict[str, list[float]] = defaultdict(list)
            no_head: dict[str, int] = defaultdict(int)
            for d in range(draws):
                tr, va = splits[(c, k, d)]
                labelled = make_examples(per_mod, [*tr, *va], ls, "full")
                heads, oof, _, y = fit_heads(labelled, classes, n_val=len(va))
                test_logp = {
                    n: h.log_probs(torch.stack([e.features[n] for e in test])) for n, h in heads.items()
                }
                for rule in RULES:
                    w = weigh(oof, y, rule)
                    if w:
                        fused = sum(w[n] * test_logp[n] for n in w)
                        acc[rule].append(float((fused.argmax(1) == y_test).float().mean()))
                    else:  # a run would answer with the LLM; here, chance
                        acc[rule].append(1.0 / len(classes))
                        no_head[rule] += 1
            cell = {
                "set": tag,
                "categories": c,
                "k": k,
                "draws": draws,
                "test_n": len(test),
                "paper": PAPER.get(c, {}).get(k),
                **{r: {"accuracy": sum(acc[r]) / len(acc[r]), "no_head": no_head[r]} for r in RULES},
            }
            cells.append(cell)
            print(
                f"bench fusion: {tag}, {c} categories, K={k}: "
                + ", ".join(f"{r} {100 * cell[r]['accuracy']:.1f}%" for r in RULES),
                file=sys.stderr,
                flush=True,
            )
    return cells, encode_s


def average(cells: list[dict]) -> list[dict]:
    """The lines' cells averaged per (categories, K)."""
    from finetune.heads import RULES

    out = []
    for (c, k), cs in by_cell(cells):
        out.append(
            {
                "set": "lines",
                "categories": c,
                "k": k,
                "paper": cs[0]["paper"],
                "lines": [x["set"] for x in cs],
                **{
                    r: {
                        "accuracy": sum(x[r]["accuracy"] for x in cs) / len(cs),
                        "no_head": sum(x[r]["no_head"] for x in cs),
                    }
                    for r in RULES
                },
            }
        )
    return out


def markdown(cells: list[dict]) -> str:
    from finetune.heads import RULES

    head = "| set | categories | K | " + " | ".join(RULES) + " | paper (full, with the LLM) |"
    lines = [head, "|" + "---|" * (4 + len(RULES))]
    for cell in cells:
        paper = f"{cell['paper']:.1f}%" if cell.get("paper") is not None else "-"
        rules = " | ".join(
            f"{100 * cell[r]['accuracy']:.1f}%"
            + (f" ({cell[r]['no_head']} none)" if cell[r]["no_head"] else "")
            for r in RULES
        )
        lines.append(f"| {cell['set']} | {cell['categories']} | {cell['k']} | {rules} | {paper} |")
    if cells:
        means = {r: sum(c[r]["accuracy"] for c in cells) / len(cells) for r in RULES}
        lines.append("| mean | | | " + " | ".join(f"{100 * means[r]:.2f}%" for r in RULES) + " | |")
    return "\n".join(lines)


def run(
    *,
    quick: bool = False,
    checkpoint: str | None = None,
    lines: tuple[str, ...] | None = None,
    draws: int = 3,
    defect_data: str | Path | None = None,
    lines_dir: str | Path | None = None,
) -> dict:
    """The rules on each product line (``lines``, default :data:`benchmarks.adapt.DEFAULT_LINES`;
    ``--quick``: the mixed set's 2 categories at K=2, two draws, 8 test pairs), averaged over
    the lines; ``defect_data``, ``lines_dir``: ready sets (:func:`benchmarks.defect_sets.defect_set`)."""
    from vitatouch.errors import VitaTouchError
    from vitatouch.inference import Engine

    if draws < 1:
        raise VitaTouchError(f"--draws needs 1 or more, got {draws}")
    categories, ks = ((2,), (2,)) if quick else ((2, 3, 5), (5, 15, 50))
    if quick:
        draws = min(draws, 2)
    if lines is None:
        lines = () if quick else DEFAULT_LINES
    engine = Engine.load(checkpoint, default_adapter=False)
    per_set: dict[str, list[dict]] = {}
    encode_s = {}
    for name in lines or ("mixed",):
        data, tmp = defect_set(
            None if name == "mixed" else name, defect_data=defect_data, lines_dir=lines_dir
        )
        try:
            per_set[name], encode_s[name] = _line_cells(
                data, engine.model, tag=name, categories=categories, ks=ks, draws=draws, quick=quick
            )
        finally:
            if tmp is not None:
                tmp.cleanup()
    cells = [c for cs in per_set.values() for c in cs]
    table = average(cells) if lines else cells
    return {
        "data": "benchmarks.adapt's sets (120 objects x 7 per set, seed 7, 80% defective)",
        "checkpoint": engine.revision,
        "draws": draws,
        "draw_seeds": f"K + {DRAW_SEED_STEP} x draw (draw 0 is bench adapt's split)",
        "encode_s": {k: round(v, 1) for k, v in encode_s.items()},
        "lines": list(lines),
        "cells": table,
        "sets": per_set,
        "markdown": markdown(table) + "".join(f"\n\n{n}:\n\n{markdown(cs)}" for n, cs in per_set.items()),
    }
