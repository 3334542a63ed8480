"""What is fitted on a checkpoint's validation answers after training: the confidence's
temperatures and recalibration, the fusion of the LLM's scores with the alignment (and the press
reader, where clips recorded forces), and the familiarity references."""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from vitatouch.data import Pair
from vitatouch.evaluate import pair_clip, pair_image_features, pair_images
from vitatouch.metrics import expected_calibration_error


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
            rgb, tac, bg = pair_images(pair, ("vision", "tactile"))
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
        rgb, tac, bg = pair_images(pair, ("vision", "tactile"))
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
    _, tac, bg = pair_images(pair, ("tactile",))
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
def fit_logistic(
    x: np.ndarray,
    y: np.ndarray,
    n_classes: int,
    c: float,
    *,
    dim_scaled: bool = True,
    max_iter: int = 2000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An L2-regularised multinomial logistic regression (scikit-learn's, strength ``c``) on the
    standardised features ``x`` (N, D): ``(mean, scale, weight (n_classes, D), bias)``, read as
    ``softmax(weight @ ((x - mean) / scale) + bias)``. ``dim_scaled``: the standardised features
    are also divided by sqrt(D) while fitting (folded into ``weight``), so a strength means the
    same for 2,560 features as for 6. A class absent from ``y`` gets a bias of -30 (never
    chosen); a binary fit gets one row a class. The one logistic fitter of the project: an
    adapter's heads (:mod:`finetune.heads`) and the press reader (:mod:`vitatouch.press`)."""
    from sklearn.linear_model import LogisticRegression

    x = np.asarray(x, float)
    y = np.asarray(y)
    mean = x.mean(axis=0)
    scale = x.std(axis=0) + 1e-6
    norm = math.sqrt(x.shape[1]) if dim_scaled else 1.0
    z = (x - mean) / scale / norm
    present = np.unique(y)
    weight = np.zeros((n_classes, x.shape[1]))
    bias = np.full(n_classes, -30.0)
    if len(present) == 1:
        bias[present[0]] = 0.0
    else:
        lr = LogisticRegression(C=c, max_iter=max_iter, random_state=seed).fit(z, y)
        coef, icpt = lr.coef_, lr.intercept_
        if len(present) == 2 and coef.shape[0] == 1:  # sklearn's binary form: one row
            coef, icpt = np.vstack([-coef / 2, coef / 2]), np.array([-icpt[0] / 2, icpt[0] / 2])
        for row, cls in enumerate(lr.classes_):
            weight[cls], bias[cls] = coef[row], icpt[row]
    return mean, scale, weight / norm, bias


#: The largest weight the checkpoint's fusion gives a score (e^5, as its log-weights were bounded).
FUSION_MAX_WEIGHT = math.exp(5.0)


def fit_weights(
    parts: Mapping[str, torch.Tensor],
    y: torch.Tensor,
    penalty: float = 0.0,
    *,
    max_weight: float = 8.0,
    start: Sequence[float] | None = None,
) -> dict[str, float]:
    """Non-negative weights of the given scores (each (N, C): log-probabilities, or any logits)
    minimising the log-loss of their weighted sum plus ``penalty`` times the weights' sum, each
    at most ``max_weight`` so a separable set cannot run them away. The problem is convex; it is
    solved within its bounds (L-BFGS-B, from ``start`` or equal weights), so a component that
    does not pay its price comes out at exactly 0. The one fitter of weights over scores: the
    checkpoint's fusion (:func:`calibrate`) and an adapter's heads (:mod:`finetune.heads`)."""
    from scipy.optimize import minimize

    names = list(parts)
    if not names:
        return {}
    # A log-probability of -inf times a weight of exactly 0 would be NaN: floor them.
    stack = torch.stack([parts[n].double().clamp(min=-1e4) for n in names])  # (M, N, C)

    def loss_and_grad(w: np.ndarray):
        wt = torch.tensor(w, dtype=torch.float64, requires_grad=True)
        loss = torch.nn.functional.cross_entropy((wt[:, None, None] * stack).sum(0), y) + penalty * wt.sum()
        loss.backward()
        return float(loss.detach()), wt.grad.numpy().copy()

    if start is None:
        x0 = np.full(len(names), 1.0 / len(names))
    else:
        x0 = np.clip(np.asarray(start, float), 0.0, max_weight)
    bounds = [(0.0, max_weight)] * len(names)
    with torch.enable_grad():
        fit = minimize(loss_and_grad, x0, jac=True, method="L-BFGS-B", bounds=bounds)
    return {n: round(float(w), 5) for n, w in zip(names, fit.x, strict=True)}


def _fit_fusion(
    llm: torch.Tensor,
    align: torch.Tensor,
    target: torch.Tensor,
    temperature: float,
    press: torch.Tensor | None = None,
) -> dict:
    """Non-negative weights of the LLM's scores (N, C) and of each modality's alignment scores
    (N, 2, C) minimising the NLL (:func:`fit_weights`): a modality that validation finds weak
    gets a small weight instead of diluting the other. ``align`` (N, 1, C): one alignment score
    (a one-image question), whose weight comes back as ``vision``. ``press`` (N, C): the press
    reader's log-probabilities (:mod:`vitatouch.press`), weighed with the others as ``press``."""
    if align.shape[1] == 1:
        align = torch.cat([align, torch.zeros_like(align)], dim=1)
    parts = [llm, align[:, 0], align[:, 1], *([press] if press is not None else [])]
    names = ("llm", "vision", "tactile", "press")[: len(parts)]
    start = [1.0 / temperature, 0.1, 0.1, 0.1][: len(parts)]
    w = fit_weights(dict(zip(names, parts, strict=True)), target, max_weight=FUSION_MAX_WEIGHT, start=start)
    e = torch.tensor([w[n] for n in names])
    if not torch.isfinite(e).all():  # a degenerate set: the LLM's scores alone, as without fusion
        return {n: round(1.0 / temperature, 5) if n == "llm" else 0.0 for n in names}
    return {n: round(float(v), 5) for n, v in zip(names, e, strict=True)}
