"""Stages 1 and 2: one loop, the stages as data.

``Stage`` names what is trainable and which losses apply; :func:`fit` runs any stage: AdamW, a
linear warm-up from 1e-6 then cosine decay, validation every few steps with the best state kept
(stage 1: zero-shot task score in the shared space; stage 2: the mean task score of the model's
answers), a progress bar, a resumable checkpoint, and the curves as a plot.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import sys
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from vitatouch.data import (
    PROPERTY_TASKS,
    Pair,
    encode_frozen,
    load_clip_uint8,
    load_pairs,
    load_uint8,
    task_labels,
)
from vitatouch.encoders import normalise
from vitatouch.errors import VitaTouchError
from vitatouch.losses import infonce, matching_loss, prefix_grounding, same_matrix, sample_hard_negatives
from vitatouch.model import Encoded, VitaTouch, build_inputs, packed_positions, tokenize_chat
from vitatouch.prompts import TRAIN_INSTRUCTIONS


@dataclass(frozen=True)
class Stage:
    """What one training stage trains and optimises."""

    name: str
    trainable: tuple[str, ...]
    losses: dict[str, float]  # loss name -> weight
    uses_llm: bool
    lr_scale: dict[str, float] = field(default_factory=dict)  # module name -> multiple of the LR

    def apply(self, model: VitaTouch) -> list[torch.nn.Parameter]:
        """Freeze everything but this stage's modules; return the parameters to optimise."""
        return [p for group in self.param_groups(model) for p in group["params"]]

    def param_groups(self, model: VitaTouch) -> list[dict]:
        """Freeze everything but this stage's modules; their parameters as optimiser groups
        (``lr_scale`` per module; no weight decay on biases, norms and scalars)."""
        for p in model.parameters():
            p.requires_grad_(False)
        groups: dict[tuple[float, bool], list[torch.nn.Parameter]] = {}
        for name in self.trainable:
            part = getattr(model, name, None)
            if part is None:  # a part this model does not have (one tactile frame: no frame positions)
                continue
            for p in [part] if isinstance(part, torch.nn.Parameter) else part.parameters():
                p.requires_grad_(True)
                groups.setdefault((self.lr_scale.get(name, 1.0), p.ndim >= 2), []).append(p)
        return [{"params": ps, "lr_scale": scale, "decay": decay} for (scale, decay), ps in groups.items()]


STAGE1 = Stage(
    "stage1",
    trainable=(
        "qformer_vision",
        "qformer_tactile",
        "proj_vision",
        "proj_tactile",
        "proj_text",
        "logit_scale",
        "match_head",
        "llm_proj_vision",
        "llm_proj_tactile",
        "tactile_frame_embedding",
    ),
    losses={"itc": 1.0, "ptm": 1.0, "ground": 1.0},
    uses_llm=False,
    lr_scale={"llm_proj_vision": 10.0, "llm_proj_tactile": 10.0},
)
STAGE2 = Stage(
    "stage2",
    trainable=(
        "qformer_vision",
        "qformer_tactile",
        "proj_vision",
        "proj_tactile",
        "llm_proj_vision",
        "llm_proj_tactile",
        "tactile_encoder",
        "tactile_frame_embedding",
    ),
    # "align" keeps stage 1's perception-text space while the Q-Formers and the tactile encoder
    # learn to feed the LLM: the engine fuses that space's scores with the LLM's for its labels,
    # and without this term stage 2 drifts away from it (the text side, proj_text and the
    # temperature, stays as stage 1 left it: the anchor) (hardness 0.90 zero-shot after stage 1,
    # 0.65 after an unregularised stage 2, on VitaSim validation pairs).
    losses={"vqa": 1.0, "vt": 0.1, "ground": 0.5, "align": 0.5},
    uses_llm=True,
    # The LLM projections start from random: ten times the peak LR (as LLaVA trains its fresh
    # projector at 1e-3), so the prefix becomes readable within a CPU budget of a few hundred
    # steps; the pretrained Q-Formers and tactile encoder keep the paper's 1e-4.
    lr_scale={"llm_proj_vision": 10.0, "llm_proj_tactile": 10.0},
)


def warm_start(stage: Stage) -> Stage:
    """``stage`` for a model grown from a trained checkpoint (:meth:`VitaTouch.read_clips`):
    only the frame positions are new, and they learn at ten times the peak, as the recipe's
    fresh projectors do; every trained part, the projectors too, at the peak."""
    return replace(stage, lr_scale={"tactile_frame_embedding": 10.0})


STAGES = {"1": (STAGE1,), "2": (STAGE2,), "all": (STAGE1, STAGE2)}


