"""The paper's evaluation suite on a dataset's test split.

Tasks: hardness and roughness accuracy (the model's closed-set label), descriptor recall (the
generated descriptors, duplicates removed and words outside the vocabulary dropped, against the
five references), semantic similarity (normalised MiniLM sentence embeddings of the generated and
the reference text, mean cosine; the paper uses Qwen3-Embedding), defect accuracy where the model
has a defect task (an adapter), and the mean task score (mean of hardness, roughness and recall,
as in the paper's Table III).

This module asks the model and collects its answers; the scores are :mod:`vitatouch.metrics`',
what is fitted on validation answers (temperatures, fusion, press reader, familiarity)
:mod:`vitatouch.fitting`'s, and the table and plots :mod:`vitatouch.report`'s.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import torch

from vitatouch.data import Pair, read_background
from vitatouch.imageio import load_rgb
from vitatouch.metrics import (
    SentenceEncoder,
    calibration_noise,
    descriptor_recall,
    expected_calibration_error,
    reliability_bins,
    semantic_similarity,
)


def pair_images(pair: Pair, modalities: Sequence[str]):
    """The pair's RGB image, tactile image and tactile background, each ``None`` if absent or
    not among ``modalities``."""
    rgb = load_rgb(pair.rgb, what="RGB image") if pair.rgb is not None and "vision" in modalities else None
    tac = (
        load_rgb(pair.tactile, what="tactile image")
        if pair.tactile is not None and "tactile" in modalities
        else None
    )
    bg = (
        read_background(pair.tactile_background)
        if tac is not None and pair.tactile_background is not None
        else None
    )
    return rgb, tac, bg


def pair_clip(pair: Pair, modalities: Sequence[str], model):
    """The pair's press clip where ``model`` reads clips and touch is among ``modalities``."""
    if pair.tactile_clip is None or "tactile" not in modalities or model.cfg.tactile.frames == 1:
        return None
    from vitatouch.tactile.clip import read_clip

    return read_clip(pair.tactile_clip)


@torch.no_grad()
def evaluate_pairs(
    model,
    meta: dict,
    pairs: list[Pair],
    *,
    modalities: Sequence[str] = ("vision", "tactile"),
    progress: bool = True,
    engine=None,
    sentence_encoder: SentenceEncoder | None = None,
) -> dict:
    """Ask every question of every pair through the inference engine and score the answers."""
    from tqdm import tqdm

    from vitatouch.familiarity import temper
    from vitatouch.inference import Engine

    engine = engine or Engine(model, meta)
    tasks = engine.tasks
    rows: list[dict] = []
    pending: list[tuple] = []  # descriptions: generated in batches at the end
    skipped: dict[str, int] = {}  # per task: pairs whose truth is not among the model's classes

    def flush() -> None:
        texts = engine.generate_many(
            [(c, q.instruction) for c, q, _, _ in pending], max_new_tokens=20, no_repeat=True, task="material"
        )
        for (_, q, pid, chosen), text in zip(pending, texts, strict=True):
            row = {"pair_id": pid, "task": "material", "truth": q.answer, "prediction": text}
            if chosen is not None:  # the engine's answer; the free generation is kept beside it
                row.update(prediction=chosen, prediction_generated=text)
            rows.append(row)
        pending.clear()

    for pair in tqdm(pairs, desc="evaluating", disable=not progress, file=sys.stderr, leave=False):
        rgb, tac, bg = pair_images(pair, modalities)
        if rgb is None and tac is None:
            continue
        ctx = engine.encode(rgb, tac, background=bg, clip=pair_clip(pair, modalities, engine.model))
        for task, q in pair.questions.items():
            if task == "material":
                chosen = engine.describe(ctx, q.instruction)[0] if engine.descriptions else None
                pending.append((ctx, q, pair.pair_id, chosen))
            elif task in tasks:
                truth = _truth(engine, pair, task, q)
                if truth not in tasks[task]:  # a class the model has no answer for
                    skipped[task] = skipped.get(task, 0) + 1
                    continue
                probs, raw = engine.class_scores(ctx, task, q.instruction, tasks[task])
                known = engine.familiarity(ctx, task)
                probs = temper(probs, known)  # the confidence the station shows
                rows.append(
                    {
                        "pair_id": pair.pair_id,
                        "task": task,
                        "truth": truth,
                        "prediction": tasks[task][int(probs.argmax())],
                        "confidence": float(probs.max()),
                        "familiar": None if known is None else known["familiar"],
                        "prediction_llm_only": tasks[task][int(raw.argmax())],
                        "scores": [float(s) for s in raw],
                    }
                )
        ctx.cache = None  # the batched generation needs only the prefix; free the caches
        ctx.caches.clear()
        if len(pending) >= 16:
            flush()
    if pending:
        flush()
    metrics = score_rows(rows, tasks, sentence_encoder)
    for task, n in skipped.items():
        metrics[f"{task}_outside_classes_n"] = n
    return {"metrics": metrics, "rows": rows}


