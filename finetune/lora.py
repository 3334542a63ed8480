"""Stage 3: few-shot LoRA on the LLM, on the autoregressive loss of the text-form label.

The encoders, Q-Formers and projections are frozen, so each example's prefix is computed once.
LoRA (the paper's r=16, alpha=32, dropout 0.1, through peft) sits on the attention projections
of the LLM's top ``top_layers`` decoder layers: the layers below stay frozen and unadapted, so
their output for each example is computed once as well, and each step runs only the adapted top
of the network. On a 2-core CPU that is what makes a few-shot run take a minute instead of ten
(the cost of a step is that of the adapted layers); ``top_layers=0`` adapts every layer, as a
GPU would. The adapter is saved in PEFT's own folder format, with ``vitatouch_task.json`` (the
task, its classes and the confidence temperature fitted on validation) beside it, and the
inference engine loads it as it is.
"""

from __future__ import annotations

import copy
import json
import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vitatouch import prompts
from vitatouch.encoders import to_tensor
from vitatouch.errors import VitaTouchError
from vitatouch.heads import pair_features
from vitatouch.inference import end_of_turn_id, scored_tokens
from vitatouch.model import Encoded, VitaTouch, tokenize_chat

MODALITIES = ("vision", "tactile")


@dataclass(frozen=True)
class LoraSettings:
    """How an adaptation trains (the paper's LoRA configuration by default)."""

    r: int = 16
    alpha: int = 32
    dropout: float = 0.1
    targets: tuple[str, ...] = ("q_proj", "v_proj")
    top_layers: int = 4  # LoRA on the top N decoder layers; 0: all of them
    lr: float = 1e-3
    weight_decay: float = 0.0
    batch_size: int = 16
    # Longer runs were tried (40 epochs, 150 steps, patience 5): on the shipped default they
    # moved `bench adapt` by a few test pairs a cell, within its noise, and took 5 classes x K=5
    # past its 60 s target, so the limits stay those that meet the wall times.
    max_epochs: int = 15
    max_steps: int = 60  # at most this many optimiser steps (large K: fewer, fuller epochs)
    min_epochs: int = 3
    patience: int = 3  # epochs without a better validation loss before stopping
    warmup_steps: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.r < 1 or self.alpha <= 0 or not 0 <= self.dropout < 1:
            raise ValueError("LoRA needs r >= 1, alpha > 0 and dropout in [0, 1)")
        if self.top_layers < 0 or self.batch_size < 1 or self.max_epochs < 1 or self.lr <= 0:
            raise ValueError("top_layers >= 0, batch_size >= 1, max_epochs >= 1 and lr > 0")
        if self.max_steps < 1:
            raise ValueError("max_steps must be at least 1")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["targets"] = list(self.targets)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LoraSettings:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "targets" in known:
            known["targets"] = tuple(known["targets"])
        return cls(**known)


@dataclass
class Example:
    """One labelled pair, encoded: its prefix without the absent modality, its pooled
    shared-space embedding (the prototype baseline's feature), and the frozen features the
    few-shot heads read (:data:`vitatouch.heads.FEATURES`, those of its present modalities)."""

    key: object  # the sample id (or any id)
    label: str
    prefix: torch.Tensor  # (P, d_llm)
    embedding: torch.Tensor  # (d,)
    modalities: tuple[str, ...]
    features: dict = field(default_factory=dict)
    # The part it was captured from (None: a part of its own). The fusion's out-of-fold fits
    # keep a part's examples on one side, so a head that knows a part by sight is not flattered.
    group: object = None
    # The physical part, where ``group`` is finer (a class on too few parts is folded over its
    # examples): what counts as a part when the figures' noise is judged. None: ``group``.
    part: object = None


def _finite(x: float) -> float | None:
    """``x``, or None where it is not a finite number (no validation examples)."""
    return x if math.isfinite(x) else None


def task_for(label_set: str) -> str:
    """The chat task a label set answers: a property by its name, any defect taxonomy as
    ``defect`` (``defect``, ``defect_site``, ``defect_v2``...), else the label set itself."""
    name = label_set.strip().lower()
    if name in prompts.TASKS:
        return name
    if name.startswith("defect"):
        return "defect"
    return label_set