@dataclass
class TrainConfig:
    """Optimisation settings (the paper's: AdamW, peak 1e-4, warm-up from 1e-6, decay 0.01)."""

    seed: int = 0
    stage1_steps: int = 500  # the shipped default's recipe (checkpoints/default/meta.json)
    stage1_batch: int = 24
    stage2_steps: int = 300
    stage2_batch: int = 4  # pairs per step through the LLM (the VQA loss)
    # Pairs per stage-2 step for the shared-space terms (alignment, vision-touch InfoNCE,
    # grounding), and so for the tactile encoder that stage 2 trains; the first stage2_batch of
    # them also answer through the LLM. The LLM's forward and backward cost about 0.7 s a pair on
    # this CPU, the tactile encoder's about 0.1 s: sixteen touches a step give the encoder four
    # times the training for about a third more time (4.1 s a step against about 3 s).
    stage2_align_batch: int = 16
    peak_lr: float = 1e-4
    warmup_lr: float = 1e-6
    warmup_fraction: float = 0.08
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    modality_dropout: float = 0.15  # per modality, never both at once
    background_dropout: float = 0.2  # stage-2 touches shown with an estimated background instead
    eval_every: int = 0  # 0: about six validations per stage
    val_pairs: int = 24  # stage-2 validation subset (generation is slow on a CPU)
    # Validation pairs the final calibration (temperatures, fusion weights) is fitted on; 0: the
    # whole split. The split is ordered by object, so a prefix of it is a handful of objects
    # (the first 48 pairs are 7 of VitaSim's 28): the whole split (196 pairs) took 6.5 minutes here.
    calibration_pairs: int = 0
    threads: int = 0  # 0: leave torch's default
    # Autocast the LLM's forward and backward in stage 2 to bfloat16; None: where the CPU has
    # native bfloat16 (AMX or AVX-512 BF16: 1.7x faster), not elsewhere (an AVX2 CPU emulates
    # it, about fifty times slower than float32).
    bf16: bool | None = None
    # A preset that reads press clips is trained in two steps (the shipped default's recipe): the
    # one-frame model first (stages 1 and 2 with the settings above), then grown to read clips
    # and stage 2 again on top of it for ``press_steps`` at a peak of ``press_lr`` (a warm start:
    # at 1e-4 it undid what one frame had learnt). 0: train the clip model from scratch.
    press_steps: int = 400
    press_lr: float = 2e-5

    def __post_init__(self) -> None:
        for name in ("stage1_steps", "stage2_steps", "stage1_batch", "stage2_batch", "stage2_align_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be at least 1, got {getattr(self, name)}")
        if not 0 <= self.modality_dropout < 0.5:
            raise ValueError(f"TrainConfig.modality_dropout must be in [0, 0.5), got {self.modality_dropout}")
        if not (math.isfinite(self.peak_lr) and self.peak_lr > 0):
            raise ValueError(f"TrainConfig.peak_lr must be a positive number, got {self.peak_lr}")
        if self.calibration_pairs < 0:
            raise ValueError(f"TrainConfig.calibration_pairs must be 0 or more, got {self.calibration_pairs}")
        if self.press_steps < 0:
            raise ValueError(f"TrainConfig.press_steps must be 0 or more, got {self.press_steps}")
        if not (math.isfinite(self.press_lr) and self.press_lr > 0):
            raise ValueError(f"TrainConfig.press_lr must be a positive number, got {self.press_lr}")
        if not 0 <= self.background_dropout <= 1:
            raise ValueError(
                f"TrainConfig.background_dropout must be in [0, 1], got {self.background_dropout}"
            )


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX or AVX-512 BF16)."""
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    """Linear warm-up from ``warmup_lr`` to ``peak_lr``, then cosine decay to ``warmup_lr``."""
    warm = max(1, int(total * cfg.warmup_fraction))
    if step < warm:
        return cfg.warmup_lr + (cfg.peak_lr - cfg.warmup_lr) * step / warm
    progress = (step - warm) / max(1, total - warm)
    return cfg.warmup_lr + 0.5 * (cfg.peak_lr - cfg.warmup_lr) * (1 + math.cos(math.pi * min(1.0, progress)))


class TrainData:
    """Everything a stage reads, prepared once: frozen encoder tokens, tactile images, texts."""

    def __init__(
        self,
        model: VitaTouch,
        train: list[Pair],
        val: list[Pair],
        *,
        progress: bool = True,
        frozen_tactile: bool = True,
    ):
        self.train, self.val = train, val
        self.tasks = {t: c for t, c in task_labels(train).items() if t in PROPERTY_TASKS}
        cfg = model.cfg
        every = train + val
        bar = _bar((2 if frozen_tactile else 1) * len(every), "encoding images", progress)
        rgb, self.has_vision = load_uint8(every, "rgb", cfg.vision.image_size)
        self.vision_tokens = encode_frozen(model.vision_tokens, rgb, self.has_vision, progress=bar.update)
        del rgb
        # Touch: frozen tokens for stage 1, images for stage 2 (where the encoder is trained);
        # each frame against its sensor's background, and (for background dropout) against one
        # estimated from the frame, as a pair uploaded without its background is read.
        # A model that reads press clips gets (N, F, S, S, 3) frames, their positions in the
        # press and which slots hold a frame (a pair without a clip: its one frame, last).
        size = cfg.tactile.image_size
        self.tactile_positions = self.tactile_frame_mask = None
        self.tactile_images_estimated = None
        if cfg.tactile.frames > 1:
            f = cfg.tactile.frames
            self.tactile_images, self.tactile_positions, self.tactile_frame_mask, self.has_tactile = (
                load_clip_uint8(every, size, f, prepare=model.tactile_input, select=model.tactile_clip_input)
            )
            if cfg.tactile.input == "difference":
                self.tactile_images_estimated = load_clip_uint8(
                    every,
                    size,
                    f,
                    prepare=model.tactile_input,
                    select=model.tactile_clip_input,
                    own_background=False,
                )[0]
        else:
            self.tactile_images, self.has_tactile = load_uint8(
                every, "tactile", size, prepare=model.tactile_input
            )
            if cfg.tactile.input == "difference":
                self.tactile_images_estimated, _ = load_uint8(
                    every, "tactile", size, prepare=model.tactile_input, own_background=False
                )
        self.tactile_tokens = None
        if frozen_tactile and self.tactile_frame_mask is not None:
            n, f = self.tactile_frame_mask.shape
            flat = encode_frozen(
                model.tactile_tokens,
                self.tactile_images.flatten(0, 1),
                self.tactile_frame_mask.flatten(),
                progress=lambda k: bar.update(k / f),
            )
            self.tactile_tokens = flat.view(n, f, *flat.shape[1:])
        elif frozen_tactile:
            self.tactile_tokens = encode_frozen(
                model.tactile_tokens, self.tactile_images, self.has_tactile, progress=bar.update
            )
        bar.close()
        self.index = {p.pair_id: i for i, p in enumerate(every)}
        texts = sorted({q.answer for p in every for q in p.questions.values()})
        self.text_id = {t: i for i, t in enumerate(texts)}
        enc = model.text_tokenizer(texts, padding=True, truncation=True, max_length=32, return_tensors="pt")
        self.text_mask = enc.attention_mask
        self.text_states = model.text_states(enc.input_ids, enc.attention_mask)
        # Each task's candidate texts (the training split's answers), for the alignment loss.
        self.candidates = {
            t: sorted({p.questions[t].answer for p in train if t in p.questions}) for t in PROPERTY_TASKS
        }
        # Each pair's perceptual caption in LLM tokens, for the prefix-grounding loss.
        n_q = min(cfg.qformer_vision.num_queries, cfg.qformer_tactile.num_queries)
        caps = [model.tokenizer(caption(p), add_special_tokens=False).input_ids[:n_q] for p in every]
        vocab = sorted({t for c in caps for t in c})
        sub_id = {t: i for i, t in enumerate(vocab)}
        width = max(1, max(len(c) for c in caps))
        self.caption_ids = torch.zeros(len(every), width, dtype=torch.long)
        self.caption_mask = torch.zeros(len(every), width, dtype=torch.long)
        for i, c in enumerate(caps):
            self.caption_ids[i, : len(c)] = torch.tensor([sub_id[t] for t in c], dtype=torch.long)
            self.caption_mask[i, : len(c)] = 1
        self.caption_vocab = torch.tensor(vocab or [0], dtype=torch.long)


def caption(pair: Pair) -> str:
    """The pair's property answers as one line: "Hard, Smooth, metallic, polished, ..."."""
    return ", ".join(pair.questions[t].answer for t in PROPERTY_TASKS if t in pair.questions)