def _truth(engine, pair: Pair, task: str, q) -> str:
    """The right answer to judge a closed-set task on. An adapter is judged on the label set it
    was trained on, where the dataset labels the pair under it (VitaSim asks its defect question
    with the type-and-site answer, "Scratch, centre", and labels the pair "Scratch" under
    ``defect`` too); otherwise the annotation's own answer."""
    if task == engine.adapter_task and engine.adapter_label_set:
        return pair.labels.get(engine.adapter_label_set, q.answer)
    return q.answer


def score_rows(
    rows: list[dict], tasks: dict[str, list[str]], sentence_encoder: SentenceEncoder | None = None
) -> dict:
    metrics: dict[str, float | int | dict] = {}
    for task, classes in tasks.items():
        sub = [r for r in rows if r["task"] == task]
        if not sub:
            continue
        metrics[f"{task}_accuracy"] = sum(r["prediction"] == r["truth"] for r in sub) / len(sub)
        if all("prediction_llm_only" in r for r in sub):
            metrics[f"{task}_accuracy_llm_only"] = sum(
                r["prediction_llm_only"] == r["truth"] for r in sub
            ) / len(sub)
        if all("confidence" in r for r in sub):
            confidences = [r["confidence"] for r in sub]
            correct = [r["prediction"] == r["truth"] for r in sub]
            metrics[f"{task}_ece"] = expected_calibration_error(confidences, correct)
            metrics[f"{task}_ece_noise"] = calibration_noise(confidences, metrics[f"{task}_ece"])
            metrics[f"{task}_reliability"] = reliability_bins(confidences, correct)
        conf = [[0] * len(classes) for _ in classes]
        for r in sub:
            conf[classes.index(r["truth"])][classes.index(r["prediction"])] += 1
        metrics[f"{task}_confusion"] = {"classes": classes, "matrix": conf}
        metrics[f"{task}_n"] = len(sub)
        judged = [r["familiar"] for r in sub if r.get("familiar") is not None]
        if judged:  # the share of the pairs the model finds like what it learnt
            metrics[f"{task}_familiar"] = sum(judged) / len(judged)
    mat = [r for r in rows if r["task"] == "material"]
    if mat:
        metrics["descriptor_recall"] = sum(descriptor_recall(r["prediction"], r["truth"]) for r in mat) / len(
            mat
        )
        sims = semantic_similarity(
            [r["prediction"] for r in mat], [r["truth"] for r in mat], sentence_encoder
        )
        for r, s in zip(mat, sims, strict=True):
            r["similarity"] = s
        metrics["semantic_similarity"] = sum(sims) / len(sims)
        metrics["material_n"] = len(mat)
        if all("prediction_generated" in r for r in mat):  # free generation, for comparison
            gen = [r["prediction_generated"] for r in mat]
            metrics["descriptor_recall_generated"] = sum(
                descriptor_recall(g, r["truth"]) for g, r in zip(gen, mat, strict=True)
            ) / len(mat)
            metrics["semantic_similarity_generated"] = sum(
                semantic_similarity(gen, [r["truth"] for r in mat], sentence_encoder)
            ) / len(mat)
    parts = [
        metrics[k] for k in ("hardness_accuracy", "roughness_accuracy", "descriptor_recall") if k in metrics
    ]
    if parts:
        metrics["mean_task_score"] = sum(parts) / len(parts)
    return metrics


