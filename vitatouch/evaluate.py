"""The paper's evaluation suite on a dataset's test split.

Tasks: hardness and roughness accuracy (the model's closed-set label), descriptor recall (the
generated descriptors, duplicates removed and words outside the vocabulary dropped, against the
five references), semantic similarity (normalised MiniLM sentence embeddings of the generated and
the reference text, mean cosine; the paper uses Qwen3-Embedding), defect accuracy where the model
has a defect task (an adapter), and the mean task score (mean of hardness, roughness and recall,
as in the paper's Table III).
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vitatouch.data import Pair, read_background
from vitatouch.imageio import load_rgb
from vitatouch.sim.materials import VOCABULARY

_WORD = re.compile(r"[a-z][a-z\-]*")


def descriptors_in(text: str, vocabulary: Sequence[str] = VOCABULARY) -> list[str]:
    """Valid descriptors of a generated text: vocabulary words (multi-word ones included), in
    order, duplicates removed."""
    vocab = set(vocabulary)
    found: list[str] = []
    for chunk in re.split(r"[,;\n/]+|\band\b", text.lower()):
        chunk = chunk.strip(" .!?:\"'")
        words = _WORD.findall(chunk)
        candidates = [chunk] if chunk in vocab else words
        for w in candidates:
            if w in vocab and w not in found:
                found.append(w)
    return found


def descriptor_recall(
    prediction: str, reference: str | Sequence[str], vocabulary: Sequence[str] = VOCABULARY
) -> float:
    """|P ∩ G| / |G| with P the prediction's valid descriptors and G the reference's."""
    gold = (
        descriptors_in(reference, vocabulary)
        if isinstance(reference, str)
        else list(dict.fromkeys(reference))
    )
    if not gold:
        return 0.0
    pred = set(descriptors_in(prediction, vocabulary))
    return len(pred & set(gold)) / len(gold)


class SentenceEncoder:
    """all-MiniLM-L6-v2 sentence embeddings (mean pooling, l2-normalised), as sentence-transformers
    computes them."""

    def __init__(self) -> None:
        from transformers import AutoModel, AutoTokenizer

        from vitatouch.encoders import minilm_folder

        folder = minilm_folder()
        self.tokenizer = AutoTokenizer.from_pretrained(folder)
        self.model = AutoModel.from_pretrained(folder).eval()

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        from vitatouch.encoders import sentence_embeddings

        return sentence_embeddings(self.tokenizer, self.model, texts)


def semantic_similarity(
    predictions: Sequence[str], references: Sequence[str], encoder: SentenceEncoder | None = None
) -> list[float]:
    """Cosine of normalised sentence embeddings, one per pair of texts."""
    encoder = encoder or SentenceEncoder()
    a, b = encoder([p or " " for p in predictions]), encoder(list(references))
    return (a * b).sum(dim=1).tolist()


def _images(pair: Pair, modalities: Sequence[str]):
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
        rgb, tac, bg = _images(pair, modalities)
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
        out += image_features(model, [_images(p, ("vision", "tactile")) for p in pairs[start : start + 64]])
    return out


def fit_checkpoint_familiarity(
    model, train: Sequence[Pair], val: Sequence[Pair], out: str | Path
) -> dict | None:
    """The checkpoint's familiarity references (:mod:`vitatouch.familiarity`), fitted on its
    training pairs with thresholds on its validation pairs, written into ``out``; returns what
    ``meta.json`` keeps of them (None when there is too little to fit)."""
    from vitatouch.familiarity import fit_familiarity

    known = fit_familiarity(pair_image_features(model, train), pair_image_features(model, val))
    if known is None:
        return None
    Path(out).mkdir(parents=True, exist_ok=True)
    return {**known.save(out), "fitted_on": {"train_pairs": len(train), "val_pairs": len(val)}}


def best_temperature(scores: torch.Tensor, target: torch.Tensor, grid: torch.Tensor) -> tuple[float, float]:
    """The temperature of ``grid`` (the first, on a tie) minimising the log-loss of
    ``softmax(scores / T)`` against ``target``, and that log-loss."""
    nll = torch.tensor([float(torch.nn.functional.cross_entropy(scores / t, target)) for t in grid])
    i = int(nll.argmin())
    return float(grid[i]), float(nll[i])


def fit_confidence_temperatures(engine, pairs: Sequence[Pair], *, progress: bool = False) -> dict:
    """Per closed-set task, the temperature of the fused logits that minimises the log-loss on
    ``pairs`` (parts that neither training nor checkpoint selection saw), then the map from the
    confidence to the share right at it (isotonic). The fusion's weights
    were fitted on the validation split, whose parts the model did better on than on new ones
    (the validation split chose the checkpoint too), so its confidence runs high on new parts;
    neither moves the label. Returns ``{task: {"temperature", "confidence_map", "n",
    "nll_before", "nll_after", "ece_with_temperature", "brier", ...}}`` for meta.json's ``calibration``."""
    return fit_confidence_calibration(calibration_logits(engine, pairs, progress=progress))