def grounding_loss(
    model: VitaTouch, data: TrainData, idx: torch.Tensor, queries: torch.Tensor, modality: str
) -> torch.Tensor:
    proj = model.llm_proj_vision if modality == "vision" else model.llm_proj_tactile
    vocab = model.llm.get_input_embeddings().weight[data.caption_vocab].detach().float()
    return prefix_grounding(proj(queries), data.caption_ids[idx], data.caption_mask[idx], vocab)


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, file=sys.stderr, leave=False, dynamic_ncols=True)


# -- one step of each stage -------------------------------------------------------------------


def clip_kwargs(data: TrainData, idx: torch.Tensor) -> dict:
    """The frame positions and mask of pairs ``idx`` for a model that reads clips, else none."""
    if data.tactile_positions is None:
        return {}
    return {"positions": data.tactile_positions[idx], "frame_mask": data.tactile_frame_mask[idx]}


def stage1_losses(
    model: VitaTouch, data: TrainData, batch: list[Pair], task: str, gen: torch.Generator
) -> dict[str, torch.Tensor]:
    """InfoNCE vision-text and touch-text on pooled queries, plus matching with hard negatives."""
    idx = torch.tensor([data.index[p.pair_id] for p in batch])
    answers = [p.questions[task].answer for p in batch]
    t_idx = torch.tensor([data.text_id[a] for a in answers])
    same = same_matrix(answers)
    states, tmask = data.text_states[t_idx], data.text_mask[t_idx]
    t_hat = model.text_embedding(states)  # (N, d)
    scale = model.logit_scale.exp().clamp(max=100.0)
    losses = {"itc": torch.zeros(()), "ptm": torch.zeros(()), "ground": torch.zeros(())}
    for modality, tokens, present, qf in (
        ("vision", data.vision_tokens, data.has_vision, model.encode_vision),
        ("tactile", data.tactile_tokens, data.has_tactile, model.encode_tactile),
    ):
        keep = present[idx]
        if keep.sum() < 2:
            continue
        extra = clip_kwargs(data, idx[keep]) if modality == "tactile" else {}
        queries = qf(tokens=tokens[idx][keep].float(), **extra)  # (n, 32, d_q)
        z = model.shared_embedding(queries, modality)  # (n, d)
        sub_same = same[keep][:, keep]
        losses["itc"] = losses["itc"] + infonce(z, t_hat[keep], scale, sub_same)
        # Matching: each perception with its own text, a hard negative text, and each text with a
        # hard negative perception; negatives are drawn from softmax(similarity / temperature),
        # matches zeroed, as BLIP-2 does. Cosines alone lie in [-1, 1], so their softmax is
        # nearly uniform (the most similar text at most e^2 ~ 7 times likelier than the least):
        # the contrastive temperature makes the draw follow similarity.
        sim = (z @ t_hat[keep].t()).detach() * scale.detach()
        neg_text = sample_hard_negatives(sim, sub_same, gen)
        neg_perc = sample_hard_negatives(sim.t(), sub_same, gen)
        ok_t, ok_p = neg_text >= 0, neg_perc >= 0
        s, m = states[keep], tmask[keep]
        q_all = torch.cat([queries, queries[ok_t], queries[neg_perc[ok_p]]])
        s_all = torch.cat([s, s[neg_text[ok_t]], s[ok_p]])
        m_all = torch.cat([m, m[neg_text[ok_t]], m[ok_p]])
        labels = torch.cat([torch.ones(len(queries)), torch.zeros(int(ok_t.sum()) + int(ok_p.sum()))])
        logits = model.match_head(q_all, 0 if modality == "vision" else 1, s_all, m_all)
        losses["ptm"] = losses["ptm"] + matching_loss(logits, labels)
        losses["ground"] = losses["ground"] + grounding_loss(model, data, idx[keep], queries, modality)
    return losses


def _stage2_chats(model: VitaTouch, batch: list[Pair], rng: random.Random, tasks=PROPERTY_TASKS):
    chats = []
    for p in batch:
        turns = []
        order = [t for t in tasks if t in p.questions]
        rng.shuffle(order)
        for task in order:
            q = p.questions[task]
            pool = (*TRAIN_INSTRUCTIONS.get(task, ()), q.instruction)
            turns.append((rng.choice(pool), q.answer))
        chats.append(tokenize_chat(model.tokenizer, model.cfg.llm.system_prompt, turns))
    return chats