def instructions_for(task: str, classes: Sequence[str], *, held_out: bool) -> tuple[str, ...]:
    """The prompts chat uses for the task; a label set chat has no prompts for gets generic ones
    that name its classes."""
    if task in prompts.TASKS:
        return prompts.instructions(task, held_out=held_out)
    listed = ", ".join(classes)
    if held_out:
        return (f"Which {task} class fits this part ({listed})?",)
    return (
        f"Classify this part's {task}: {listed}.",
        f"What is the {task} of this part? Answer one of: {listed}.",
        f"{task}: which of {listed} is it?",
    )


def _background(item: tuple) -> np.ndarray | None:
    """An item's tactile background: its fifth element, else its clip's frame at rest (a press
    that starts before contact), else None (the model estimates one)."""
    if len(item) > 4 and item[4] is not None:
        return item[4]
    clip = _clip(item)
    if clip is None:
        return None
    from vitatouch.tactile.clip import rest_frame

    return rest_frame(clip)


def _clip(item: tuple):
    """An item's press clip (:class:`vitatouch.tactile.clip.Clip`), its sixth element if any."""
    return item[5] if len(item) > 5 else None


@torch.no_grad()
def encode_examples(
    model: VitaTouch,
    items: Sequence[tuple],
    *,
    modalities: Sequence[str] = MODALITIES,
    batch_size: int = 16,
    progress: Callable[[int, int], None] | None = None,
) -> list[Example]:
    """Encode (key, label, rgb, tactile[, tactile background[, press clip]]) items through the
    frozen encoders, Q-Formers and LLM projections; touch goes through the model's own
    :meth:`~vitatouch.model.VitaTouch.encode_touches` (a missing background is estimated; a
    model that reads clips reads the item's clip where it has one).
    ``modalities`` keeps only some (the unimodal variants); an item left with
    neither image is refused."""
    model.eval()
    cfg = model.cfg
    out: list[Example | None] = [None] * len(items)
    groups: dict[tuple[bool, bool], list[int]] = {}
    for i, (key, _, rgb, tac, *_) in enumerate(items):
        has = (rgb is not None and "vision" in modalities, tac is not None and "tactile" in modalities)
        if not any(has):
            raise VitaTouchError(f"example {key} has no image of the modalities {', '.join(modalities)}")
        groups.setdefault(has, []).append(i)
    done = 0
    for (has_v, has_t), idx in groups.items():
        for start in range(0, len(idx), batch_size):
            chunk = idx[start : start + batch_size]
            tok_v = (
                model.vision_tokens(to_tensor([items[i][2] for i in chunk], cfg.vision.image_size))
                if has_v
                else None
            )
            q_t, tok_t = (
                model.encode_touches([(items[i][3], _background(items[i]), _clip(items[i])) for i in chunk])
                if has_t
                else (None, None)
            )
            q_v = model.encode_vision(tokens=tok_v) if has_v else None
            prefix, mask = model.prefix(Encoded(q_v, q_t))
            keep = mask[0].bool()
            own = {
                n: model.shared_embedding(q, n)
                for q, n in ((q_v, "vision"), (q_t, "tactile"))
                if q is not None
            }
            z = F.normalize(sum(own.values()), dim=-1)
            raw_t = to_tensor([items[i][3] for i in chunk], cfg.vision.image_size) if has_t else None
            touches = [(items[i][3], _background(items[i])) for i in chunk] if has_t else None
            clips = [_clip(items[i]) for i in chunk] if has_t else None
            feats = pair_features(model, tok_v, tok_t, raw_t, z, own_shared=own, touches=touches, clips=clips)
            mods = tuple(n for n, h in (("vision", has_v), ("tactile", has_t)) if h)
            for j, i in enumerate(chunk):
                key, label = items[i][0], items[i][1]
                out[i] = Example(key, label, prefix[j, keep].clone(), z[j].clone(), mods, feats[j])
            done += len(chunk)
            if progress:
                progress(done, len(items))
    return [e for e in out if e is not None]


# -- the split LLM: frozen bottom computed once, adapted top trained ---------------------------