@torch.no_grad()
def image_features(model, images: Sequence[tuple], batch: int = 16) -> list[dict[str, torch.Tensor]]:
    """Each (rgb, tactile, background) triple's pooled encoder features of its images (``vision``,
    ``tactile``: what the familiarity references and the adapter heads read; either image may
    be None), batched, without the LLM."""
    from vitatouch.encoders import to_tensor
    from vitatouch.heads import pool_tokens

    cfg = model.cfg
    out: list[dict[str, torch.Tensor]] = []
    was_training = model.training
    model.eval()
    for start in range(0, len(images), batch):
        chunk = list(images[start : start + batch])
        feats: list[dict[str, torch.Tensor]] = [{} for _ in chunk]
        have_v = [i for i, (rgb, _, _) in enumerate(chunk) if rgb is not None]
        have_t = [i for i, (_, tac, _) in enumerate(chunk) if tac is not None]
        if have_v:
            tok = model.vision_tokens(to_tensor([chunk[i][0] for i in have_v], cfg.vision.image_size))
            for j, i in enumerate(have_v):
                feats[i]["vision"] = pool_tokens(tok[j : j + 1])[0].float()
        if have_t:
            frames = [model.tactile_input(chunk[i][1], chunk[i][2]) for i in have_t]
            tok = model.tactile_tokens(to_tensor(frames, cfg.tactile.image_size))
            for j, i in enumerate(have_t):
                feats[i]["tactile"] = pool_tokens(tok[j : j + 1])[0].float()
        out += feats
    model.train(was_training)
    return out


def pair_image_features(model, pairs: Sequence[Pair]) -> list[dict[str, torch.Tensor]]:
    """:func:`image_features` of a dataset's pairs (their images read 64 pairs at a time)."""
    out: list[dict[str, torch.Tensor]] = []
    for start in range(0, len(pairs), 64):
        out += image_features(
            model, [pair_images(p, ("vision", "tactile")) for p in pairs[start : start + 64]]
        )
    return out


def routing_accuracy(engine, pairs: Sequence[Pair]) -> dict[str, dict]:
    """How often each task's questions of ``pairs`` (their held-out paraphrases on a test split)
    reach that task through the engine's router, per task: {"n", "accuracy"}. A task the engine
    does not answer (defect questions with no defect adapter on) is left out, not counted 0."""
    answered = set(engine.routed_tasks)
    hits: dict[str, list[bool]] = {}
    for pair in pairs:
        for q in pair.questions.values():
            if q.task in answered:
                hits.setdefault(q.task, []).append(engine.route(q.instruction) == q.task)
    return {t: {"n": len(v), "accuracy": round(sum(v) / len(v), 4)} for t, v in sorted(hits.items())}


def simple_baselines(data_dir: Path, test_pairs: list[Pair], train_pairs: list[Pair]) -> dict:
    """What a simple model gets on the same split, so the figures have a floor to stand on.

    Closed-set tasks: the dataset's own datasheet baselines (majority class, colour-histogram
    logistic regression) where ``datasheet.json`` has them. Descriptors: always answering the
    training split's most common description.
    """
    import json
    from collections import Counter

    out: dict[str, dict] = {}
    sheet = Path(data_dir) / "datasheet.json"
    if sheet.is_file():
        try:
            tasks = json.loads(sheet.read_text()).get("baselines", {}).get("tasks", {})
        except (OSError, ValueError):
            tasks = {}
        for task in ("hardness", "roughness"):
            if task in tasks:
                out[task] = {k: tasks[task][k] for k in ("majority", "colour_histogram") if k in tasks[task]}
    common = Counter(p.questions["material"].answer for p in train_pairs if "material" in p.questions)
    refs = [p.questions["material"].answer for p in test_pairs if "material" in p.questions]
    if common and refs:
        guess = common.most_common(1)[0][0]
        out["material"] = {
            "most_common_description": guess,
            "descriptor_recall": sum(descriptor_recall(guess, r) for r in refs) / len(refs),
            "semantic_similarity": sum(semantic_similarity([guess] * len(refs), refs)) / len(refs),
        }
    return out