def stage2_losses(
    model: VitaTouch,
    data: TrainData,
    batch: list[Pair],
    rng: random.Random,
    dropout: float,
    autocast: bool = True,
    background_dropout: float = 0.0,
    llm_batch: int | None = None,
) -> dict[str, torch.Tensor]:
    """Autoregressive VQA through the frozen LLM, plus vision-touch InfoNCE, plus the
    alignment of the pair's shared-space embedding with its answers' texts. The VQA loss takes
    the first ``llm_batch`` pairs (all when None); the other terms take the whole batch."""
    idx = torch.tensor([data.index[p.pair_id] for p in batch])
    q_v = model.encode_vision(tokens=data.vision_tokens[idx].float())  # (B, 32, d_q)
    images = data.tactile_images[idx]
    if data.tactile_images_estimated is not None and background_dropout > 0:
        est = torch.tensor([rng.random() < background_dropout for _ in batch])
        est = est.view(-1, *([1] * (images.ndim - 1)))
        images = torch.where(est, data.tactile_images_estimated[idx], images)
    if images.ndim == 5:
        # A clip's frames: the encoder learns from the deepest frame (the last slot), the others
        # go through it without gradients (a third of the cost of training on all five).
        b, f = images.shape[:2]
        pixels = normalise(images.flatten(0, 1)).view(b, f, 3, *images.shape[2:4])
        with torch.no_grad():
            earlier = model.tactile_tokens(pixels[:, :-1])
        deepest = model.tactile_tokens(pixels[:, -1])[:, None]
        tokens = torch.cat([earlier, deepest], dim=1)
        q_t = model.encode_tactile(tokens=tokens, **clip_kwargs(data, idx))  # (B, 32, d_q)
    else:
        q_t = model.encode_tactile(normalise(images))  # (B, 32, d_q)
    has_v, has_t = data.has_vision[idx].clone(), data.has_tactile[idx].clone()
    for b in range(len(batch)):  # modality dropout: learn to answer from what there is
        r = rng.random()
        if has_v[b] and has_t[b]:
            if r < dropout:
                has_v[b] = False
            elif r < 2 * dropout:
                has_t[b] = False
    n_llm = len(batch) if llm_batch is None else min(llm_batch, len(batch))
    prefix, pmask = model.prefix_with_presence(
        Encoded(q_v[:n_llm], q_t[:n_llm]), has_v[:n_llm], has_t[:n_llm]
    )  # (n_llm, 64, d_llm)
    chats = _stage2_chats(model, batch[:n_llm], rng)
    embeds, attn, labels = build_inputs(prefix, pmask, chats, model.llm.get_input_embeddings())
    # bfloat16 autocast through the frozen LLM: 1.7x faster on a CPU with AMX, while a float32
    # LLM's own weights stay float32 for inference (LLMConfig.dtype).
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        out = model.llm(
            inputs_embeds=embeds, attention_mask=attn, position_ids=packed_positions(attn), labels=labels
        )
    losses = {"vqa": out.loss.float()}
    both = data.has_vision[idx] & data.has_tactile[idx]
    if both.sum() >= 2:
        z_v = model.shared_embedding(q_v[both], "vision")
        z_t = model.shared_embedding(q_t[both], "tactile")
        same_obj = same_matrix([p.object_id for p, k in zip(batch, both.tolist(), strict=True) if k])
        # Two captures of one object are both true matches: not negatives of each other.
        losses["vt"] = infonce(z_v, z_t, 1.0 / 0.1, same_obj)
    else:
        losses["vt"] = torch.zeros(())
    losses["align"] = alignment_loss(model, data, batch, q_v, q_t, has_v, has_t)
    losses["ground"] = torch.zeros(())
    for modality, queries, present in (
        ("vision", q_v, data.has_vision[idx]),
        ("tactile", q_t, data.has_tactile[idx]),
    ):
        if present.any():
            losses["ground"] = losses["ground"] + grounding_loss(
                model, data, idx[present], queries[present], modality
            )
    return losses


def alignment_loss(
    model: VitaTouch,
    data: TrainData,
    batch: list[Pair],
    q_v: torch.Tensor,
    q_t: torch.Tensor,
    has_v: torch.Tensor,
    has_t: torch.Tensor,
) -> torch.Tensor:
    """Cross-entropy of each pair's answer among its task's candidate texts, scored in the shared
    space as the engine scores them (:meth:`vitatouch.inference.Engine.alignment`): the pooled
    embedding of the modalities present against each candidate's text embedding."""
    z_v = model.shared_embedding(q_v, "vision") * has_v[:, None]
    z_t = model.shared_embedding(q_t, "tactile") * has_t[:, None]
    z = torch.nn.functional.normalize(z_v + z_t, dim=-1)  # (B, d)
    scale = model.logit_scale.exp().clamp(max=100.0)
    total, n = torch.zeros(()), 0
    for task, cands in data.candidates.items():
        rows = [
            (b, cands.index(p.questions[task].answer))
            for b, p in enumerate(batch)
            if task in p.questions and p.questions[task].answer in cands
        ]
        if not rows or len(cands) < 2:
            continue
        t_hat = model.text_embedding(data.text_states[torch.tensor([data.text_id[c] for c in cands])])
        b_idx = torch.tensor([b for b, _ in rows])
        target = torch.tensor([c for _, c in rows])
        total = total + torch.nn.functional.cross_entropy(scale * z[b_idx] @ t_hat.t(), target)
        n += 1
    return total / max(n, 1)


# -- validation -------------------------------------------------------------------------------


@torch.no_grad()
def validate_stage1(model: VitaTouch, data: TrainData) -> dict[str, float]:
    """Zero-shot score in the shared space: each val pair against every candidate answer text."""
    from vitatouch.metrics import descriptor_recall

    model.eval()
    val = data.val
    idx = torch.tensor([data.index[p.pair_id] for p in val])
    z = 0
    for modality, tokens, present, qf in (
        ("vision", data.vision_tokens, data.has_vision, model.encode_vision),
        ("tactile", data.tactile_tokens, data.has_tactile, model.encode_tactile),
    ):
        extra = clip_kwargs(data, idx) if modality == "tactile" else {}
        zm = model.shared_embedding(qf(tokens=tokens[idx].float(), **extra), modality)
        z = z + zm * present[idx, None]
    z = torch.nn.functional.normalize(z, dim=-1)
    scores = {}
    for task in PROPERTY_TASKS:
        cands = data.candidates[task]
        if not cands:
            continue
        t_idx = torch.tensor([data.text_id[c] for c in cands])
        t_hat = model.text_embedding(data.text_states[t_idx])
        pred = (z @ t_hat.t()).argmax(dim=1)
        truth = [p.questions[task].answer for p in val]
        guesses = [cands[int(i)] for i in pred]
        if task == "material":
            scores["descriptor_recall"] = sum(
                descriptor_recall(g, t) for g, t in zip(guesses, truth, strict=True)
            ) / len(val)
        else:
            scores[f"{task}_accuracy"] = sum(g == t for g, t in zip(guesses, truth, strict=True)) / len(val)
    scores["mean_task_score"] = sum(scores.values()) / len(scores)
    return scores