def _decoder(llm):
    """The Llama-style decoder inside a causal LM (or a PEFT wrapper of one)."""
    inner = llm
    while not hasattr(inner, "layers"):
        for name in ("base_model", "model"):
            nxt = getattr(inner, name, None)
            if nxt is not None and nxt is not inner:
                inner = nxt
                break
        else:
            raise VitaTouchError("adaptation needs a decoder with .layers (Llama-style)")
    return inner


def _lm_head(llm):
    head = llm.get_output_embeddings()
    if head is None:
        raise VitaTouchError("the LLM has no output embeddings")
    return head


@dataclass
class _Sequence:
    embeds: torch.Tensor  # (T, d) input embeddings (only for the bottom pass)
    targets: torch.Tensor  # (T,) next-token ids, -100 where nothing is predicted
    hidden: torch.Tensor | None = None  # (T, d) after the frozen bottom layers
    question: str = ""
    # Validation only (see _prepare_scoring): the positions up to the one that predicts the
    # answer's first token, and after the frozen bottom each candidate's tokens but its last
    # (k, L, d; None when only first tokens are scored).
    context: int = 0
    tails: torch.Tensor | None = None


def _run_layers(decoder, layers, hidden: torch.Tensor, cache=None) -> torch.Tensor:
    """Run decoder layers over right-padded sequences: with a causal mask a real token never
    sees the padding after it, so no padding mask is needed and positions are 0..T-1 for all.

    ``cache``: the layers' key/value cache of a start every sequence shares (its positions
    come first); it is extended in place.
    """
    from transformers.masking_utils import create_causal_mask

    # The cache is sized by the first of these layers' own slot (the top layers' slots are
    # filled when the bottom's are not).
    first = getattr(layers[0].self_attn, "layer_idx", 0) if len(layers) else 0
    past = cache.get_seq_length(first) if cache is not None else 0
    positions = torch.arange(past, past + hidden.shape[1])[None]
    mask = create_causal_mask(
        config=decoder.config,
        inputs_embeds=hidden,
        attention_mask=None,
        cache=cache,
        position_ids=positions,
        layer_idx=first if cache is not None else None,
    )
    pos = decoder.rotary_emb(hidden, position_ids=positions)
    for layer in layers:
        hidden = layer(
            hidden, attention_mask=mask, position_embeddings=pos, position_ids=positions, cache=cache
        )
    return hidden


def _run_shared_start(decoder, layers, start: torch.Tensor, rest: torch.Tensor):
    """``layers`` over sequences that all begin with ``start`` (S, d), followed by their own
    right-padded ``rest`` (B, T, d): the start runs once and its key/value cache serves the
    batch (gradients flow through it). Returns (the start's output (S, d), the rest's (B, T, d))."""
    from transformers import DynamicCache

    shared = DynamicCache(config=decoder.config)
    head_out = _run_layers(decoder, layers, start[None], shared)[0]
    shared.batch_repeat_interleave(rest.shape[0])
    return head_out, _run_layers(decoder, layers, rest, shared)


def _run_bottom(decoder, layers, seqs: Sequence[_Sequence], head_len: int) -> list[torch.Tensor]:
    """The frozen bottom's output for each sequence (T_i, d), given that all of them start with
    the same ``head_len`` positions (the system text and the template's start: a third of a
    sequence). The shared start is run once and its key/value cache reused by every sequence,
    which gives the same result as running each sequence whole (a causal model's start never
    sees what follows it) at two thirds of the cost."""
    if head_len == 0:
        hidden = _run_layers(decoder, layers, _pad([s.embeds for s in seqs]))
        return [h[: s.embeds.shape[0]] for s, h in zip(seqs, hidden, strict=True)]
    head_out, rest = _run_shared_start(
        decoder, layers, seqs[0].embeds[:head_len], _pad([s.embeds[head_len:] for s in seqs])
    )
    return [torch.cat([head_out, r[: s.embeds.shape[0] - head_len]]) for s, r in zip(seqs, rest, strict=True)]