@torch.no_grad()
def calibration_logits(engine, pairs: Sequence[Pair], *, progress: bool = False) -> dict[str, dict]:
    """Per closed-set task (the adapter's aside), every pair with an answer among the task's
    classes: ``logits``, the fused log-probabilities before any recalibration ((N, C));
    ``answers``, the right class's index ((N,)); ``pairs``, their ids; and ``familiarity``, the
    engine's judgement of each (what the station tempers an unfamiliar pair's confidence by).
    What :func:`fit_confidence_calibration` fits, and what a calibration is read on. A task
    whose pairs the press reader reads (their clips recorded forces) also comes under
    ``<task>+press`` with the reader in, the pairs under ``<task>`` then scored without it.
    """
    from tqdm import tqdm

    from vitatouch.press import PRESS_KEY

    rows: dict[str, list[tuple]] = {t: [] for t in engine.tasks}
    saved = engine.meta.pop("calibration", None)  # fit on the fusion's own logits
    try:
        for pair in tqdm(pairs, desc="calibrating", disable=not progress, file=sys.stderr, leave=False):
            rgb, tac, bg = _images(pair, ("vision", "tactile"))
            if rgb is None and tac is None:
                continue
            ctx = engine.encode(rgb, tac, background=bg, clip=pair_clip(pair, ("tactile",), engine.model))
            for task, classes in engine.tasks.items():
                q = pair.questions.get(task)
                if q is None or q.answer not in classes or task == engine.adapter_task:
                    continue
                seen = engine.familiarity(ctx, task)
                if engine.press_scores(ctx, task, classes) is not None:
                    # With its force the pair's confidence has its own map; without it (the same
                    # pair, its forces left out) the task's map is the one every other pair gets.
                    probs, _ = engine.class_scores(ctx, task, q.instruction, classes)
                    rows.setdefault(f"{task}{PRESS_KEY}", []).append(
                        (torch.log(probs.clamp_min(1e-12)), classes.index(q.answer), pair.pair_id, seen)
                    )
                    press, ctx.press = ctx.press, None
                    probs, _ = engine.class_scores(ctx, task, q.instruction, classes)
                    ctx.press = press
                else:
                    probs, _ = engine.class_scores(ctx, task, q.instruction, classes)
                rows[task].append(
                    (torch.log(probs.clamp_min(1e-12)), classes.index(q.answer), pair.pair_id, seen)
                )
    finally:
        if saved is not None:
            engine.meta["calibration"] = saved
    return {
        task: {
            "logits": torch.stack([r[0] for r in got]),
            "answers": torch.tensor([r[1] for r in got]),
            "pairs": [r[2] for r in got],
            "familiarity": [r[3] for r in got],
        }
        for task, got in rows.items()
        if got
    }