@torch.no_grad()
def validate_stage2(
    model: VitaTouch, data: TrainData, tasks: dict[str, list[str]], n: int
) -> dict[str, float]:
    """Mean task score of the model's own answers on a fixed subset of the val split."""
    from vitatouch.evaluate import evaluate_pairs

    model.eval()
    step = max(1, len(data.val) // n)
    subset = data.val[::step][:n]
    report = evaluate_pairs(model, {"tasks": tasks, "id": "training"}, subset, progress=False)
    return {k: v for k, v in report["metrics"].items() if isinstance(v, float)}


# -- the loop ---------------------------------------------------------------------------------


@dataclass
class History:
    rows: list[dict] = field(default_factory=list)

    def add(self, **row) -> None:
        self.rows.append(row)


def fit(
    model: VitaTouch,
    stage: Stage,
    data: TrainData,
    cfg: TrainConfig,
    out: Path,
    *,
    history: History,
    progress: bool = True,
    resume: dict | None = None,
    baseline: bool = False,
    settings: dict | None = None,
) -> dict:
    """Train one stage; keep the best validation state in the model. Returns the best scores.

    Args:
        baseline: validate the starting weights before the first step, as step 0, and keep
            them unless a step beats them (a start from a trained checkpoint, which a fresh
            learning rate can undo).
        settings: what the run was started with (:func:`run_settings`), kept in each snapshot
            so that a run started again with other settings does not resume it.
    """
    steps = cfg.stage1_steps if stage.name == "stage1" else cfg.stage2_steps
    batch_size = cfg.stage1_batch if stage.name == "stage1" else max(cfg.stage2_batch, cfg.stage2_align_batch)
    eval_every = cfg.eval_every or max(1, steps // 6)
    groups = stage.param_groups(model)
    params = [p for g in groups for p in g["params"]]
    opt = torch.optim.AdamW(
        [
            {
                "params": g["params"],
                "weight_decay": cfg.weight_decay if g["decay"] else 0.0,
                "lr_scale": g["lr_scale"],
            }
            for g in groups
        ],
        lr=cfg.warmup_lr,
    )
    rng = random.Random(cfg.seed * 1000 + (1 if stage.name == "stage1" else 2))
    gen = torch.Generator().manual_seed(cfg.seed)
    start, best, best_state = 0, None, None
    if resume and resume.get("stage") == stage.name:
        opt.load_state_dict(resume["optimizer"])
        start, best = resume["step"], resume.get("best")
        best_state = resume.get("best_state")
        rng.setstate(_tuple_state(resume["rng"]))
        gen.set_state(resume["gen"])
        if "torch_rng" in resume:  # dropout and modality dropout draw from torch's own generator
            torch.set_rng_state(resume["torch_rng"])
        print(f"pretrain: resuming {stage.name} at step {start}/{steps}", file=sys.stderr)
    order: list[Pair] = []
    if resume and resume.get("stage") == stage.name and resume.get("order"):
        # The rest of the epoch the killed run was in, so the resumed run sees the same batches.
        by_id = {p.pair_id: p for p in data.train}
        order = [by_id[i] for i in resume["order"] if i in by_id]

    def validate_at(done: int, note: str = "") -> str:
        """Validate the weights after ``done`` steps, record them, keep them if best; the line
        that says so."""
        nonlocal best, best_state
        scores = (
            validate_stage1(model, data)
            if stage.name == "stage1"
            else validate_stage2(model, data, data.tasks, cfg.val_pairs)
        )
        history.add(stage=stage.name, step=done, val=scores)
        if best is None or scores["mean_task_score"] > best["mean_task_score"]:
            best = {**scores, "step": done}
            best_state = {k: v.detach().clone() for k, v in model.saved_state().items()}
        return f"{stage.name} step {done}{note}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items())

    if baseline and start == 0:
        line = validate_at(0, " (the starting weights)")
        if progress:
            print(line, file=sys.stderr)
    bar = _bar(steps, stage.name, progress)
    bar.update(start)
    t0 = time.time()
    for step in range(start, steps):
        model.train()
        model.vision_encoder.eval()
        model.text_encoder.eval()
        model.llm.eval()
        # Batch norm statistics stay frozen: a batch of four cannot estimate them.
        for mod in model.tactile_encoder.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.eval()
        lr = lr_at(step, steps, cfg)
        for group in opt.param_groups:
            group["lr"] = lr * group.get("lr_scale", 1.0)
        if len(order) < batch_size:
            fresh = list(data.train)
            rng.shuffle(fresh)
            order.extend(fresh)
        batch, order = order[:batch_size], order[batch_size:]
        if stage.name == "stage1":
            task = PROPERTY_TASKS[step % len(PROPERTY_TASKS)]
            batch = [p for p in batch if task in p.questions]
            terms = stage1_losses(model, data, batch, task, gen)
        else:
            terms = stage2_losses(
                model,
                data,
                batch,
                rng,
                cfg.modality_dropout,
                native_bf16() if cfg.bf16 is None else cfg.bf16,
                cfg.background_dropout,
                llm_batch=cfg.stage2_batch,
            )
        loss = sum(stage.losses[k] * v for k, v in terms.items())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        history.add(
            stage=stage.name,
            step=step + 1,
            lr=lr,
            loss=loss.item(),
            **{k: v.item() for k, v in terms.items()},
        )
        bar.set_postfix(loss=f"{loss.item():.3f}")
        bar.update(1)
        if (step + 1) % eval_every == 0 or step + 1 == steps:
            bar.write(validate_at(step + 1))
            _save_resume(
                out,
                stage,
                step + 1,
                opt,
                rng,
                gen,
                best,
                best_state,
                history,
                model,
                order,
                settings=settings,
            )
            plot_curves(history, out / "curves.png")
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state, strict=False)
    return {**(best or {}), "wall_s": round(time.time() - t0, 1)}


def _best_from_history(rows: list[dict], stage: str) -> dict:
    """A finished stage's best validation (as :func:`fit` returns it, less its wall time, which
    a resumed run no longer knows) from the history rows of a snapshot."""
    vals = [r for r in rows if r.get("stage") == stage and "val" in r]
    if not vals:
        return {"resumed": True}
    best = max(vals, key=lambda r: r["val"].get("mean_task_score", float("-inf")))
    return {**best["val"], "step": best["step"], "resumed": True}


def _tuple_state(state):
    return tuple(_tuple_state(s) if isinstance(s, list) else s for s in state)


def _save_resume(
    out: Path,
    stage: Stage,
    step: int,
    opt,
    rng,
    gen,
    best,
    best_state,
    history,
    model,
    order=(),
    *,
    settings: dict | None = None,
) -> None:
    """A resumable snapshot (``resume.pt``, tensors and plain values only: loads weights_only):
    weights, optimiser, every random state and the batches left in the epoch, so a resumed run
    takes the steps the killed one would have, and the run's ``settings`` (:func:`run_settings`)."""
    out.mkdir(parents=True, exist_ok=True)
    blob = {
        "stage": stage.name,
        "step": step,
        "optimizer": opt.state_dict(),
        "model": {k: v.detach().clone() for k, v in model.saved_state().items()},
        "rng": _list_state(rng.getstate()),
        "gen": gen.get_state(),
        "torch_rng": torch.get_rng_state(),
        "order": [p.pair_id for p in order],
        "best": best,
        "best_state": best_state,
        "history": history.rows,
        "settings": settings,
    }
    tmp = out / ".resume.pt.tmp"
    torch.save(blob, tmp)
    tmp.replace(out / "resume.pt")


def _list_state(state):
    return [_list_state(s) if isinstance(s, tuple) else s for s in state]


#: Settings that do not change what a run trains, so a snapshot resumes whatever they are: the
#: thread count; the press's own two (the press step's steps and peak carry them); bfloat16
#: arithmetic, which is the CPU's, not a flag (a run moved to a CPU of another kind goes on);
#: the number of validation pairs the confidence is fitted on after training.
_NOT_SETTINGS = ("threads", "press_steps", "press_lr", "bf16", "calibration_pairs")


def _training_settings(train_config: dict) -> dict:
    """A ``TrainConfig`` as a dict, less :data:`_NOT_SETTINGS`: what a snapshot's run and a
    finished one-frame model are compared on."""
    return {k: v for k, v in train_config.items() if k not in _NOT_SETTINGS}


#: How a refusal names a setting: the command line's flag where there is one.
FLAG_NAMES = {
    "seed": "--seed",
    "stage1_steps": "--stage1-steps",
    "stage2_steps": "--stage2-steps",
    "stage1_batch": "--stage1-batch",
    "stage2_batch": "--stage2-batch",
    "stage2_align_batch": "--stage2-align-batch",
    "peak_lr": "--lr",
    "preset": "--preset",
    "stages": "--stage",
    "init": "--init",
    "paths": "the paper preset's model folders",
    "tactile_frames": "--tactile-frames",
    "llm_dtype": "--llm-dtype",
    "pairs": "the train and val pairs of --data",
}


def run_settings(
    cfg: TrainConfig,
    model: VitaTouch,
    *,
    preset_name: str,
    stages: str,
    init_id: str | None,
    pairs,
    paths: Mapping[str, str] | None = None,
) -> dict:
    """What makes a run the run it is, as plain values: the training settings (less
    :data:`_NOT_SETTINGS`), the preset and its model folders, stages, the starting checkpoint
    (its id, not its path: the same checkpoint named another way is the same start), frames
    read, LLM precision and the train and val pairs (a hash of each pair's split and id). A
    snapshot keeps them; :func:`check_resume` compares."""
    settings = {
        "train_config": _training_settings(asdict(cfg)),
        "preset": preset_name,
        "paths": {k: str(v) for k, v in (paths or {}).items() if v} or None,  # the folders given
        "stages": stages,
        "init": init_id,
        "tactile_frames": model.cfg.tactile.frames,
        "llm_dtype": model.cfg.llm.dtype,
        "pairs": pairs_hash(pairs),
    }
    return json.loads(json.dumps(settings))  # tuples as lists, as a snapshot gives them back


def pairs_hash(pairs) -> str:
    """A short hash of the pairs' splits and ids: the same data however its folder is named."""
    ids = "\n".join(sorted(f"{p.split}/{p.pair_id}" for p in pairs))
    return hashlib.sha256(ids.encode()).hexdigest()[:16]


def check_resume(
    resume: dict | None, settings: dict, path: Path, names: Mapping[str, str] | None = None
) -> None:
    """Refuse, in one line, to resume a snapshot of a run started with other settings (a
    snapshot older than the settings it keeps is resumed as before). ``names`` overrides
    :data:`FLAG_NAMES` (the recipe's press step: its steps and peak are ``--press-steps`` and
    ``--press-lr``).

    Raises:
        VitaTouchError: naming the first settings that differ, there and here.
    """
    kept = (resume or {}).get("settings")
    if not kept or kept == settings:
        return

    def flat(s: dict) -> dict:
        return {**s.get("train_config", {}), **{k: v for k, v in s.items() if k != "train_config"}}

    flat_kept, flat_now = flat(kept), flat(settings)
    diff = [k for k in sorted(set(flat_kept) | set(flat_now)) if flat_kept.get(k) != flat_now.get(k)]
    label = {**FLAG_NAMES, **(names or {})}
    what = ", ".join(
        f"{label.get(k, k)} {flat_kept.get(k)!r} there, {flat_now.get(k)!r} here" for k in diff[:3]
    )
    if len(diff) > 3:
        what += f" and {len(diff) - 3} more"
    raise VitaTouchError(
        f"{path} is a snapshot of a run with other settings ({what}); run with the same settings "
        "to resume it, or delete it to start over"
    )


def load_resume(out: Path) -> dict | None:
    path = out / "resume.pt"
    if not path.is_file():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torn or foreign file: say so rather than guess
        raise VitaTouchError(f"cannot resume from {path}: {exc}; delete it to start over") from None


def plot_curves(history: History, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = sorted({r["stage"] for r in history.rows})
    fig, axes = plt.subplots(2, max(1, len(stages)), figsize=(6 * max(1, len(stages)), 7), squeeze=False)
    for col, stage in enumerate(stages):
        rows = [r for r in history.rows if r["stage"] == stage and "loss" in r]
        ax = axes[0][col]
        for key in sorted({k for r in rows for k in r} - {"stage", "step", "lr"}):
            ax.plot([r["step"] for r in rows], [r[key] for r in rows], label=key, lw=0.8)
        ax.set_title(f"{stage}: training losses")
        ax.set_xlabel("step")
        ax.legend()
        vals = [r for r in history.rows if r["stage"] == stage and "val" in r]
        ax = axes[1][col]
        for key in sorted({k for r in vals for k in r["val"]}):
            ax.plot([r["step"] for r in vals], [r["val"][key] for r in vals], marker="o", label=key)
        ax.set_title(f"{stage}: validation")
        ax.set_xlabel("step")
        ax.set_ylim(0, 1)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _material_names(pairs, descriptions) -> dict[str, str]:
    """{description: material name} from pairs that carry both labels (one name each)."""
    seen: dict[str, set[str]] = {}
    for p in pairs:
        d, n = p.labels.get("material"), p.labels.get("material_name")
        if d in descriptions and n:
            seen.setdefault(d, set()).add(n)
    return {d: next(iter(ns)) for d, ns in seen.items() if len(ns) == 1}


def pretrain(
    data_dir: Path,
    out: Path,
    *,
    preset_name: str = "default",
    stages: str = "all",
    cfg: TrainConfig | None = None,
    max_steps: int | None = None,
    progress: bool = True,
    init: Path | None = None,
    paths: dict[str, str] | None = None,
    llm_dtype: str | None = None,
    tactile_frames: int | None = None,
    fit_references: bool = True,
    flag_names: Mapping[str, str] | None = None,
) -> dict:
    """``vitatouch pretrain``: train the stages on a dataset and save a checkpoint in ``out``.

    A preset that reads press clips (the default), asked for all stages with neither ``init``
    nor ``tactile_frames``, is trained by its two-step recipe
    (:func:`_pretrain_one_frame_then_press`): ``cfg``'s steps and peak are the one-frame
    step's, ``cfg.press_steps`` and ``cfg.press_lr`` the press's; the result then also names
    the one-frame model (``one_frame``).

    Args:
        max_steps: cap on the steps of each stage (quick runs).
        init: a checkpoint to start from (stage 2 after a separate stage-1 run).
        paths: the ``paper`` preset's local model folders (see :func:`vitatouch.config.preset`).
        llm_dtype: hold the frozen LLM in this precision instead of the preset's
            (:attr:`vitatouch.config.LLMConfig.dtype`).
        tactile_frames: frames of each press clip the model reads instead of the preset's
            (:attr:`vitatouch.config.EncoderConfig.frames`; 1: one frame).
        fit_references: fit the confidence temperatures, fusion and familiarity references at
            the end (minutes on a CPU); the two-step recipe leaves them off for its one-frame
            model, which only the press step reads, and which fits its own.
        flag_names: how a refusal to resume names the settings, over :data:`FLAG_NAMES`.
    """
    from vitatouch.checkpoint import load_checkpoint, round_to_half, save_checkpoint
    from vitatouch.config import preset
    from vitatouch.fitting import calibrate, fit_checkpoint_familiarity, fit_press_readers
    from vitatouch.sim.materials import VOCABULARY

    cfg = cfg or TrainConfig()
    if cfg.bf16 is None:
        cfg.bf16 = native_bf16()
    if max_steps is not None:
        cfg.stage1_steps = min(cfg.stage1_steps, max_steps)
        cfg.stage2_steps = min(cfg.stage2_steps, max_steps)
    if cfg.press_steps and (
        frames := press_recipe_frames(
            preset_name, init=init, tactile_frames=tactile_frames, stages=stages, paths=paths
        )
    ):
        return _pretrain_one_frame_then_press(
            data_dir,
            out,
            frames,
            preset_name=preset_name,
            cfg=cfg,
            max_steps=max_steps,
            progress=progress,
            paths=paths,
            llm_dtype=llm_dtype,
        )
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    pairs = load_pairs(data_dir)
    train = [p for p in pairs if p.split == "train"]
    val = [p for p in pairs if p.split == "val"]
    if not train or not val:
        raise VitaTouchError(
            f"{data_dir} needs both a train and a val split (has {len(train)} train and {len(val)} val pairs)"
        )
    t0 = time.time()
    grown = False
    init_meta: dict = {}
    if init is not None:
        model, init_meta = load_checkpoint(init)
        if llm_dtype is not None and llm_dtype != model.cfg.llm.dtype:
            raise VitaTouchError(
                f"--init {init} holds its LLM in {model.cfg.llm.dtype}; a different --llm-dtype "
                "starts a new model, not a continued one"
            )
        if tactile_frames is not None and tactile_frames != model.cfg.tactile.frames:
            if model.cfg.tactile.frames != 1:
                raise VitaTouchError(
                    f"--init {init} reads {model.cfg.tactile.frames} tactile frames of a press; a "
                    f"model of {tactile_frames} would drop what it learnt of the press (only a "
                    "one-frame checkpoint grows into one that reads clips)"
                )
            # A one-frame checkpoint grows into a clip model: the press is learnt on top of it.
            try:
                model.read_clips(tactile_frames)
            except ValueError as exc:  # fewer than 2 frames, or more than a clip model reads
                raise VitaTouchError(f"--tactile-frames {tactile_frames}: {exc}") from None
            grown = True
    else:
        try:
            config = preset(preset_name, paths=paths)
            if llm_dtype is not None:
                config = replace(config, llm=replace(config.llm, dtype=llm_dtype))
            if tactile_frames is not None:
                config = replace(config, tactile=replace(config.tactile, frames=tactile_frames))
        except ValueError as exc:
            raise VitaTouchError(str(exc)) from None
        model = VitaTouch(config)
    # A snapshot of a run with other settings is refused before the features are read.
    resume = load_resume(out)
    settings = run_settings(
        cfg,
        model,
        preset_name=preset_name,
        stages=stages,
        init_id=(init_meta.get("id") or str(init)) if init is not None else None,
        pairs=train + val,
        paths=paths,
    )
    check_resume(resume, settings, out / "resume.pt", names=flag_names)
    data = TrainData(model, train, val, progress=progress, frozen_tactile=STAGE1 in STAGES[stages])
    history = History()
    done: dict[str, dict] = {}
    for stage in STAGES[stages]:
        if (
            resume
            and resume.get("stage") != stage.name
            and stage is STAGE1
            and resume.get("stage") == "stage2"
        ):
            # Stage 1 finished before the interruption: its best validation, from the history
            # the snapshot kept, so meta.json still says what both stages reached.
            done[stage.name] = _best_from_history(resume.get("history", []), stage.name)
            continue
        if resume and resume.get("stage") == stage.name:
            model.load_state_dict(resume["model"], strict=False)
            history.rows = list(resume["history"])
        first = stage is STAGES[stages][0]
        if grown:
            stage = warm_start(stage)
        done[stage.name] = fit(
            model,
            stage,
            data,
            cfg,
            out,
            history=history,
            progress=progress,
            resume=resume,
            # A warm start is a candidate of its own: the first stage after --init keeps the
            # checkpoint it started from unless a step validates better.
            baseline=init is not None and first,
            settings=settings,
        )
        resume = None
    # Half precision for the default preset (also when grown from a default checkpoint by --init),
    # and what is fitted below is fitted on the weights as they are saved.
    half = model.cfg.preset == "default"
    if half:
        round_to_half(model)
    descriptions = data.candidates.get("material", [])
    # The press reader (hardness from the force a clip recorded) is fitted on the training pairs,
    # its weight in the fusion on validation with the rest.
    fit_fusion = STAGE2 in STAGES[stages] and fit_references
    readers = fit_press_readers(model, train, data.tasks, progress=progress) if fit_fusion else {}
    temperatures, fusion = (
        calibrate(
            model, data.val[: cfg.calibration_pairs or None], data.tasks, descriptions, press_readers=readers
        )
        if fit_fusion
        else ({}, {})
    )
    # What the model learnt from, so the station can say when an input is unlike it.
    familiarity = fit_checkpoint_familiarity(model, train, val, out) if fit_references else None
    meta = {
        "tasks": data.tasks,
        "temperatures": temperatures,
        "fusion": fusion,
        **({"familiarity": familiarity} if familiarity else {}),
        "descriptions": descriptions,
        # The material each description is of, where the data names it (a material answer
        # names the material: vitatouch.inference.material_names).
        **({"material_names": names} if (names := _material_names(train, descriptions)) else {}),
        "vocabulary": list(VOCABULARY),
        "trained": {
            "data": str(data_dir),
            "stages": list(done),
            "best": done,
            "train_config": asdict(cfg),
            "train_pairs": len(train),
            "pairs_sha": settings["pairs"],  # the train and val pairs, however --data was spelled
            "val_pairs": len(val),
            "wall_s": round(time.time() - t0, 1),
            "torch_threads": torch.get_num_threads(),
            "init": str(init) if init else None,
        },
    }
    ckpt_id = save_checkpoint(model, out, meta, half=half)
    plot_curves(history, out / "curves.png")
    (out / "history.json").write_text(json.dumps(history.rows) + "\n")
    (out / "resume.pt").unlink(missing_ok=True)
    return {"checkpoint": ckpt_id, "out": str(out), **meta["trained"]}


#: Where the two-step recipe keeps its one-frame model inside ``out`` until the press is learnt.
ONE_FRAME_DIR = "one-frame"


def press_recipe_frames(
    preset_name: str, *, init=None, tactile_frames: int | None = None, stages: str = "all", paths=None
) -> int:
    """The frames of a press the two-step recipe trains for, or 0 where a run is not the recipe:
    it is a preset that reads clips, all stages, neither ``init`` nor ``tactile_frames``. (A
    preset that cannot be built here, the paper's without its folders, is not; the run itself
    then says why.)"""
    from vitatouch.config import preset

    if init is not None or tactile_frames is not None or stages != "all":
        return 0
    try:
        frames = preset(preset_name, paths=paths).tactile.frames
    except ValueError:
        return 0
    return frames if frames > 1 else 0


def _pretrain_one_frame_then_press(
    data_dir: Path,
    out: Path,
    frames: int,
    *,
    preset_name: str,
    cfg: TrainConfig,
    max_steps,
    progress,
    paths,
    llm_dtype,
) -> dict:
    """The recipe of a preset that reads ``frames`` frames of a press: the one-frame model
    (stages 1 and 2 as ``cfg`` says) into ``out/one-frame``, then that checkpoint grown to read
    clips and stage 2 on top of it (``cfg.press_steps`` at ``cfg.press_lr``) into ``out``; the
    same two runs as ``pretrain --tactile-frames 1`` and ``pretrain --init ONE --tactile-frames F
    --stage 2``, so the same seed gives the same weights. A run stopped in either step resumes
    there (a finished one-frame model with the same settings and data is kept); the one-frame
    folder is removed once the clip model is written, and meta.json names what it was."""
    import shutil

    from vitatouch.checkpoint import read_meta, update_meta
    from vitatouch.config import preset

    one = out / ONE_FRAME_DIR
    first = replace(cfg)  # what the one-frame run records (the press settings ride along)

    def same_data(trained: dict) -> bool:
        # The same train and val pairs (a model written before the hash: the same folder name).
        if "pairs_sha" not in trained:
            return trained.get("data") == str(data_dir)
        pairs = [p for p in load_pairs(data_dir) if p.split in ("train", "val")]
        return trained["pairs_sha"] == pairs_hash(pairs)

    dtype = llm_dtype or preset(preset_name, paths=paths).llm.dtype
    done = None
    if (one / "meta.json").is_file() and not (one / "resume.pt").exists():
        try:
            meta = read_meta(one)
            kept_dtype = json.loads((one / "config.json").read_text())["llm"]["dtype"]
        except (VitaTouchError, OSError, ValueError, KeyError, TypeError):  # torn: trained again below
            meta, kept_dtype = {}, None
        trained = meta.get("trained", {})
        if (
            # What makes the one-frame model what it is, as a snapshot is compared.
            _training_settings(trained.get("train_config") or {}) == _training_settings(asdict(first))
            and same_data(trained)
            and kept_dtype == dtype
        ):
            done = {"checkpoint": meta.get("id"), **trained}
    if done is None:
        # A press snapshot in ``out`` grew from another one-frame model: it must not resume.
        (out / "resume.pt").unlink(missing_ok=True)
        done = pretrain(
            data_dir,
            one,
            preset_name=preset_name,
            cfg=first,
            max_steps=max_steps,
            progress=progress,
            paths=paths,
            llm_dtype=llm_dtype,
            tactile_frames=1,
            fit_references=False,  # a step of the recipe, read only by the press step
        )
    press = replace(cfg, stage2_steps=cfg.press_steps, peak_lr=cfg.press_lr)
    result = pretrain(
        data_dir,
        out,
        preset_name=preset_name,
        stages="2",
        cfg=press,
        max_steps=max_steps,
        progress=progress,
        init=one,
        tactile_frames=frames,
        flag_names={"stage2_steps": "--press-steps", "peak_lr": "--press-lr"},
    )
    one_frame = {
        "id": done.get("checkpoint"),
        "stages": done.get("stages"),
        "best": done.get("best"),
        "train_config": done.get("train_config"),
        "wall_s": done.get("wall_s"),
    }
    meta = read_meta(out)
    trained = {
        **meta["trained"],
        "init": f"the recipe's one-frame model ({one_frame['id']})",
        "one_frame": one_frame,
        "recipe_wall_s": round(
            float(one_frame["wall_s"] or 0) + float(meta["trained"].get("wall_s") or 0), 1
        ),
    }
    update_meta(out, trained=trained)
    if (one / "history.json").is_file():  # the first step's curves stay beside the press's
        shutil.copyfile(one / "history.json", out / "history-one-frame.json")
    shutil.rmtree(one, ignore_errors=True)
    return {**result, "init": trained["init"], "one_frame": one_frame}