def _prepare_scoring(
    decoder,
    layers,
    seqs: Sequence[_Sequence],
    head_len: int,
    scored: list[list[int]],
    emb,
    done: Callable[[int], None] = lambda n: None,
) -> None:
    """Validation sequences through the frozen bottom one at a time, each followed by every
    candidate answer's ``scored`` tokens over a copy of its key/value cache, so that the adapted
    top can score the candidates at the end as :meth:`vitatouch.inference.Engine.score` does,
    without a second pass through the whole LLM (on a CPU that pass was a sixth of a 5-class K=5
    run). Sets each sequence's ``hidden`` (as :func:`_run_bottom` would), ``context`` and
    ``tails``, and drops its ``embeds``; ``done(n)`` after each."""
    from transformers import DynamicCache

    feeds = [c[:-1] for c in scored]  # c[j] is scored given c[:j]
    longest = max(len(f) for f in feeds)
    tail_embeds = [emb(torch.tensor(f)) for f in feeds] if longest else []
    shared = None
    if head_len and layers:
        shared = DynamicCache(config=decoder.config)
        head_out = _run_layers(decoder, layers, seqs[0].embeds[:head_len][None], shared)[0]
    for n, s in enumerate(seqs, 1):
        s.context = int((s.targets != -100).nonzero()[0]) + 1
        if not layers:  # nothing frozen: the top runs from the embeddings
            s.hidden, s.embeds = s.embeds, None
            s.tails = _pad(tail_embeds) if longest else None
            done(n)
            continue
        cache = copy.deepcopy(shared) if shared is not None else DynamicCache(config=decoder.config)
        start = head_len if shared is not None else 0
        ctx = _run_layers(decoder, layers, s.embeds[start : s.context][None], cache)[0]
        rows = [s.embeds[s.context :], *tail_embeds]
        cache.batch_repeat_interleave(len(rows))
        out = _run_layers(decoder, layers, _pad(rows), cache)
        answer = out[0, : s.embeds.shape[0] - s.context]
        s.hidden = torch.cat([head_out, ctx, answer] if shared is not None else [ctx, answer])
        s.tails = out[1:].clone() if longest else None
        s.embeds = None  # not needed any more
        done(n)


def _score_candidates(
    decoder, layers, norm, head, seqs: Sequence[_Sequence], head_len: int, scored: list[list[int]]
) -> list[torch.Tensor]:
    """Each prepared validation sequence's log-probabilities of the candidates' ``scored``
    tokens through ``layers`` (the adapted top): the engine's raw class scores, from the
    bottom's output kept since the start."""
    from transformers import DynamicCache

    shared = None
    if head_len:
        shared = DynamicCache(config=decoder.config)
        _run_layers(decoder, layers, seqs[0].hidden[:head_len][None], shared)
    out = []
    for s in seqs:
        cache = copy.deepcopy(shared) if shared is not None else DynamicCache(config=decoder.config)
        h = _run_layers(
            decoder, layers, s.hidden[head_len if shared is not None else 0 : s.context][None], cache
        )
        first = torch.log_softmax(head(norm(h[0, -1])).float(), dim=-1)
        scores = torch.tensor([float(first[c[0]]) for c in scored])
        if s.tails is not None:
            cache.batch_repeat_interleave(s.tails.shape[0])
            logp = torch.log_softmax(head(norm(_run_layers(decoder, layers, s.tails, cache))).float(), dim=-1)
            for i, c in enumerate(scored):
                for j, t in enumerate(c[1:]):
                    scores[i] += logp[i, j, t]
        out.append(scores)
    return out


def _shared_head(seqs: Sequence[_Sequence], head_len: int) -> int:
    """``head_len`` if every sequence starts with the same embeddings there, else 0."""
    first = seqs[0].embeds[:head_len]
    same = all(s.embeds.shape[0] > head_len and torch.equal(s.embeds[:head_len], first) for s in seqs)
    return head_len if same else 0


def _pad(rows: Sequence[torch.Tensor], value: float = 0.0) -> torch.Tensor:
    width = max(r.shape[0] for r in rows)
    out = rows[0].new_full((len(rows), width, *rows[0].shape[1:]), value)
    for i, r in enumerate(rows):
        out[i, : r.shape[0]] = r
    return out