@torch.no_grad()
def fit_confidence_calibration(logits: dict[str, dict]) -> dict:
    """meta.json's ``calibration`` from :func:`calibration_logits`: per task with at least 20
    answers, the temperature minimising the log-loss, and the isotonic confidence map where it
    lowers the Brier score out of fold."""
    out = {}
    for task, got in logits.items():
        z, y = got["logits"], got["answers"]
        if len(y) < 20:
            continue
        best, best_nll = best_temperature(z, y, torch.exp(torch.linspace(math.log(0.25), math.log(8.0), 121)))
        # What one temperature cannot do (overconfident in the middle, underconfident at the
        # top): the share right at each confidence, by isotonic regression on the same parts.
        from sklearn.isotonic import IsotonicRegression

        p = torch.softmax(z / best, dim=1)
        conf = p.max(1).values.numpy()
        right = (p.argmax(1) == y).numpy().astype(float)

        def iso_fit(idx, conf=conf, right=right, floor=1.0 / z.shape[1]):
            return IsotonicRegression(y_min=floor, y_max=1.0, out_of_bounds="clip").fit(conf[idx], right[idx])

        # Kept only where it helps out of fold (the Brier score of the shown confidence over 5
        # folds of these parts): a step function fitted on a few hundred parts can also hurt.
        order = np.random.default_rng(0).permutation(len(conf))
        oof = conf.copy()
        for k in range(5):
            held = order[k::5]
            oof[held] = iso_fit(np.setdiff1d(order, held)).predict(conf[held])
        brier, brier_mapped = float(((conf - right) ** 2).mean()), float(((oof - right) ** 2).mean())
        out[task] = {
            "temperature": round(best, 4),
            "n": len(y),
            "nll_before": round(float(torch.nn.functional.cross_entropy(z, y)), 4),
            "nll_after": round(best_nll, 4),
            "ece_with_temperature": round(expected_calibration_error(conf.tolist(), right.tolist()), 4),
            "brier": round(brier, 4),
            "brier_mapped_out_of_fold": round(brier_mapped, 4),
        }
        if brier_mapped < brier:
            iso = iso_fit(order)
            out[task]["confidence_map"] = {
                "x": [round(float(v), 4) for v in iso.X_thresholds_],
                "y": [round(float(v), 4) for v in iso.y_thresholds_],
            }
    return out


