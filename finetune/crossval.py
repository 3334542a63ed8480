"""An adaptation whose every example trains it, measured by cross-validation over parts.

Issue 48 ("K means K"): a fixed validation and test carve-out took examples from the operator's
K (a K=10 hardness run validated on 10 pairs on which every component scored 0.50) and asked
for K + 2 a class. Here all K examples of each class train the adapter, and what the carve-outs
did is done out of fold:

- the examples are folded by part (:func:`finetune.heads.folds`, at most :data:`LLM_FOLDS`
  folds, stratified by class; over examples where a class is on fewer than three parts);
- per fold a LoRA is trained on the other folds' examples, the whole schedule (no early
  stopping: the held-out part must not choose the weights it judges), and scores its held-out
  examples: every example's LLM scores come from a LoRA that never saw its part;
- the confidence temperature and the fusion's weights are fitted on those scores and on the
  heads' own out-of-fold scores (:func:`finetune.heads.fit_fusion_cv`), and the "after" figure
  is the fused scores with the weights nested (an example's fold's weights fitted on the other
  folds' scores alone; those scores came from heads and LoRAs that did see its part, and the
  weighing rule and the heads' strengths are chosen on every example: second-order biases the
  held-out group of ``bench real`` measures: on real presses the runs said 0.767 from a frame,
  the objects held out read 0.772);
- the adapter the station loads is one more LoRA on every example, the same schedule, with the
  heads refitted on every example.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from finetune.heads import fit_fusion_cv, folds, write_adapter
from finetune.lora import Example, LoraSettings, TrainResult, fit_temperature, train_lora
from vitatouch.errors import VitaTouchError
from vitatouch.heads import HeadSet

#: LoRAs trained to score the examples out of fold (one more then trains on all): each costs a
#: run on two thirds of the examples, so a run costs about three times one on its K alone.
LLM_FOLDS = 3


@dataclass
class Adapted:
    """What :func:`adapt` made: the final LoRA run, the temperature, the fusion, and the
    out-of-fold figures (every example scored by models that never saw its part)."""

    result: TrainResult
    temperature: float
    heads: HeadSet
    fused: torch.Tensor  # (N, C) log-scores of the fusion, weights nested
    llm_scores: list[torch.Tensor] = field(default_factory=list)  # out-of-fold raw LLM scores
    folds: int = 0
    by: str = "none"  # what the folds were over: part or example
    fold_history: list[list[dict]] = field(default_factory=list)

    def predictions(self, classes: Sequence[str]) -> list[str]:
        return [list(classes)[int(i)] for i in self.fused.argmax(dim=1)]


def adapt(
    engine,
    clean_llm,
    examples: Sequence[Example],
    task: str,
    classes: Sequence[str],
    folder: str | Path,
    settings: LoraSettings | None = None,
    *,
    adapter_id: str,
    on_step: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    extra: dict | None = None,
) -> Adapted:
    """Adapt to ``examples`` (their :attr:`~finetune.lora.Example.group` is the part each was
    captured from), write the adapter to ``folder`` and leave it active on ``engine``.
    ``on_step`` gets the LoRA runs' progress with ``fold`` and ``folds`` added (fold ``folds``
    + 1 is the final run). Raises :class:`VitaTouchError` where there are too few examples a
    class to hold one out."""
    settings = settings or LoraSettings()
    classes = list(classes)
    folder = Path(folder)
    model = engine.model
    y = np.array([classes.index(e.label) for e in examples])
    groups = [e.group if e.group is not None else ("example", i) for i, e in enumerate(examples)]
    outer, by = folds(y, groups, settings.seed, max_folds=LLM_FOLDS)
    if not outer:
        raise VitaTouchError(
            "too few examples a class to hold one out: cross-validation needs at least 2 of each"
        )
    n_runs = len(outer) + 1
    engine.set_adapter(None)
    scores: list[torch.Tensor | None] = [None] * len(examples)
    history: list[list[dict]] = []
    served = model.llm
    model.llm = clean_llm  # every LoRA from the base LLM, whatever adapter was on
    try:
        for f, (tr, te) in enumerate(outer):
            scratch = folder.parent / f"{folder.name}.fold{f}"

            def fold_step(info: dict, f: int = f) -> None:
                if on_step:
                    on_step({**info, "fold": f + 1, "folds": n_runs})

            try:
                run = train_lora(
                    model,
                    [examples[i] for i in tr],
                    [examples[i] for i in te],
                    task,
                    classes,
                    scratch,
                    settings,
                    on_step=fold_step,
                    should_stop=should_stop,
                    early_stop=False,
                )
            finally:  # a fold's LoRA only scores; cancelled or done, nothing of it is kept
                shutil.rmtree(scratch, ignore_errors=True)
            for i, s in zip(te, run.val_scores, strict=True):
                scores[i] = s
            history.append(run.history)
        shutil.rmtree(folder, ignore_errors=True)  # nothing of an earlier fit in a reused folder
        result = train_lora(
            model,
            list(examples),
            [],
            task,
            classes,
            folder,
            settings,
            on_step=(lambda info: on_step({**info, "fold": n_runs, "folds": n_runs})) if on_step else None,
            should_stop=should_stop,
            early_stop=False,
        )
    finally:
        model.llm = served
    llm_scores = [s for s in scores if s is not None]
    assert len(llm_scores) == len(examples)  # every example was held out once
    temperature = fit_temperature(llm_scores, [int(v) for v in y])
    heads, fused = fit_fusion_cv(examples, classes, llm_scores, outer, seed=settings.seed)
    write_adapter(
        engine, folder, examples, task, classes, temperature, heads, adapter_id=adapter_id, **(extra or {})
    )
    return Adapted(result, temperature, heads, fused, llm_scores, len(outer), by, history)