def build_sequences(
    model: VitaTouch,
    examples: Sequence[Example],
    task: str,
    classes: Sequence[str],
    *,
    held_out: bool,
    seed: int,
) -> list[_Sequence]:
    """Each example as the chat the operator would have: system text, prefix, a question of the
    task (paraphrases in turn), and the label as the assistant's answer."""
    tok = model.tokenizer
    emb = model.llm.get_input_embeddings()
    questions = instructions_for(task, classes, held_out=held_out)
    order = list(range(len(questions)))
    random.Random(seed).shuffle(order)
    seqs = []
    with torch.no_grad():
        for i, ex in enumerate(examples):
            q = questions[order[i % len(order)]]
            chat = tokenize_chat(tok, model.cfg.llm.system_prompt, [(q, ex.label)])
            ids, is_target = [], []
            for seg, target in chat.segments:
                ids.extend(seg)
                is_target.extend([target] * len(seg))
            head = emb(torch.tensor(chat.head))
            body = emb(torch.tensor(ids))
            embeds = torch.cat([head, ex.prefix.to(head.dtype), body])
            start = len(chat.head) + ex.prefix.shape[0]
            targets = torch.full((embeds.shape[0],), -100, dtype=torch.long)
            for j, (tid, t) in enumerate(zip(ids, is_target, strict=True)):
                if t:
                    targets[start + j - 1] = tid  # position p predicts token p + 1
            seqs.append(_Sequence(embeds, targets, question=q))
    return seqs


def chat_head_length(model: VitaTouch) -> int:
    """Tokens before the prefix in every chat (system text, the start of the user turn)."""
    return len(tokenize_chat(model.tokenizer, model.cfg.llm.system_prompt, [("?", None)]).head)


@dataclass
class TrainResult:
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    best_val_loss: float = math.inf
    stopped: str = "converged"  # converged | max_epochs | max_steps
    wall_s: float = 0.0
    steps: int = 0
    # The LoRA weights of the best epoch, as saved (PEFT's state-dict names; the no-op start's
    # when no epoch beat it): what the folder must hold.
    state: dict = field(default_factory=dict, repr=False)
    # The best epoch's raw class scores of each validation example (in ``classes`` order), as
    # the engine scores them (Engine.score) with the adapter on, and the question each was asked.
    val_scores: list[torch.Tensor] = field(default_factory=list, repr=False)
    val_questions: list[str] = field(default_factory=list, repr=False)


class Cancelled(Exception):
    """The run was cancelled (raised out of the training loop)."""