def calibrate(
    model,
    pairs: list[Pair],
    tasks: dict[str, list[str]],
    descriptions: Sequence[str] = (),
    *,
    progress: bool = False,
    press_readers: dict | None = None,
) -> tuple[dict, dict]:
    """Confidence calibration per closed-set task on validation pairs.

    Returns ``(temperatures, fusion)``: the temperature T minimising the NLL of
    softmax(LLM scores / T) (searched on a log grid), and the weights ``llm``, ``vision`` and
    ``tactile`` of a fusion of the LLM's candidate scores with stage 1's alignment scores of each
    modality (non-negative, fitted by L-BFGS on the same NLL), which the engine uses for its label
    and confidence. With
    ``descriptions``, the same fusion for choosing a material description
    (:meth:`vitatouch.inference.Engine.describe`), fitted on the pairs whose true description is
    on their shortlist (the choice the fusion makes), its LLM weight kept only where the LLM
    turns significantly more choices right (:func:`_llm_only_if_it_helps`). With
    ``press_readers`` (:func:`fit_press_readers`, by task), the task's weights a second time
    with the reader's log-probabilities beside the other scores, on the pairs whose press
    recorded its force (``fusion.<task>.press``: the reader, those weights, and what each
    reached on validation), which the engine uses for a pair with forces.
    """
    from tqdm import tqdm

    from vitatouch.inference import DESCRIPTION_SHORTLIST, Engine

    engine = Engine(model, {"tasks": tasks, "descriptions": list(descriptions)})
    per_task: dict[str, list[tuple[torch.Tensor, torch.Tensor, int]]] = {t: [] for t in tasks}
    if descriptions:
        per_task["material"] = []
    single: dict[str, dict[str, list]] = {"vision": {}, "tactile": {}}
    readers = dict(press_readers or {})
    pressed: dict[str, dict[str, list]] = {"pair": {}, "tactile": {}}  # with the press reader's scores
    for pair in tqdm(pairs, desc="fusion", disable=not progress, file=sys.stderr):
        rgb, tac, bg = _images(pair, ("vision", "tactile"))
        if rgb is None and tac is None:
            continue
        clip = pair_clip(pair, ("tactile",), model)
        ctx = engine.encode(rgb, tac, background=bg, clip=clip)
        q = pair.questions.get("material")
        if descriptions and q is not None and q.answer in descriptions:
            align = engine.description_alignment(ctx)
            top = torch.topk(align, min(DESCRIPTION_SHORTLIST, len(align))).indices.tolist()
            truth = list(descriptions).index(q.answer)
            if truth in top:  # the fusion only decides within the shortlist
                cands = [descriptions[i] for i in top]
                parts = engine.alignment_by_modality(ctx, descriptions)
                per_task["material"].append(
                    (
                        engine.description_scores(ctx, q.instruction, cands),
                        _stack_modalities(parts, top),
                        top.index(truth),
                    )
                )
        # The same pair with one image, for the weights a one-modality question uses.
        alone = (
            {
                "vision": engine.encode(rgb, None),
                "tactile": engine.encode(None, tac, background=bg, clip=clip),
            }
            if rgb is not None and tac is not None
            else {}
        )
        for task, classes in tasks.items():
            q = pair.questions.get(task)
            if q is None or q.answer not in classes:
                continue
            for name, one in alone.items():
                single[name].setdefault(task, []).append(
                    (
                        engine.score(one, q.instruction, classes),
                        engine.alignment(one, classes)[None],
                        classes.index(q.answer),
                    )
                )
            row = (
                engine.score(ctx, q.instruction, classes),
                _stack_modalities(engine.alignment_by_modality(ctx, classes)),
                classes.index(q.answer),
            )
            per_task[task].append(row)
            reader = readers.get(task)
            if reader is not None and ctx.press is not None and "tactile" in ctx.modality_embeddings:
                lp = reader.log_probs(ctx.modality_embeddings["tactile"], ctx.press)
                pressed["pair"].setdefault(task, []).append((*row, lp))
                if "tactile" in alone:
                    one = single["tactile"][task][-1]
                    pressed["tactile"].setdefault(task, []).append((*one, lp))
    temperatures, fusion = {}, {}
    grid = torch.logspace(-1.5, 1.5, 61)
    for task, items in per_task.items():
        if len(items) < 4:
            continue
        llm = torch.stack([a for a, _, _ in items])
        align = torch.stack([b for _, b, _ in items])
        target = torch.tensor([y for _, _, y in items])
        best_t, _ = best_temperature(llm, target, grid)
        if task != "material":  # a description has no confidence to calibrate, only a choice
            temperatures[task] = round(best_t, 4)
        fusion[task] = _fit_fusion(llm, align, target, best_t)
        if task == "material":
            fusion[task] = _llm_only_if_it_helps(fusion[task], llm, align, target)
        # A question with one image has its own weights: those of the pair with both describe
        # how much each modality adds to the other, and a modality that adds nothing (weight 0)
        # would otherwise leave a one-image question with no score at all.
        for name, by_task in single.items():
            rows = by_task.get(task, [])
            if len(rows) >= 4:
                fitted = _fit_fusion(
                    torch.stack([a for a, _, _ in rows]),
                    torch.stack([b for _, b, _ in rows]),
                    torch.tensor([y for _, _, y in rows]),
                    best_t,
                )
                fusion[task].setdefault("alone", {})[name] = {"llm": fitted["llm"], "align": fitted["vision"]}
        if task in readers and len(pressed["pair"].get(task, [])) >= 8:
            fusion[task]["press"] = _fit_press_fusion(readers[task], pressed, task, fusion[task], best_t)
    return temperatures, fusion


