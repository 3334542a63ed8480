"""Adaptation on a labelled real folder (``vitatouch bench real``): zero-shot, adapted, and a
logistic probe on the frozen ImageNet features, each group of ``--split-by`` held out in turn.

The folder is the station's ``folder`` import format (``manifest.csv``: ``rgb``, ``tactile``,
``tactile_background``, ``part_id``, a column per label set, and the grouping column). For each
held-out group and each K: K examples per class drawn from the other groups, spread over their
parts as the station's plan spreads them; all K train, as on the station (issue 48, "K means
K"); the held-out group is the test. Rows:

- ``zero_shot``: the checkpoint as shipped (no adapter), on the task's closed set where the
  checkpoint has one (a label outside the label set's classes counts as wrong);
- ``adapted``: stage 3 as the station runs it (:func:`finetune.crossval.adapt`: LoRA on the
  LLM, the heads on the frozen features, fused on out-of-fold scores), and ``lora_only``: the
  paper's LoRA-only stage 3 of the same run; ``adapted_cv``: what the run's own
  cross-validation over its K examples' parts said it would score (the figure a station shows
  for it), beside the held-out group's ``adapted``, to tell whether that figure is honest;
- ``probe_rgb``, ``probe_touch``: L2 logistic regression on the frozen EfficientNet-Lite0
  (ImageNet) features, mean and max pooled, of the RGB image and of the raw tactile frame, on the
  same K examples the adaptation had: the reference the issue holds adaptation against;
  ``probe_touch_frame``: the same on the touch's difference from its background at the frame's
  own shape (the ``tactile_frame`` feature). ``adapted_minus_probe`` is measured against the
  best of them.

Scores are balanced accuracy (the mean of the per-class recalls) over the held-out group, then
averaged over the groups.
"""

from __future__ import annotations

import copy
import csv
import random
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path