def train_lora(
    model: VitaTouch,
    train: Sequence[Example],
    val: Sequence[Example],
    task: str,
    classes: Sequence[str],
    out_dir: str | Path,
    settings: LoraSettings = LoraSettings(),
    *,
    on_step: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    early_stop: bool = True,
) -> TrainResult:
    """Train a LoRA adapter on ``train`` (early stopping on ``val``'s loss) and write it to
    ``out_dir`` in PEFT's format. ``model.llm`` itself is not changed (a copy is adapted).
    With ``early_stop`` False the whole schedule runs and its last epoch is kept whatever
    ``val`` says (``val`` is then only scored: a cross-validation fold's held-out part, which
    must not choose the weights it judges).

    ``on_step`` gets {"phase", "step", "total", "epoch", "loss", "val_loss", "eta_s"};
    ``should_stop`` is polled between steps, and a True ends the run with :class:`Cancelled`.
    """
    from peft import LoraConfig, get_peft_model, get_peft_model_state_dict, set_peft_model_state_dict

    if not train:
        raise VitaTouchError("no training examples")
    t0 = time.perf_counter()
    torch.manual_seed(settings.seed)
    rng = random.Random(settings.seed)
    decoder = _decoder(model.llm)
    n_layers = len(decoder.layers)
    top = n_layers if settings.top_layers in (0, None) else min(settings.top_layers, n_layers)
    split = n_layers - top

    def report(**kw) -> None:
        if on_step:
            on_step(kw)
        if should_stop and should_stop():
            raise Cancelled()

    # The frozen bottom, once per example (train and validation alike).
    train_seqs = build_sequences(model, train, task, classes, held_out=False, seed=settings.seed)
    val_seqs = build_sequences(model, val, task, classes, held_out=True, seed=settings.seed)
    all_seqs = train_seqs + val_seqs
    head_len = _shared_head(all_seqs, chat_head_length(model)) if split else 0
    scored = scored_tokens(model.tokenizer, classes, end_of_turn_id(model.tokenizer))
    with torch.no_grad():
        for start in range(0, len(train_seqs), settings.batch_size):
            chunk = train_seqs[start : start + settings.batch_size]
            hidden = _run_bottom(decoder, decoder.layers[:split], chunk, head_len) if split else None
            for i, s in enumerate(chunk):
                s.hidden = hidden[i].clone() if hidden is not None else s.embeds
                s.embeds = None  # not needed any more
            report(phase="preparing", step=start + len(chunk), total=len(all_seqs))
        # Validation, with what scoring its candidates at the end needs.
        if val_seqs:
            _prepare_scoring(
                decoder,
                decoder.layers[:split],
                val_seqs,
                head_len,
                scored,
                model.llm.get_input_embeddings(),
                lambda n: report(phase="preparing", step=len(train_seqs) + n, total=len(all_seqs)),
            )

    # LoRA goes into the LLM in place and comes out again at the end (peft's unload puts the
    # original modules back, nothing merged), so adapting holds no second copy of the LLM (14 GB
    # for Vicuna-7B in bfloat16). An LLM that already carries adapter layers (an engine's) is
    # copied instead.
    from peft.tuners.tuners_utils import BaseTunerLayer

    in_place = not any(isinstance(m, BaseTunerLayer) for m in model.llm.modules())
    llm = model.llm if in_place else copy.deepcopy(model.llm)
    config = LoraConfig(
        r=settings.r,
        lora_alpha=settings.alpha,
        lora_dropout=settings.dropout,
        target_modules=list(settings.targets),
        layers_to_transform=list(range(split, n_layers)),
        bias="none",
    )
    peft_model = get_peft_model(llm, config)
    try:
        top_decoder = _decoder(peft_model)
        top_layers = top_decoder.layers[split:]
        norm, head = top_decoder.norm, _lm_head(peft_model)
        params = [p for p in peft_model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)
        steps_per_epoch = math.ceil(len(train_seqs) / settings.batch_size)
        total = min(steps_per_epoch * settings.max_epochs, settings.max_steps)

        def lr_at(step: int) -> float:
            if step < settings.warmup_steps:
                return settings.lr * (step + 1) / settings.warmup_steps
            frac = (step - settings.warmup_steps) / max(1, total - settings.warmup_steps)
            return settings.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))

        def loss_of(batch: Sequence[_Sequence]) -> torch.Tensor:
            # The chat's head is the same in every sequence and predicts nothing: the top layers
            # run it once a batch (a third of a sequence), as the bottom pass did.
            if head_len:
                _, hidden = _run_shared_start(
                    top_decoder,
                    top_layers,
                    batch[0].hidden[:head_len],
                    _pad([s.hidden[head_len:] for s in batch]),
                )
                targets = _pad([s.targets[head_len:] for s in batch], -100)
            else:
                hidden = _run_layers(top_decoder, top_layers, _pad([s.hidden for s in batch]))
                targets = _pad([s.targets for s in batch], -100)
            where = targets != -100
            logits = head(norm(hidden[where]))  # only where a label token is predicted
            return F.cross_entropy(logits.float(), targets[where])

        def val_loss() -> float:
            if not val_seqs:
                return math.nan
            peft_model.eval()
            with torch.no_grad():
                losses = [
                    float(loss_of(val_seqs[i : i + settings.batch_size]))
                    * len(val_seqs[i : i + settings.batch_size])
                    for i in range(0, len(val_seqs), settings.batch_size)
                ]
            return sum(losses) / len(val_seqs)

        result = TrainResult()
        # Start from the no-op adapter (LoRA's B is zero): if no epoch beats it, that is what is
        # saved, never weights that validate worse than no adapter.
        best_state = {k: v.detach().clone() for k, v in get_peft_model_state_dict(peft_model).items()}
        initial = val_loss()
        # A run with nothing held out has no validation loss: None, not NaN (PostgreSQL's JSON
        # refuses NaN, and the history goes into the run's row).
        result.history.append({"epoch": 0, "loss": None, "val_loss": _finite(initial)})
        result.best_val_loss = initial if not math.isnan(initial) else math.inf
        step = 0
        bad_epochs = 0
        t_train = time.perf_counter()
        for epoch in range(1, settings.max_epochs + 1):
            peft_model.train()
            order = list(range(len(train_seqs)))
            rng.shuffle(order)
            losses = []
            for b in range(0, len(order), settings.batch_size):
                if step >= total:
                    break
                batch = [train_seqs[i] for i in order[b : b + settings.batch_size]]
                for g in opt.param_groups:
                    g["lr"] = lr_at(step)
                loss = loss_of(batch)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, 1.0)
                opt.step()
                step += 1
                losses.append(float(loss.detach()))
                per_step = (time.perf_counter() - t_train) / step
                report(
                    phase="training",
                    step=step,
                    total=total,
                    epoch=epoch,
                    loss=round(losses[-1], 4),
                    eta_s=round(per_step * (total - step), 1),
                )
            vl = val_loss()
            result.history.append(
                {"epoch": epoch, "loss": sum(losses) / len(losses), "val_loss": _finite(vl)}
            )
            report(
                phase="validating",
                step=step,
                total=total,
                epoch=epoch,
                loss=round(losses[-1], 4),
                val_loss=_finite(vl),
            )
            better = not early_stop or math.isnan(vl) or vl < result.best_val_loss - 1e-4
            if better:
                result.best_val_loss = vl if not math.isnan(vl) else result.best_val_loss
                result.best_epoch = epoch
                best_state = {k: v.detach().clone() for k, v in get_peft_model_state_dict(peft_model).items()}
                bad_epochs = 0
            else:
                bad_epochs += 1
            if early_stop and epoch >= settings.min_epochs and bad_epochs >= settings.patience:
                result.stopped = "converged"
                break
            if step >= total:
                result.stopped = "max_steps"
                break
        else:
            result.stopped = "max_epochs"
        result.steps = step
        if best_state is not None:
            set_peft_model_state_dict(peft_model, best_state)
        result.state = {k: v.detach().clone() for k, v in get_peft_model_state_dict(peft_model).items()}
        peft_model.eval()
        if val_seqs:  # the adapted LLM's scores of the validation examples, as chat would have them
            with torch.no_grad():
                result.val_scores = _score_candidates(
                    top_decoder, top_layers, norm, head, val_seqs, head_len, scored
                )
            result.val_questions = [s.question for s in val_seqs]
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        peft_model.save_pretrained(str(out_dir), safe_serialization=True)
        _portable(out_dir, f"vitatouch:{model.cfg.llm.kind}")
        result.wall_s = time.perf_counter() - t0
        return result
    finally:
        if in_place:
            peft_model.unload().eval()  # the caller's LLM as it was given