def _fit_press_fusion(reader, pressed: dict, task: str, weights: dict, temperature: float) -> dict:
    """The task's fusion weights refitted with the press reader's scores beside the others, for
    the pair and for touch alone, and what the reader, the fusion without it and the fusion with
    it get right on the validation pairs whose press has forces."""
    rows = pressed["pair"][task]
    llm, align, lp = (torch.stack([r[i] for r in rows]) for i in (0, 1, 3))
    target = torch.tensor([r[2] for r in rows])
    fitted = _fit_fusion(llm, align, target, temperature, press=lp)
    without = weights["llm"] * llm + weights["vision"] * align[:, 0] + weights["tactile"] * align[:, 1]
    with_press = (
        fitted["llm"] * llm
        + fitted["vision"] * align[:, 0]
        + fitted["tactile"] * align[:, 1]
        + fitted["press"] * lp
    )

    def share(logits: torch.Tensor) -> float:
        return round(float((logits.argmax(1) == target).float().mean()), 4)

    val = {
        "n": len(rows),
        "reader": share(lp),
        "fusion_without": share(without),
        "fusion_with": share(with_press),
    }
    out = {**reader.to_dict(), **fitted, "val": val}
    touch = pressed["tactile"].get(task, [])
    if len(touch) >= 8:
        t_llm, t_align, t_lp = (torch.stack([r[i] for r in touch]) for i in (0, 1, 3))
        one = _fit_fusion(t_llm, t_align, torch.tensor([r[2] for r in touch]), temperature, press=t_lp)
        out["alone"] = {"tactile": {"llm": one["llm"], "align": one["vision"], "press": one["press"]}}
    return out


@torch.no_grad()
def pair_tactile_embedding(model, pair: Pair, clip) -> torch.Tensor:
    """The pair's tactile shared-space embedding (d,), as :meth:`Engine.encode` computes it
    for the pair's touch and press ``clip``, through the tactile path alone (no LLM)."""
    _, tac, bg = _images(pair, ("tactile",))
    queries, _ = model.encode_touches([(tac if tac is not None else clip.contact, bg, clip)])
    return model.shared_embedding(queries, "tactile")[0]


@torch.no_grad()
def fit_press_readers(
    model, pairs: Sequence[Pair], tasks: dict[str, list[str]], *, progress: bool = False
) -> dict:
    """A press reader (:class:`vitatouch.press.PressReader`) per task of
    :data:`vitatouch.press.PRESS_TASKS` the checkpoint answers, fitted on ``pairs`` (the training
    split) whose clip recorded its force: each pair's tactile shared-space embedding, as the
    engine encodes it, and its press's mechanics. Empty where the model reads one frame or too
    few pairs have a press with forces."""
    from tqdm import tqdm

    from vitatouch.press import PRESS_TASKS, fit_press_reader, press_features

    wanted = {t: c for t, c in tasks.items() if t in PRESS_TASKS}
    if not wanted or model.cfg.tactile.frames == 1:
        return {}
    rows: dict[str, list] = {t: [] for t in wanted}
    was_training = model.training
    model.eval()
    try:
        for pair in tqdm(pairs, desc="press reader", disable=not progress, file=sys.stderr):
            answers = {t: pair.questions[t].answer for t in wanted if t in pair.questions}
            answers = {t: a for t, a in answers.items() if a in wanted[t]}
            if not answers or pair.tactile_clip is None:
                continue
            clip = pair_clip(pair, ("tactile",), model)
            features = press_features(clip)
            if features is None:
                continue
            embedding = pair_tactile_embedding(model, pair, clip).float().numpy()
            for task, answer in answers.items():
                rows[task].append((embedding, features, wanted[task].index(answer)))
    finally:
        model.train(was_training)
    readers = {}
    for task, got in rows.items():
        if not got:
            continue
        reader = fit_press_reader(
            task,
            list(wanted[task]),
            np.stack([r[0] for r in got]),
            np.stack([r[1] for r in got]),
            np.array([r[2] for r in got]),
        )
        if reader is not None:
            readers[task] = reader
    return readers