def _rows(data: Path, label_set: str, split_by: str) -> list[dict]:
    from vitatouch.errors import VitaTouchError

    manifest = data / "manifest.csv"
    if not manifest.is_file():
        raise VitaTouchError(f"--data {data} has no manifest.csv (the folder import format)")
    with open(manifest, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise VitaTouchError(f"{manifest} has no rows")
    for column in (label_set, split_by):
        if column not in rows[0]:
            raise VitaTouchError(f"{manifest} has no column {column!r} (columns: {', '.join(rows[0])})")
    rows = [r for r in rows if (r.get(label_set) or "").strip()]
    if len({r[split_by] for r in rows}) < 2:
        raise VitaTouchError(f"--split-by {split_by}: at least two groups are needed to hold one out")
    return rows


def balanced_accuracy(truth: list[str], pred: list[str], classes: list[str]) -> float:
    """The mean over classes present in ``truth`` of the share predicted right (scikit-learn's
    balanced accuracy; ``classes`` no longer matters, kept for callers); NaN for no truth."""
    if not truth:
        return float("nan")
    import warnings

    from sklearn.metrics import balanced_accuracy_score

    with warnings.catch_warnings():  # a predicted class absent from the truth is just wrong
        warnings.simplefilter("ignore", UserWarning)
        return float(balanced_accuracy_score(truth, pred))


def draw_k(rows: list[dict], label_set: str, classes: list[str], k: int, seed: int) -> list[dict] | None:
    """K rows of each class, spread over their parts as the station's plan spreads them
    (:func:`finetune.jobs.spread_over_parts`), or None where a class has fewer than K."""
    from finetune.jobs import spread_over_parts

    rng = random.Random(seed)
    drawn = []
    for c in classes:
        pool = [r for r in rows if r[label_set] == c]
        if len(pool) < k:
            return None
        chosen, _ = spread_over_parts([(r["_i"], r.get("part_id") or f"row{r['_i']}") for r in pool], k, rng)
        drawn += [r for r in pool if r["_i"] in set(chosen)]
    return drawn


def _probe(train, test, feature: str, classes: list[str]) -> list[str]:
    import numpy as np

    from finetune.heads import fit_head

    x = np.stack([e.features[feature].numpy() for e in train])
    y = np.array([classes.index(e.label) for e in train])
    head = fit_head(x, y, len(classes), c=1.0)
    import torch

    xt = torch.stack([e.features[feature] for e in test])
    return [classes[int(i)] for i in head.log_probs(xt).argmax(1)]


def run(
    *,
    data: str | Path,
    label_set: str,
    ks: tuple[int, ...] = (5, 10),
    split_by: str = "part_id",
    checkpoint: str | None = None,
    quick: bool = False,
    seed: int = 0,
    touch: str = "frame",
) -> dict:
    """The figures as a dict (``markdown`` holds the table). ``touch``: ``frame`` reads each
    row's ``tactile`` image (and its background), ``clip`` its press clip (``tactile_clip``, or
    a ``tactile`` that is one) with the same background."""
    import torch

    from finetune.crossval import adapt
    from finetune.evaluation import evaluate_examples, llm_only_metrics
    from finetune.lora import LoraSettings, encode_examples, instructions_for, task_for
    from vitatouch.errors import VitaTouchError
    from vitatouch.imageio import load_rgb
    from vitatouch.inference import Engine
    from vitatouch.tactile.clip import is_clip_path, read_clip

    data = Path(data)
    rows = _rows(data, label_set, split_by)
    classes = sorted({r[label_set] for r in rows})
    task = task_for(label_set)
    t0 = time.perf_counter()
    engine = Engine.load(checkpoint, default_adapter=False)
    model = engine.model
    clean_llm = copy.deepcopy(model.llm)

    def image(rel: str, what: str):
        return load_rgb(data / rel, what=what) if rel else None

    if touch not in ("frame", "clip"):
        raise VitaTouchError(f"--touch {touch!r}: frame or clip")

    def item(i: int, r: dict) -> tuple:
        rgb, bg = image(r["rgb"], "RGB image"), image(r.get("tactile_background", ""), "tactile background")
        if touch == "frame":
            return (i, r[label_set], rgb, image(r["tactile"], "tactile image"), bg)
        rel = (r.get("tactile_clip") or "").strip() or r["tactile"]
        if not is_clip_path(data / rel):
            raise VitaTouchError(f"--touch clip: row {i + 2} of the manifest names no press clip")
        clip = read_clip(data / rel)
        return (i, r[label_set], rgb, clip.contact, bg, clip)

    items = [item(i, r) for i, r in enumerate(rows)]
    examples = encode_examples(model, items)
    for e in examples:  # the fusion's folds keep a part's examples together
        e.group = rows[e.key].get("part_id") or None
    encode_s = (time.perf_counter() - t0) / len(rows)
    by_id = {e.key: e for e in examples}
    for i, r in enumerate(rows):
        r["_i"] = i
    settings = LoraSettings(max_epochs=2, min_epochs=1, top_layers=1) if quick else LoraSettings(seed=seed)

    # Zero-shot: the shipped model's closed set for the task, where it has one.
    zero_classes = engine.tasks.get(task)
    zero, onboarded, onboarding = {}, {}, None
    if zero_classes:
        contexts = [engine.context(e.prefix, e.modalities, e.embedding, task=task) for e in examples]
        question = instructions_for(task, zero_classes, held_out=True)[0]

        def zero_shot() -> list[str]:
            return [
                zero_classes[int(torch.argmax(engine.class_scores(ctx, task, question, zero_classes)[0]))]
                for ctx in contexts
            ]

        pred = zero_shot()
        # The sensor onboarded on the set's captures, their labels unread (a station onboards
        # on the captures it holds): zero-shot again with its offsets.
        from vitatouch.onboarding import fit_onboarding

        try:
            engine.onboarding = fit_onboarding(engine, contexts)
            onboarding = engine.onboarding.to_dict()
            pred_on = zero_shot()
        except VitaTouchError as exc:
            print(f"bench real: no onboarding: {exc}", file=sys.stderr)
            pred_on = None
        finally:
            engine.onboarding = None  # the adaptation's rows are measured as before
        for g in sorted({r[split_by] for r in rows}):
            idx = [r["_i"] for r in rows if r[split_by] == g]
            truth = [examples[i].label for i in idx]
            zero[g] = balanced_accuracy(truth, [pred[i] for i in idx], classes)
            if pred_on is not None:
                onboarded[g] = balanced_accuracy(truth, [pred_on[i] for i in idx], classes)

    groups = sorted({r[split_by] for r in rows})
    folds = []
    work = Path(tempfile.mkdtemp(prefix="vitatouch-bench-real-"))
    for g in groups:
        rest = [r for r in rows if r[split_by] != g]
        test = [by_id[r["_i"]] for r in rows if r[split_by] == g]
        truth = [e.label for e in test]
        for k in ks:
            drawn = draw_k(rest, label_set, classes, k, seed)
            if drawn is None:
                folds.append({"held_out": g, "k": k, "skipped": f"fewer than {k} of a class elsewhere"})
                continue
            train = [by_id[r["_i"]] for r in drawn]
            t1 = time.perf_counter()
            folder = work / f"{g}-k{k}"
            # As the station adapts (issue 48, "K means K"): all K a class train the adapter, and
            # its own figure is the cross-validation over their parts; the held-out group then
            # says whether that figure told the truth.
            done = adapt(engine, clean_llm, train, task, classes, folder, settings, adapter_id=f"{g}-k{k}")
            heads = done.heads
            wall = time.perf_counter() - t1 + encode_s * len(train)
            adapted, raws, _ = evaluate_examples(engine, test, task, classes)
            lora_only = llm_only_metrics(raws, test, classes)
            engine.set_adapter(None)
            fold = {
                "held_out": g,
                "k": k,
                "train_n": len(train),
                "test_n": len(test),
                "adapted": _mean_recall(adapted),
                "adapted_cv": balanced_accuracy([e.label for e in train], done.predictions(classes), classes),
                "cv_folds": done.folds,
                "cv_by": done.by,
                "lora_only": _mean_recall(lora_only),
                "probe_rgb": balanced_accuracy(truth, _probe(train, test, "vision", classes), classes)
                if all("vision" in e.features for e in train + test)
                else None,
                **{
                    row: balanced_accuracy(truth, _probe(train, test, feature, classes), classes)
                    if all(feature in e.features for e in train + test)
                    else None
                    for row, feature in (
                        ("probe_touch", "tactile_raw"),
                        ("probe_touch_frame", "tactile_frame"),
                    )
                },
                "zero_shot": zero.get(g),
                "zero_shot_onboarded": onboarded.get(g),
                "fusion": heads.weights,
                "components": heads.report,
                "wall_s": round(wall, 1),
            }
            folds.append(fold)
            print(
                f"bench real: {split_by}={g} held out, K={k}: adapted {fold['adapted']:.3f} "
                f"(its cross-validation said {fold['adapted_cv']:.3f}), "
                f"LoRA only {fold['lora_only']:.3f}, probe RGB {fold['probe_rgb']}, "
                f"probe touch {fold['probe_touch']} (difference, full frame {fold['probe_touch_frame']}), "
                f"zero-shot {fold['zero_shot']}",
                file=sys.stderr,
                flush=True,
            )
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    summary = _summary(folds, ks)
    return {
        "data": data.name,
        "touch": touch,
        "label_set": label_set,
        "classes": classes,
        "split_by": split_by,
        "seed": seed,
        "groups": groups,
        "pairs": len(rows),
        "checkpoint": engine.revision,
        "zero_shot_classes": zero_classes,
        "onboarding": onboarding,
        "settings": settings.to_dict(),
        "folds": folds,
        "summary": summary,
        "markdown": markdown(summary, label_set, split_by),
    }


def _mean_recall(metrics: dict) -> float:
    """Balanced accuracy from :func:`finetune.evaluation.classification_metrics`' per-class
    recall (the classes present in the truth), as :func:`balanced_accuracy` computes it."""
    recalls = [r for r in metrics["per_class_recall"].values() if r is not None]
    return sum(recalls) / len(recalls) if recalls else float("nan")


ROWS = (
    "zero_shot",
    "zero_shot_onboarded",
    "lora_only",
    "adapted",
    "adapted_cv",
    "probe_rgb",
    "probe_touch",
    "probe_touch_frame",
)
PROBES = ("probe_rgb", "probe_touch", "probe_touch_frame")


def _summary(folds: list[dict], ks: tuple[int, ...]) -> dict:
    out: dict = defaultdict(dict)
    for k in ks:
        done = [f for f in folds if f["k"] == k and "skipped" not in f]
        for row in ROWS:
            vals = [f[row] for f in done if f.get(row) is not None]
            out[f"k{k}"][row] = round(sum(vals) / len(vals), 4) if vals else None
        out[f"k{k}"]["folds"] = len(done)
        adapted, probe = out[f"k{k}"]["adapted"], [out[f"k{k}"][p] for p in PROBES]
        best = max((p for p in probe if p is not None), default=None)
        out[f"k{k}"]["adapted_minus_probe"] = (
            round(adapted - best, 4) if adapted is not None and best is not None else None
        )
    return dict(out)


def markdown(summary: dict, label_set: str, split_by: str) -> str:
    """The table: one row per K, balanced accuracy averaged over the held-out groups."""
    head = (
        f"{label_set}, balanced accuracy, each {split_by} held out in turn\n\n"
        "| K | zero-shot | zero-shot, sensor onboarded | LoRA only (paper) | adapted (fused) "
        "| adapted, its own cross-validation | probe RGB "
        "| probe touch | probe touch difference, full frame | folds |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )

    def f(v):
        return "-" if v is None else f"{v:.3f}"

    lines = [head]
    for key, s in summary.items():
        lines.append(
            f"| {key[1:]} | {f(s['zero_shot'])} | {f(s.get('zero_shot_onboarded'))} | "
            f"{f(s['lora_only'])} | {f(s['adapted'])} | {f(s.get('adapted_cv'))} | "
            f"{f(s['probe_rgb'])} | {f(s['probe_touch'])} | {f(s.get('probe_touch_frame'))} | {s['folds']} |"
        )
    return "\n".join(lines)