def _portable(out_dir: Path, base_name: str) -> None:
    """PEFT records the base model's local folder (a path of this machine) in the adapter's
    config and writes a hub model card; neither belongs in an adapter that moves between
    stations. The engine loads an adapter onto its own base model, never by that path."""
    cfg_file = out_dir / "adapter_config.json"
    cfg = json.loads(cfg_file.read_text())
    cfg["base_model_name_or_path"] = base_name
    cfg_file.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    (out_dir / "README.md").unlink(missing_ok=True)


def write_task_info(
    out_dir: str | Path, *, task: str, classes: Sequence[str], temperature: float, **extra
) -> None:
    """``vitatouch_task.json``: what the adapter answers, read by the inference engine."""
    info = {"task": task, "classes": list(classes), "temperature": float(temperature), **extra}
    (Path(out_dir) / "vitatouch_task.json").write_text(json.dumps(info, indent=2) + "\n")


def fit_temperature(raw_scores: Sequence[torch.Tensor], truth: Sequence[int]) -> float:
    """The temperature that makes softmax(score / T) best calibrated on validation (NLL, on a
    log grid: one parameter, a few dozen examples)."""
    if not raw_scores:
        return 1.0
    s = torch.stack([torch.as_tensor(r, dtype=torch.float32) for r in raw_scores])
    y = torch.tensor(list(truth))
    best_t, best = 1.0, math.inf
    for t in np.exp(np.linspace(np.log(0.05), np.log(20.0), 80)):
        nll = float(F.cross_entropy(s / float(t), y))
        if nll < best:
            best_t, best = float(t), nll
    return best_t