#: Significance a description's LLM must show on validation to be kept: the one-sided sign test
#: of the choices it turns right against those it turns wrong (McNemar's exact test).
LLM_KEEP_P = 0.05


def _sign_test_p(wins: int, losses: int) -> float:
    """One-sided exact sign test: the chance of ``wins`` or more of ``wins + losses`` changed
    choices going the LLM's way if it helped no more than it hurt."""
    n = wins + losses
    return sum(math.comb(n, i) for i in range(wins, n + 1)) / 2**n if n else 1.0


def _llm_only_if_it_helps(
    weights: dict, llm: torch.Tensor, align: torch.Tensor, target: torch.Tensor
) -> dict:
    """The fitted description weights, with the LLM's set to 0 unless it makes significantly
    more validation choices right than the shared space alone (:data:`LLM_KEEP_P`, of the choices
    it changes): scoring six descriptions with the LLM costs about 0.35 s a question here, and a
    fit can give it weight for a gain of one choice in hundreds, which is noise, not accuracy.
    The counts are recorded in the weights (``llm_test``) so the choice can be read back."""
    if weights["llm"] <= 0:
        return weights
    shared = weights["vision"] * align[:, 0] + weights["tactile"] * align[:, 1]
    right_with = (shared + weights["llm"] * llm).argmax(1) == target
    right_without = shared.argmax(1) == target
    wins = int((right_with & ~right_without).sum())
    losses = int((right_without & ~right_with).sum())
    p = _sign_test_p(wins, losses)
    test = {"n": int(target.numel()), "turned_right": wins, "turned_wrong": losses, "p": round(p, 4)}
    kept = wins > losses and p < LLM_KEEP_P
    return {**weights, "llm": weights["llm"] if kept else 0.0, "llm_test": test}


MODALITIES = ("vision", "tactile")


def _stack_modalities(parts: dict[str, torch.Tensor], index: list[int] | None = None) -> torch.Tensor:
    """(2, C) alignment scores, vision then touch (zeros for an absent modality)."""
    some = next(iter(parts.values()))
    rows = [parts.get(m, torch.zeros_like(some)) for m in MODALITIES]
    out = torch.stack(rows)
    return out[:, index] if index is not None else out


#: Bounds of the fusion's log-weights (weights e^-10 .. e^5): on a small validation set that some
#: weighting separates, the unbounded optimum runs away (weights of 1e11, then an overflow).
_LOG_WEIGHT_BOUNDS = (-10.0, 5.0)


def _fit_fusion(
    llm: torch.Tensor,
    align: torch.Tensor,
    target: torch.Tensor,
    temperature: float,
    press: torch.Tensor | None = None,
) -> dict:
    """Non-negative weights of the LLM's scores (N, C) and of each modality's alignment scores
    (N, 2, C) minimising the NLL (L-BFGS on their logs): a modality that validation finds weak
    gets a small weight instead of diluting the other. ``align`` (N, 1, C): one alignment score
    (a one-image question), whose weight comes back as ``vision``. ``press`` (N, C): the press
    reader's log-probabilities (:mod:`vitatouch.press`), weighed with the others as ``press``."""
    if align.shape[1] == 1:
        align = torch.cat([align, torch.zeros_like(align)], dim=1)
    parts = [llm, align[:, 0], align[:, 1], *([press] if press is not None else [])]
    start = [math.log(1.0 / temperature), math.log(0.1), math.log(0.1), math.log(0.1)][: len(parts)]
    w = torch.tensor(start, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        e = w.clamp(*_LOG_WEIGHT_BOUNDS).exp()
        logits = sum(e[i] * part for i, part in enumerate(parts))
        loss = torch.nn.functional.cross_entropy(logits, target)
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    e = w.detach().clamp(*_LOG_WEIGHT_BOUNDS).exp()
    names = ("llm", "vision", "tactile", "press")[: len(parts)]
    if not torch.isfinite(e).all():  # a degenerate set: the LLM's scores alone, as without fusion
        return {n: round(1.0 / temperature, 5) if n == "llm" else 0.0 for n in names}
    return {n: round(float(v), 5) for n, v in zip(names, e, strict=True)}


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


def reliability_bins(confidences: Sequence[float], correct: Sequence[bool], bins: int = 10) -> list[dict]:
    """The reliability diagram's bins: for each confidence interval ``(lo, hi]`` with answers in
    it, how many, their mean confidence and the share right (a calibrated model's lie on the
    diagonal)."""
    out = []
    for b in range(bins):
        lo, hi = b / bins, (b + 1) / bins
        idx = [i for i, c in enumerate(confidences) if lo < c <= hi or (b == 0 and c == 0)]
        if idx:
            out.append(
                {
                    "lo": lo,
                    "hi": hi,
                    "n": len(idx),
                    "confidence": sum(confidences[i] for i in idx) / len(idx),
                    "accuracy": sum(correct[i] for i in idx) / len(idx),
                }
            )
    return out


def expected_calibration_error(
    confidences: Sequence[float], correct: Sequence[bool], bins: int = 10
) -> float:
    """The answers' share-weighted gap between confidence and accuracy over the bins."""
    total = len(confidences)
    return sum(
        b["n"] / total * abs(b["accuracy"] - b["confidence"])
        for b in reliability_bins(confidences, correct, bins)
    )


def calibration_noise(
    confidences: Sequence[float], observed: float, bins: int = 10, draws: int = 2000, seed: int = 0
) -> dict:
    """What the expected calibration error of these answers would be by chance alone: the ECE
    of a perfectly calibrated model with the same confidences (each answer right with the
    probability it states), over ``draws`` simulated test sets. On a couple of hundred answers
    that is about 0.04, so an ECE near it says nothing about miscalibration. Returns its
    median, its 95th percentile and ``p``, the share of draws at or above ``observed``."""
    import numpy as np

    conf = np.asarray(confidences, dtype=float)
    if conf.size == 0:
        return {"median": 0.0, "q95": 0.0, "p": 1.0, "draws": 0}
    edges = np.arange(1, bins + 1) / bins  # reliability_bins' (lo, hi], the same floats
    which = np.minimum(np.searchsorted(edges, conf, side="left"), bins - 1)
    counts = np.bincount(which, minlength=bins)
    mean_conf = np.bincount(which, weights=conf, minlength=bins) / np.maximum(counts, 1)
    right = np.random.default_rng(seed).random((draws, conf.size)) < conf  # (draws, n)
    hits = np.stack([np.bincount(which, weights=r, minlength=bins) for r in right])
    gaps = np.abs(hits / np.maximum(counts, 1) - mean_conf) * counts / conf.size
    sims = gaps.sum(axis=1)
    return {
        "median": round(float(np.median(sims)), 4),
        "q95": round(float(np.quantile(sims, 0.95)), 4),
        "p": round(float((sims >= observed - 1e-12).mean()), 4),
        "draws": draws,
    }


def plot_reliability(metrics: dict, path: Path, title: str) -> None:
    """Each closed-set task's reliability diagram (the share right per confidence bin, with its
    number of answers; the dots at each bin's mean confidence) with its expected calibration
    error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [k[: -len("_reliability")] for k in metrics if k.endswith("_reliability")]
    if not tasks:
        return
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        bins = metrics[f"{task}_reliability"]
        total = sum(b["n"] for b in bins) or 1
        ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1)
        centres = [(b["lo"] + b["hi"]) / 2 for b in bins]
        ax.bar(centres, [b["accuracy"] for b in bins], width=0.09, color="tab:blue", alpha=0.6)
        for x, b in zip(centres, bins, strict=True):  # how many answers each bar is
            ax.text(x, min(0.97, b["accuracy"] + 0.02), str(b["n"]), ha="center", fontsize=7)
        ax.plot([b["confidence"] for b in bins], [b["accuracy"] for b in bins], "o-", color="tab:orange")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("confidence")
        ax.set_ylabel("accuracy")
        noise = metrics.get(f"{task}_ece_noise", {}).get("median")
        by_chance = f", by chance {noise:.3f}" if noise is not None else ""
        ece = metrics.get(f"{task}_ece", float("nan"))
        ax.set_title(f"{task} (n={total})\nECE {ece:.3f}{by_chance}", fontsize=10)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


PAPER = {
    "full": {
        "hardness_accuracy": 0.8889,
        "roughness_accuracy": 0.7513,
        "descriptor_recall": 0.5481,
        "mean_task_score": 0.7295,
        "semantic_similarity": 0.9009,
    },
    "vision only": {
        "hardness_accuracy": 0.7381,
        "roughness_accuracy": 0.6111,
        "descriptor_recall": 0.3228,
        "mean_task_score": 0.5573,
    },
    "touch only": {
        "hardness_accuracy": 0.6825,
        "roughness_accuracy": 0.5820,
        "descriptor_recall": 0.0840,
        "mean_task_score": 0.4495,
    },
    "without stage 1": {
        "hardness_accuracy": 0.8480,
        "roughness_accuracy": 0.7250,
        "descriptor_recall": 0.1746,
        "mean_task_score": 0.5825,
    },
}


def markdown_table(variants: dict[str, dict]) -> str:
    cols = [
        ("hardness_accuracy", "Hardness acc."),
        ("roughness_accuracy", "Roughness acc."),
        ("descriptor_recall", "Descriptor recall"),
        ("semantic_similarity", "Semantic sim."),
        ("defect_accuracy", "Defect acc."),
        ("mean_task_score", "Mean task score"),
        ("hardness_ece", "Hardness ECE"),
        ("roughness_ece", "Roughness ECE"),
    ]
    present = [c for c in cols if any(c[0] in v for v in variants.values())]
    lines = [
        "| Variant | " + " | ".join(n for _, n in present) + " | Paper mean |",
        "|---|" + "---|" * (len(present) + 1),
    ]
    for name, m in variants.items():
        cells = []
        for key, _ in present:
            v = m.get(key)
            cells.append(
                "-"
                if v is None
                else (
                    f"{v:.3f}" if key == "semantic_similarity" or key.endswith("_ece") else f"{100 * v:.2f}%"
                )
            )
        paper = PAPER.get(name, {}).get("mean_task_score")
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {'-' if paper is None else f'{100 * paper:.2f}%'} |"
        )
    return "\n".join(lines) + "\n"


def plot_confusions(metrics: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mats = [(k[: -len("_confusion")], v) for k, v in metrics.items() if k.endswith("_confusion")]
    if not mats:
        return
    fig, axes = plt.subplots(1, len(mats), figsize=(4.2 * len(mats), 4), squeeze=False)
    for ax, (task, conf) in zip(axes[0], mats, strict=True):
        m = conf["matrix"]
        ax.imshow(m, cmap="Blues")
        ax.set_xticks(range(len(conf["classes"])), conf["classes"], rotation=45, ha="right")
        ax.set_yticks(range(len(conf["classes"])), conf["classes"])
        for i, row in enumerate(m):
            for j, v in enumerate(row):
                ax.text(j, i, str(v), ha="center", va="center")
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(task)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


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
