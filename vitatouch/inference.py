"""The inference engine: encode a pair once, answer any number of questions about it.

Encoding a pair runs both encoders and Q-Formers and then the LLM over the chat head and the
prefix, whose key/value cache is kept: a question afterwards costs only its own tokens. Closed-
set questions are answered by the model's own scores of each candidate answer (the probability
of the candidate's tokens after the question), turned into a calibrated confidence with a
temperature fitted on validation data. A material question is answered the same way among the
descriptions the model was trained on, shortlisted in the shared space (:meth:`Engine.describe`);
other questions are answered by greedy generation.
"""

from __future__ import annotations

import copy
import math
import re
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vitatouch.checkpoint import checkpoint_revision
from vitatouch.encoders import to_tensor
from vitatouch.errors import VitaTouchError
from vitatouch.familiarity import Familiarity, judge, temper
from vitatouch.heads import (
    HeadSet,
    encode_frame_pixels,
    imprint_features,
    pair_features,
    pool_tokens,
    touch_frame_pixels,
)
from vitatouch.model import ChatTokens, Encoded, VitaTouch, tokenize_chat
from vitatouch.press import PRESS_KEY, PressReader, press_features
from vitatouch.prompts import TASK_KEYWORDS, TASKS, TRAIN_INSTRUCTIONS
from vitatouch.routing import Router, Routing, keyword_hits

# no_repeat_ngram_size with inputs_embeds applies to the new tokens only: exactly what is wanted.
warnings.filterwarnings("ignore", message="Passing `no_repeat_ngram_size` with `inputs_embeds`")

MAX_QUESTION_CHARS = 2000  # longer questions are cut: the prefix and the answer must still fit
#: Closed-set tasks whose label is scored on one fixed question, however it was asked: a part's
#: defect is what the station's verdict says (it asks this question), so a chat question routed to
#: the defect task ("any flaws?", "is there a dent?") gets the verdict's scores, not a reading of
#: its wording; and a part's hardness or roughness is its own, so "is this object hard or soft?"
#: and "is this thing soft?" get the same label at the same confidence (issue 54, 5: 88% and
#: 60%). The first training phrasing, which an adapter was trained on.
SCORED_AS = {task: TRAIN_INSTRUCTIONS[task][0] for task in ("hardness", "roughness", "defect")}
DESCRIPTION_SHORTLIST = 6  # descriptions the LLM scores, of those the shared space ranks best


def recalibrated(logits: torch.Tensor, calibration) -> torch.Tensor:
    """A task's fused logits as the station's probabilities: over the temperature of its
    ``calibration`` (meta.json's, fitted on new parts; 1 where there is none or it is not a
    positive number), then through its confidence map (:func:`remap_confidence`)."""
    t = calibration.get("temperature") if isinstance(calibration, dict) else None
    ok = isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) and t > 0
    return remap_confidence(torch.softmax(logits / (float(t) if ok else 1.0), dim=-1), calibration)


def remap_confidence(probs: torch.Tensor, calibration) -> torch.Tensor:
    """The top class's probability through the checkpoint's confidence map (``confidence_map``
    of a task's ``calibration``: the share right at each confidence, fitted on new parts), the
    other classes scaled to fill the rest; the label never changes (the top stays on top).
    Without a usable map the probabilities are returned as they are."""
    cmap = calibration.get("confidence_map") if isinstance(calibration, dict) else None
    try:
        xs, ys = np.asarray(cmap["x"], dtype=float), np.asarray(cmap["y"], dtype=float)
    except (TypeError, KeyError, ValueError):
        return probs
    ok = (
        xs.ndim == ys.ndim == 1
        and len(xs) == len(ys) >= 2
        and np.isfinite(xs).all()
        and np.isfinite(ys).all()
    )
    if not ok or probs.numel() < 2:
        return probs
    top_i = int(torch.argmax(probs))
    top = float(probs[top_i])
    second = float(torch.topk(probs, 2).values[1])
    new = float(np.interp(top, xs, ys))
    # Never under chance, and never below what keeps the top class on top once the rest is scaled.
    floor = max(1.0 / probs.numel(), second / max(1e-9, 1.0 - top + second) + 1e-6)
    new = min(1.0, max(new, floor))
    rest = probs.clone()
    rest[top_i] = 0.0
    scale = (1.0 - new) / max(1e-9, float(rest.sum()))
    out = rest * scale
    out[top_i] = new
    return out


@dataclass
class PairContext:
    """A pair encoded once: its prefix, and the LLM's cache over head + prefix."""

    modalities: tuple[str, ...]
    prefix: torch.Tensor  # (1, P, d_llm)
    prefix_mask: torch.Tensor  # (1, P)
    head: list[int]
    cache: object  # transformers Cache over head + prefix, of the LLM as it was at encoding
    encode_ms: float
    embedding: torch.Tensor | None = None  # (d,) pooled shared-space embedding of the pair
    # Each present modality's own shared-space embedding (d,), for a fusion that weighs them.
    modality_embeddings: dict = field(default_factory=dict)
    # The cache under each LLM state (None: the base model; else the adapter's name): a task
    # adapter answers its own task, the base model the others, each from its own cache.
    caches: dict = field(default_factory=dict)
    # The frozen features an adapter's few-shot heads read (vitatouch.heads.FEATURES), and the
    # raw tactile frame (H, W, 3) and its background that ``tactile_raw`` and ``tactile_frame``
    # are computed from when first needed.
    features: dict = field(default_factory=dict)
    raw_tactile: np.ndarray | None = None
    tactile_background: np.ndarray | None = None
    # Its familiarity (vitatouch.familiarity.judge) under each set of references, computed once.
    familiarity: dict = field(default_factory=dict)
    # The press's mechanics (vitatouch.press.press_features) where its clip recorded forces.
    press: np.ndarray | None = None
    # The LLM's scores of a closed set's candidates, by (LLM state, question, candidates): a
    # closed-set answer is scored on its task's fixed wording, so the same property asked again
    # in other words ("would it scratch easily?" after "is it hard?") was scored already.
    scores: dict = field(default_factory=dict)


@dataclass
class Answer:
    answer: str
    task: str
    label: str | None
    confidence: float | None
    latency_ms: float
    model: dict
    scores: dict[str, float] = field(default_factory=dict)
    # How like what the answering model learnt the pair is (vitatouch.familiarity.judge); None:
    # not judged (a checkpoint without references).
    familiarity: dict | None = None
    # How the question was read (vitatouch.routing.Routing.to_dict); None: the task was given.
    routing: dict | None = None

    @property
    def familiar(self) -> bool | None:
        return None if self.familiarity is None else bool(self.familiarity["familiar"])

    def to_dict(self) -> dict:
        return {
            "answer": self.answer,
            "task": self.task,
            "label": self.label,
            "confidence": self.confidence,
            "latency_ms": round(self.latency_ms, 1),
            "model": self.model,
            "familiar": self.familiar,
            "familiarity": self.familiarity,
            "routing": self.routing,
        }


#: Keywords that say how to answer more than what about ("describe the defect"): they count
#: half, so the subject decides.
WEAK_KEYWORDS = frozenset({"describe"})


def route_task(question: str, tasks: Sequence[str] = TASKS) -> str:
    """The task a free question asks about: the task whose keywords it uses most (a weak
    keyword counts half), ties going to the first in TASKS order; "other" when none."""
    text = question.lower()
    best, best_score = "other", 0.0
    for task in TASKS:
        if task not in tasks:
            continue
        score = sum(
            0.5 if k in WEAK_KEYWORDS else 1.0
            for k in TASK_KEYWORDS[task]
            if re.search(rf"\b{re.escape(k)}", text)
        )
        if score > best_score:
            best, best_score = task, score
    return best


def _bounded(question: str) -> str:
    question = "".join(ch if ch.isprintable() or ch in "\n\t" else " " for ch in str(question))
    question = question.strip()
    if not question:
        raise VitaTouchError("the question is empty")
    return question[:MAX_QUESTION_CHARS]


def material_names(descriptions: Sequence[str], recorded: dict | None = None) -> dict[str, str]:
    """Each description's material name: as the checkpoint recorded them, else VitaSim's
    catalogue's where it has every description (a model trained on VitaSim), else none."""
    if isinstance(recorded, dict) and recorded:
        return {str(d): str(n) for d, n in recorded.items()}
    from vitatouch.sim.materials import CATALOGUE

    catalogue = {", ".join(m.descriptors): m.name for m in CATALOGUE}
    if descriptions and all(d in catalogue for d in descriptions):
        return {d: catalogue[d] for d in descriptions}
    return {}


def end_of_turn_id(tokenizer) -> int:
    """The token that ends an answer: ChatML's ``<|im_end|>`` where the vocabulary has it."""
    if "<|im_end|>" in tokenizer.get_vocab():
        return tokenizer.convert_tokens_to_ids("<|im_end|>")
    return tokenizer.eos_token_id


def scored_tokens(
    tokenizer, candidates: Sequence[str], eos_id: int, *, exact: bool = False
) -> list[list[int]]:
    """The tokens of each candidate answer that :meth:`Engine.score` scores: all of them and the
    end of turn, or (unless ``exact``) only the first where the candidates all start differently,
    since that token already decides between them. Adaptation scores its validation examples
    the same way (finetune.lora), so the two agree."""
    cands = [[*tokenizer(c, add_special_tokens=False).input_ids, eos_id] for c in candidates]
    if not exact and len({c[0] for c in cands}) == len(cands):
        return [c[:1] for c in cands]
    return cands


class Engine:
    """A loaded model, ready to answer.

    Args:
        model: a :class:`VitaTouch` in eval mode.
        meta: the checkpoint's ``meta.json`` (tasks, classes, temperatures, id).
    """

    def __init__(self, model: VitaTouch, meta: dict, *, revision: str | None = None) -> None:
        self.model = model.eval()
        self.meta = meta
        #: The checkpoint's full revision (weights, meta.json, familiarity references:
        #: :func:`vitatouch.checkpoint.checkpoint_revision`), what every answer names.
        self.revision = revision or checkpoint_revision(meta)
        self.tasks: dict[str, list[str]] = dict(meta.get("tasks", {}))
        self.temperatures: dict[str, float] = dict(meta.get("temperatures", {}))
        self.adapter_id: str | None = None
        self._base_llm = model.llm
        self._peft = None  # the PEFT wrapper, once an adapter was loaded
        self._adapter_name: str | None = None  # the loaded adapter's name in the wrapper
        self._adapter_task: str | None = None  # the task it answers (None: every question)
        self.adapter_label_set: str | None = None  # the store's label set it was trained on
        self._live: str | None = None  # which adapter the wrapper runs now (None: the base)
        self._class_text: dict[tuple[str, ...], torch.Tensor] = {}
        self._router: Router | None = None  # made on the first question (vitatouch.routing)
        self._head_caches: dict = {}  # (LLM state, head ids) -> its cache (see _head_cache)
        self.heads: HeadSet | None = None  # the active adapter's few-shot heads and fusion
        # What the checkpoint and the active adapter were fitted on (vitatouch.familiarity).
        self.model_familiarity: Familiarity | None = None
        self.adapter_familiarity: Familiarity | None = None
        self.fusion: dict[str, dict[str, float]] = dict(meta.get("fusion", {}))
        #: The station's sensor onboarding (:mod:`vitatouch.onboarding`): offsets of the base
        #: model's closed-set scores measured on its own sensor's captures, or None.
        self.onboarding = None
        self._press_readers: dict[str, tuple] = {}  # task: (its meta entry, PressReader or None)
        # The material descriptions the model was trained on: a description is chosen among them
        # by the model's own scores (see describe); without them it is generated freely.
        self.descriptions: list[str] = [str(d) for d in meta.get("descriptions", [])]
        # The material each description is of ("brushed aluminium"), so a material question is
        # answered with a name from a closed set (meta.json "material_names", else VitaSim's
        # catalogue where every description is one of its materials').
        self.material_names: dict[str, str] = material_names(self.descriptions, meta.get("material_names"))
        self._lock = threading.RLock()
        tok = model.tokenizer
        self.eos_id = end_of_turn_id(tok)

    @classmethod
    def load(
        cls,
        checkpoint: str | Path | None = None,
        adapter: str | Path | None = None,
        *,
        default_adapter: bool = True,
    ) -> Engine:
        """Load a checkpoint and an adapter. Without ``adapter`` the checkpoint's own default
        adapter (``meta.json``'s ``default_adapter``: the shipped starter defect taxonomy) is put
        on, hash-checked, unless ``default_adapter`` is False or ``adapter`` is ``"none"``."""
        from vitatouch.checkpoint import default_checkpoint, load_checkpoint

        folder = Path(checkpoint or default_checkpoint())
        model, meta = load_checkpoint(folder)
        engine = cls(model, meta, revision=checkpoint_revision(meta, folder))
        engine.model_familiarity = Familiarity.load(folder, meta.get("familiarity"))
        if adapter and str(adapter) != "none":
            engine.set_adapter(adapter)
        elif adapter is None and default_adapter and meta.get("default_adapter"):
            info = meta["default_adapter"]
            engine.set_adapter(folder / info["path"], adapter_id=info.get("id"), sha256=info.get("sha256"))
        return engine

    @property
    def version(self) -> dict:
        return {"checkpoint": self.revision, "adapter": self.adapter_id}

    # -- adapters ---------------------------------------------------------------------------

    def set_adapter(
        self, path: str | Path | None, *, adapter_id: str | None = None, sha256: str | None = None
    ) -> None:
        """Put a PEFT LoRA adapter on the LLM, or take it off with ``None``, without reloading
        the base model.

        Adapters are loaded into one PEFT wrapper around the frozen base and switched by name;
        with none active the adapter layers are disabled, so the base model answers exactly as
        before. An adapter may carry its closed-set task (``vitatouch_task.json``: task, classes,
        temperature). ``sha256``: the expected hash of the adapter folder
        (:func:`vitatouch.checkpoint.folder_sha256`, as the store records it); a mismatch is
        refused.
        """
        import json

        with self._lock:
            if path is None:
                if self._peft is not None:
                    self._peft.base_model.disable_adapter_layers()
                self.adapter_id = self._adapter_name = self._adapter_task = self._live = None
                self.adapter_label_set = None
                self.heads = None
                self.adapter_familiarity = None
                self.tasks = dict(self.meta.get("tasks", {}))
                self.temperatures = dict(self.meta.get("temperatures", {}))
                self.fusion = dict(self.meta.get("fusion", {}))
                return
            path = Path(path)
            weights = path / "adapter_model.safetensors"
            if not (path / "adapter_config.json").is_file():
                raise VitaTouchError(f"{path} is not a PEFT adapter folder (no adapter_config.json)")
            if not weights.is_file():
                raise VitaTouchError(f"{path}: adapters load only from adapter_model.safetensors")
            from vitatouch.checkpoint import folder_sha256

            digest = folder_sha256(path)
            if sha256 is not None:
                if digest != sha256:
                    raise VitaTouchError(
                        f"adapter {path} does not match its recorded hash "
                        "(changed since it was trained); refusing to load it"
                    )
            info = {}
            if (path / "vitatouch_task.json").is_file():
                try:
                    info = json.loads((path / "vitatouch_task.json").read_text())
                    info["classes"] = [str(c) for c in info["classes"]]
                except (OSError, ValueError, KeyError, TypeError) as exc:
                    raise VitaTouchError(f"{path}/vitatouch_task.json is unreadable ({exc})") from None
            heads = HeadSet.load(path, info["fusion"]) if info.get("fusion") else None
            known = Familiarity.load(path, info.get("familiarity"), source="adapter")
            # Named by content: the same folder rewritten is a new adapter, never stale weights.
            name = "a" + digest[:16]
            try:
                if self._peft is None:
                    from peft import PeftModel

                    self._peft = PeftModel.from_pretrained(
                        self._base_llm, str(path), adapter_name=name, is_trainable=False
                    )
                elif name not in self._peft.peft_config:
                    self._peft.load_adapter(str(path), adapter_name=name, is_trainable=False)
                self._peft.set_adapter(name)
                self._peft.base_model.enable_adapter_layers()
            except VitaTouchError:
                raise
            except Exception as exc:  # peft raises many types for a bad folder
                raise VitaTouchError(f"cannot load adapter {path}: {exc}") from None
            # Keep a few adapters loaded for quick roll-back; drop the oldest beyond that.
            for old in [n for n in self._peft.peft_config if n != name][:-3]:
                self._peft.delete_adapter(old)
            self._peft.eval()
            self.model.llm = self._peft
            self.adapter_id = adapter_id or path.name
            self._adapter_name = self._live = name
            self._adapter_task = str(info["task"]) if info else None
            self.adapter_label_set = str(info["label_set"]) if info.get("label_set") else None
            self.heads = heads
            self.adapter_familiarity = known
            self.tasks = dict(self.meta.get("tasks", {}))
            self.temperatures = dict(self.meta.get("temperatures", {}))
            self.fusion = dict(self.meta.get("fusion", {}))
            if info:
                task = str(info["task"])
                self.tasks[task] = info["classes"]
                self.fusion.pop(task, None)  # the base model's fusion does not hold for the adapter
                if info.get("temperature"):
                    self.temperatures[task] = float(info["temperature"])

    @property
    def adapter_task(self) -> str | None:
        """The task the active adapter answers (None: no adapter, or one for every question)."""
        return self._adapter_task

    def _select(self, task: str | None) -> str | None:
        """Run the LLM as the given task needs (under the lock): the adapter for its task (or for
        everything when it names none), the base model otherwise. Returns the state's key."""
        want = self._adapter_name
        if want is not None and self._adapter_task is not None and task != self._adapter_task:
            want = None
        if want != self._live and self._peft is not None:
            if want is None:
                self._peft.base_model.disable_adapter_layers()
            else:
                self._peft.set_adapter(want)
                self._peft.base_model.enable_adapter_layers()
            self._live = want
        return want

    def _cache(self, ctx: PairContext, task: str | None):
        """The pair's LLM cache for the state ``task`` needs, computed once per state."""
        key = self._select(task)
        if key not in ctx.caches:
            m = self.model
            cache = copy.deepcopy(self._head_cache(key, ctx.head))
            attn = torch.ones(1, len(ctx.head) + ctx.prefix.shape[1], dtype=torch.long)
            out = m.llm(
                inputs_embeds=ctx.prefix, attention_mask=attn, cache=cache, use_cache=True, logits_to_keep=1
            )
            ctx.caches[key] = out.cache
        return ctx.caches[key]

    @torch.no_grad()
    def _head_cache(self, key: str | None, head: list[int]):
        """The LLM's cache over the chat's head alone (the system text and the turn's start, 41
        of a pair's 105 positions), once per LLM state: every pair's cache starts from a copy,
        as a causal model's start never sees what follows it. States are named by content
        (an adapter by its weights' hash), so an entry never goes stale."""
        k = (key, tuple(head))
        if k not in self._head_caches:
            if len(self._head_caches) >= 8:
                self._head_caches.pop(next(iter(self._head_caches)))
            m = self.model
            attn = torch.ones(1, len(head), dtype=torch.long)
            out = m.llm(input_ids=torch.tensor([head]), attention_mask=attn, use_cache=True, logits_to_keep=1)
            self._head_caches[k] = out.cache
        return self._head_caches[k]

    # -- encoding ---------------------------------------------------------------------------

    @torch.no_grad()
    def encode(
        self,
        rgb: np.ndarray | None,
        tactile: np.ndarray | None,
        *,
        background: np.ndarray | None = None,
        task: str | None = None,
        clip=None,
    ) -> PairContext:
        """Encode a pair (either image may be ``None``, not both); the LLM's cache is built for
        the state ``task`` needs (others are built when a question needs them).

        ``background``: the tactile sensor's frame with nothing pressed; a model that reads
        touch as a difference (:meth:`VitaTouch.tactile_input`) estimates it when it is missing.
        ``clip``: the press (:class:`vitatouch.tactile.clip.Clip`) the tactile frame is the
        deepest frame of (``tactile`` may then be ``None``): a model trained on clips reads its
        frames (:meth:`VitaTouch.tactile_clip_input`), a single-frame model its deepest frame.
        The clip is encoded once, here, for every question about the pair.
        """
        if clip is not None and tactile is None:
            tactile = clip.contact
        if clip is not None and background is None:  # a press that starts at rest is its own
            from vitatouch.tactile.clip import rest_frame

            background = rest_frame(clip)
        if rgb is None and tactile is None:
            raise VitaTouchError("give an RGB image, a tactile image, or both")
        if background is not None and tactile is None:
            raise VitaTouchError("a tactile background needs its tactile image")
        t0 = time.perf_counter()
        m, cfg = self.model, self.model.cfg
        with self._lock:
            tok_v = m.vision_tokens(to_tensor([rgb], cfg.vision.image_size)) if rgb is not None else None
            q_t, tok_t = (
                m.encode_touches([(tactile, background, clip)]) if tactile is not None else (None, None)
            )
            q_v = m.encode_vision(tokens=tok_v) if tok_v is not None else None
            prefix, mask = m.prefix(Encoded(q_v, q_t))
            keep = mask[0].bool()
            prefix, mask = prefix[:, keep], mask[:, keep]  # an absent modality is left out
            parts = {
                name: m.shared_embedding(q, name)[0]
                for q, name in ((q_v, "vision"), (q_t, "tactile"))
                if q is not None
            }
            z = torch.nn.functional.normalize(sum(parts.values()), dim=-1)
            mods = tuple(n for n, x in (("vision", q_v), ("tactile", q_t)) if x is not None)
            ctx = self.context(prefix[0], mods, z, task=task)
            ctx.modality_embeddings = parts
            # The heads' features: pooling what was encoded costs nothing; the raw tactile frame
            # and its difference at the frame's shape through the frozen encoder are computed
            # when a head first reads them (whichever adapter is active by then), from the
            # frame and background kept here.
            ctx.features = pair_features(
                m, tok_v, tok_t, None, z[None], own_shared={n: e[None] for n, e in parts.items()}
            )[0]
            if tactile is not None:  # the imprint, measured on the frame (cheap: no encoder)
                ctx.features.update(imprint_features(tactile, background, clip))
            ctx.raw_tactile, ctx.tactile_background = tactile, background
            ctx.press = press_features(clip) if q_t is not None else None
        ctx.encode_ms = (time.perf_counter() - t0) * 1000
        return ctx

    @torch.no_grad()
    def context(
        self,
        prefix: torch.Tensor,
        modalities: Sequence[str],
        embedding: torch.Tensor | None = None,
        *,
        task: str | None = None,
    ) -> PairContext:
        """A pair's context from its prefix (P, d_llm), already encoded (adaptation encodes its
        examples once and evaluates from the prefixes)."""
        t0 = time.perf_counter()
        m = self.model
        with self._lock:
            prefix = (prefix[None] if prefix.dim() == 2 else prefix).to(m.llm_dtype)
            chat = tokenize_chat(m.tokenizer, m.cfg.llm.system_prompt, [("?", None)])
            ctx = PairContext(
                tuple(modalities),
                prefix,
                torch.ones(prefix.shape[:2], dtype=torch.long),
                chat.head,
                None,
                0.0,
                embedding,
            )
            ctx.cache = self._cache(ctx, task)
        ctx.encode_ms = (time.perf_counter() - t0) * 1000
        return ctx

    def _continuation(self, ctx: PairContext, history: Sequence[tuple[str, str]], question: str) -> list[int]:
        chat: ChatTokens = tokenize_chat(
            self.model.tokenizer, self.model.cfg.llm.system_prompt, [*history, (question, None)]
        )
        ids: list[int] = []
        for seg, _ in chat.segments:
            ids.extend(seg)
        limit = self.model.cfg.llm.max_length - len(ctx.head) - ctx.prefix.shape[1] - 48
        if len(ids) > limit:  # keep the latest turns: drop the oldest text, never the prefix
            ids = ids[-limit:]
        return ids

    def _run(self, ctx: PairContext, ids: list[int], task: str | None = None):
        """LLM over the continuation after a copy of the pair's cache: (last logits, cache)."""
        cache = copy.deepcopy(self._cache(ctx, task))
        past = len(ctx.head) + ctx.prefix.shape[1]
        tok = torch.tensor([ids])
        attn = torch.ones(1, past + len(ids), dtype=torch.long)
        out = self.model.llm(
            input_ids=tok, attention_mask=attn, cache=cache, use_cache=True, logits_to_keep=1
        )
        return out.logits[0, -1], out.cache, past + len(ids)

    @torch.no_grad()
    def score(
        self,
        ctx: PairContext,
        question: str,
        candidates: Sequence[str],
        history: Sequence[tuple[str, str]] = (),
        *,
        exact: bool = False,
        task: str | None = None,
    ) -> torch.Tensor:
        """Log-probability of each candidate answer.

        With ``exact`` (or when two candidates start with the same token) it is the probability
        of all the candidate's tokens and its end of turn; otherwise of its first token, which
        already decides between candidates that start differently and saves a forward pass
        (most of a closed-set answer's latency on a CPU).
        """
        tok = self.model.tokenizer
        with self._lock:
            key = (self._select(task), _bounded(question), tuple(candidates), bool(exact), tuple(history))
            if key in ctx.scores:
                return ctx.scores[key].clone()
            logits, cache, length = self._run(ctx, self._continuation(ctx, history, _bounded(question)), task)
            first = torch.log_softmax(logits.float(), dim=-1)
            cands = scored_tokens(tok, candidates, self.eos_id, exact=exact)
            scores = torch.tensor([float(first[c[0]]) for c in cands])
            rest = [c[1:] for c in cands]
            longest = max(len(r) for r in rest)
            if longest:
                # Feed c[0..n-1] to score c[1..n], all candidates in one batch over copies of
                # the cache; right padding comes after every real token, so it changes nothing.
                k = len(cands)
                cache.batch_repeat_interleave(k)
                inp = torch.full((k, longest), self.eos_id, dtype=torch.long)
                for i, c in enumerate(cands):
                    if len(c) > 1:
                        inp[i, : len(c) - 1] = torch.tensor(c[:-1])
                attn = torch.ones(k, length + longest, dtype=torch.long)
                out = self.model.llm(input_ids=inp, attention_mask=attn, cache=cache)
                logp = torch.log_softmax(out.logits.float(), dim=-1)  # (k, longest, V)
                for i, r in enumerate(rest):
                    for j, t in enumerate(r):
                        scores[i] += logp[i, j, t]
            ctx.scores[key] = scores.clone()
        return scores

    def _generate_ids(
        self,
        ctx: PairContext,
        ids: list[int],
        max_new_tokens: int,
        streamer=None,
        no_repeat: bool = False,
        task: str | None = None,
    ) -> list[int]:
        m = self.model
        cache = copy.deepcopy(self._cache(ctx, task))
        # generate() is given the whole sequence as embeddings with the cache over its start.
        embeds = torch.cat(
            [m.embed_ids(torch.tensor([ctx.head])), ctx.prefix, m.embed_ids(torch.tensor([ids]))], dim=1
        )
        attn = torch.ones(1, embeds.shape[1], dtype=torch.long)
        out = m.llm.generate(
            inputs_embeds=embeds,
            attention_mask=attn,
            cache=cache,
            max_new_tokens=max_new_tokens,
            do_sample=False,
            eos_token_id=self.eos_id,
            pad_token_id=m.tokenizer.pad_token_id,
            streamer=streamer,
            no_repeat_ngram_size=2 if no_repeat else 0,
        )
        new = out[0].tolist()  # transformers 5: only the new tokens when given inputs_embeds
        if self.eos_id in new:
            new = new[: new.index(self.eos_id)]
        return new

    @torch.no_grad()
    def generate(
        self,
        ctx: PairContext,
        question: str,
        history: Sequence[tuple[str, str]] = (),
        max_new_tokens: int = 32,
        no_repeat: bool = False,
        task: str | None = None,
    ) -> str:
        """Greedy answer. ``no_repeat`` blocks repeated bigrams (descriptor lists never repeat a
        word; a small LLM otherwise loops on its likeliest one)."""
        with self._lock:
            ids = self._generate_ids(
                ctx,
                self._continuation(ctx, history, _bounded(question)),
                max_new_tokens,
                no_repeat=no_repeat,
                task=task if task is not None else self.route(question),
            )
        return self.model.tokenizer.decode(ids, skip_special_tokens=True).strip()

    @torch.no_grad()
    def generate_many(
        self,
        items: Sequence[tuple[PairContext, str]],
        max_new_tokens: int = 24,
        batch_size: int = 16,
        no_repeat: bool = False,
        task: str | None = None,
    ) -> list[str]:
        """Greedy answers to many (pair, question) items, generated in left-padded batches (on a
        CPU one decoding step of 16 sequences costs little more than one of a single sequence)."""
        from vitatouch.model import build_inputs

        m = self.model
        out: list[str | None] = [None] * len(items)
        groups: dict[int, list[int]] = {}
        for i, (ctx, _) in enumerate(items):
            groups.setdefault(ctx.prefix.shape[1], []).append(i)
        with self._lock:
            self._select(task)
            for idx in groups.values():
                for start in range(0, len(idx), batch_size):
                    chunk = idx[start : start + batch_size]
                    chats = [
                        tokenize_chat(m.tokenizer, m.cfg.llm.system_prompt, [(_bounded(items[i][1]), None)])
                        for i in chunk
                    ]
                    prefix = torch.cat([items[i][0].prefix for i in chunk])
                    pmask = torch.cat([items[i][0].prefix_mask for i in chunk])
                    embeds, attn, _ = build_inputs(
                        prefix, pmask, chats, m.llm.get_input_embeddings(), padding_side="left"
                    )
                    gen = m.llm.generate(
                        inputs_embeds=embeds,
                        attention_mask=attn,
                        max_new_tokens=max_new_tokens,
                        do_sample=False,
                        no_repeat_ngram_size=2 if no_repeat else 0,
                        eos_token_id=self.eos_id,
                        pad_token_id=m.tokenizer.pad_token_id,
                    )
                    for i, row in zip(chunk, gen.tolist(), strict=True):
                        if self.eos_id in row:
                            row = row[: row.index(self.eos_id)]
                        out[i] = m.tokenizer.decode(row, skip_special_tokens=True).strip()
        return [o or "" for o in out]

    def stream(
        self,
        ctx: PairContext,
        question: str,
        history: Sequence[tuple[str, str]] = (),
        max_new_tokens: int = 64,
        task: str | None = None,
    ) -> Iterator[str]:
        """Yield the answer's text as it is generated (for the chat)."""
        from transformers import TextIteratorStreamer

        streamer = TextIteratorStreamer(self.model.tokenizer, skip_prompt=False, skip_special_tokens=True)
        ids = self._continuation(ctx, history, _bounded(question))
        task = task if task is not None else self.route(question)
        errors: list[BaseException] = []

        def work() -> None:
            try:
                with torch.no_grad(), self._lock:
                    self._generate_ids(ctx, ids, max_new_tokens, streamer, task=task)
            except BaseException as exc:  # surfaced to the caller below
                errors.append(exc)
                streamer.end()

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        yield from streamer
        thread.join()
        if errors:
            raise errors[0]

    def confidence(self, task: str, scores: torch.Tensor) -> torch.Tensor:
        t = float(self.temperatures.get(task, 1.0))
        return torch.softmax(scores / t, dim=0)

    @torch.no_grad()
    def _class_embeddings(self, classes: Sequence[str]) -> torch.Tensor:
        """The classes' text embeddings in the shared space (C, d), computed once per class set."""
        key = tuple(classes)
        cached = self._class_text.get(key)
        if cached is None:
            m = self.model
            enc = m.text_tokenizer(
                list(classes), padding=True, truncation=True, max_length=32, return_tensors="pt"
            )
            cached = m.text_embedding(m.text_states(enc.input_ids, enc.attention_mask))
            self._class_text[key] = cached
        return cached

    @torch.no_grad()
    def alignment(self, ctx: PairContext, classes: Sequence[str]) -> torch.Tensor:
        """Stage-1 scores of each class: cosine of the pair's shared-space embedding with the
        class's text embedding, times the learned inverse temperature."""
        return self.model.logit_scale.exp().clamp(max=100.0) * (
            self._class_embeddings(classes) @ ctx.embedding
        )

    @torch.no_grad()
    def alignment_by_modality(self, ctx: PairContext, classes: Sequence[str]) -> dict[str, torch.Tensor]:
        """:meth:`alignment` for each present modality's own embedding (vision, tactile)."""
        text = self._class_embeddings(classes)
        scale = self.model.logit_scale.exp().clamp(max=100.0)
        return {name: scale * (text @ z) for name, z in ctx.modality_embeddings.items()}

    def fused_alignment(self, ctx: PairContext, classes: Sequence[str], fusion: dict) -> torch.Tensor:
        """The alignment part of a fusion's logits: ``align`` x the pooled pair's scores, or
        (a fusion fitted per modality) ``vision`` and ``tactile`` x each present modality's own,
        so a weak modality weighs what validation says it is worth."""
        if "align" in fusion or not ctx.modality_embeddings:
            weight = fusion.get("align", 0.5 * (fusion.get("vision", 0.0) + fusion.get("tactile", 0.0)))
            return weight * self.alignment(ctx, classes)
        parts = self.alignment_by_modality(ctx, classes)
        return sum(fusion.get(name, 0.0) * score for name, score in parts.items())

    def class_scores(
        self,
        ctx: PairContext,
        task: str,
        question: str,
        classes: Sequence[str],
        history: Sequence[tuple[str, str]] = (),
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Calibrated class probabilities and the LLM's raw scores.

        Where the checkpoint has a fusion for the task (fitted on validation data), the logits are
        ``w_llm * LLM log-probability + w_align * alignment``: two of the model's own scores of
        each candidate, the LLM's and stage 1's; otherwise the LLM's scores over a temperature.
        """
        raw = self.score(ctx, question, classes, history, task=task)
        heads = self.heads
        if heads is not None and task == self._adapter_task and list(classes) == heads.classes:
            self._complete_features(ctx, heads.needs())
            logits = heads.logits(raw, ctx.features, ctx.modalities)  # the adapter's fusion
            if logits is not None:
                return torch.softmax(logits, dim=0), raw
        fusion = self.fusion.get(task)
        press, key = self.press_scores(ctx, task, classes), task
        if press is not None:
            # The pair's press recorded its force: the weights fitted with the press reader.
            fusion, key = fusion["press"], f"{task}{PRESS_KEY}"
        if fusion and len(ctx.modality_embeddings) == 1:
            # One image: the weights fitted for one image, where calibration fitted them.
            fusion = fusion.get("alone", {}).get(next(iter(ctx.modality_embeddings)), fusion)
        if fusion and ctx.embedding is not None:
            logits = fusion["llm"] * raw + self.fused_alignment(ctx, classes, fusion)
            if press is not None:
                logits = logits + fusion.get("press", 0.0) * press
            if float(logits.max() - logits.min()) > 0:  # weights of 0 for all it has: no score
                # The confidence recalibrated on parts no training or selection saw, where the
                # checkpoint has it (meta.json "calibration"): the label stays, the share moves.
                calibration = self.meta.get("calibration", {})
                probs = recalibrated(logits, calibration.get(key, calibration.get(task)))
                return self._onboarded(task, classes, probs), raw
        return self._onboarded(task, classes, self.confidence(task, raw)), raw

    def _onboarded(self, task: str, classes: Sequence[str], probs: torch.Tensor) -> torch.Tensor:
        """The base model's probabilities with the sensor's onboarding offsets, where the
        station has onboarded its sensor for this model (:mod:`vitatouch.onboarding`)."""
        ob = self.onboarding
        if ob is None or ob.checkpoint != self.revision:  # fitted on this revision's answers only
            return probs
        return ob.adjust(task, classes, probs)

    def press_scores(self, ctx: PairContext, task: str, classes: Sequence[str]) -> torch.Tensor | None:
        """The press reader's log-probabilities of ``classes`` for this pair
        (:mod:`vitatouch.press`), or None where the fusion has no reader for the task or the
        pair none to read (no touch, or a clip without forces)."""
        info = (self.fusion.get(task) or {}).get("press")
        if not info or ctx.press is None or "tactile" not in ctx.modality_embeddings:
            return None
        cached = self._press_readers.get(task)
        if cached is None or cached[0] is not info:
            cached = (info, PressReader.from_dict(task, info))
            self._press_readers[task] = cached
        reader = cached[1]
        if reader is None or reader.classes != list(classes):
            return None
        return reader.log_probs(ctx.modality_embeddings["tactile"], ctx.press)

    @torch.no_grad()
    def _complete_features(self, ctx: PairContext, needed: set[str]) -> None:
        """Compute a feature the heads read that the pair's encoding left out (the raw tactile
        frame, or its difference at the frame's own shape, through the frozen encoder), once
        per pair."""
        if ctx.raw_tactile is None:
            return
        if "tactile_raw" in needed and "tactile_raw" not in ctx.features:
            pixels = to_tensor([ctx.raw_tactile], self.model.cfg.vision.image_size)
            with self._lock:
                ctx.features["tactile_raw"] = pool_tokens(self.model.vision_tokens(pixels))[0]
        if "tactile_frame" in needed and "tactile_frame" not in ctx.features:
            pixels = touch_frame_pixels(self.model, ctx.raw_tactile, ctx.tactile_background)
            with self._lock:  # the image work above is outside it; the encoder pass is not
                ctx.features["tactile_frame"] = encode_frame_pixels(self.model, [pixels])[0]

    def familiarity(self, ctx: PairContext, task: str | None = None) -> dict | None:
        """How like what answers ``task`` learnt the pair is: the checkpoint's references, and
        the active adapter's where it answers the task (see :func:`vitatouch.familiarity.judge`)."""
        adapter = self.adapter_familiarity if self.version_for(task or "")["adapter"] else None
        key = (id(self.model_familiarity), self._adapter_name if adapter is not None else None)
        if key not in ctx.familiarity:
            ctx.familiarity[key] = judge(ctx.features, ctx.modalities, self.model_familiarity, adapter)
        return ctx.familiarity[key]

    def fusion_covers(self, ctx: PairContext) -> bool:
        """Whether the active adapter's fused score (if it has one) covers this pair; an adapter
        without heads covers every pair its LLM does."""
        heads = self.heads  # once: an adapter swapped meanwhile does not change it halfway
        if heads is None or not heads.used:
            return True
        self._complete_features(ctx, heads.needs())
        return heads.covers(ctx.modalities, ctx.features)

    def classes_of(self, task: str) -> list[str] | None:
        """The closed set a ``task`` answer is one of (None: free text): a closed-set task's
        classes; for "material", the names of the materials the model knows."""
        if task in self.tasks:
            return list(self.tasks[task])
        if task == "material" and self.material_names:
            return sorted(set(self.material_names.values()))
        return None

    def describes(self, task: str) -> bool:
        """Whether a question of ``task`` gets a whole scored answer (a closed-set label or a
        chosen description) rather than streamed generation."""
        return task in self.tasks or (task == "material" and bool(self.descriptions))

    @torch.no_grad()
    def describe(
        self,
        ctx: PairContext,
        question: str,
        history: Sequence[tuple[str, str]] = (),
        *,
        shortlist: int = DESCRIPTION_SHORTLIST,
    ) -> tuple[str, dict[str, float]]:
        """The pair's material description, chosen among the trained descriptions.

        Stage 1's shared space ranks every description against the pair (one matrix product);
        the LLM then scores the ``shortlist`` best as answers to the question (each the mean
        log-probability of its tokens, in one batch over the pair's cache); the two scores are
        fused as the closed-set tasks fuse them (weights fitted on validation pairs). Returns
        the description and the fused probabilities of the shortlist. Where the fitted LLM weight
        is negligible (calibration sets it to 0 unless the LLM turns significantly more validation
        choices right than wrong, which it does not for the shipped default) the LLM is not run.
        """
        with self._lock:
            fitted = self.fusion.get("material")
            align = self.description_alignment(ctx, fitted)
            top = torch.topk(align, min(shortlist, len(align))).indices.tolist()
            cands = [self.descriptions[i] for i in top]
            fusion = fitted or {"llm": 1.0}  # unfitted: the shared space shortlists, the LLM picks
            logits = align[top] if fitted else torch.zeros(len(top))
            if fusion["llm"] >= 1e-3:  # a weight fitted to ~0 says the LLM's scores do not help
                logits = logits + fusion["llm"] * self.description_scores(ctx, question, cands, history)
            probs = torch.softmax(logits, dim=0)
        best = int(torch.argmax(probs))
        return cands[best], {c: float(p) for c, p in zip(cands, probs, strict=True)}

    def description_alignment(self, ctx: PairContext, fusion: dict | None = None) -> torch.Tensor:
        """Shared-space score of every trained description for the pair (zeros without one),
        weighted as ``fusion`` says (unweighted without one)."""
        if ctx.embedding is None:
            return torch.zeros(len(self.descriptions))
        scores = self.fused_alignment(ctx, self.descriptions, fusion or {"align": 1.0})
        if float(scores.max() - scores.min()) == 0:  # weight 0 for the one image it has
            scores = self.alignment(ctx, self.descriptions)
        return scores

    def description_scores(
        self,
        ctx: PairContext,
        question: str,
        candidates: Sequence[str],
        history: Sequence[tuple[str, str]] = (),
    ) -> torch.Tensor:
        """The LLM's mean log-probability per token of each candidate description: a sum would
        favour the descriptions that tokenise short."""
        llm = self.score(ctx, question, candidates, history, exact=True, task="material")
        return llm / torch.tensor([self._answer_length(c) for c in candidates], dtype=llm.dtype)

    def _answer_length(self, text: str) -> int:
        """Tokens the LLM scores for an answer: its own and the end of turn."""
        return len(self.model.tokenizer(text, add_special_tokens=False).input_ids) + 1

    def ask(
        self,
        ctx: PairContext,
        question: str,
        history: Sequence[tuple[str, str]] = (),
        task: str | None = None,
        max_new_tokens: int = 32,
    ) -> Answer:
        """Answer one question about an encoded pair. ``history`` (earlier turns) conditions
        free-text answers; a closed-set label and a chosen description are scored on the
        question alone, so they do not depend on what was asked before."""
        with self._lock:  # one consistent model state (adapter, tasks, version) per answer
            return self._ask(ctx, question, history, task, max_new_tokens)

    @property
    def routed_tasks(self) -> list[str]:
        """The tasks a question can be routed to: the closed-set ones (an adapter's included)
        and the description."""
        return [*self.tasks, "material"]

    def route(self, question: str) -> str:
        """The task a question asks about, as this engine answers it."""
        return self.routing(question).task

    def routing(self, question: str, *, cached: bool = True) -> Routing:
        """How this engine reads a question: by meaning (:mod:`vitatouch.routing`) where the
        model's text encoder is MiniLM, by keywords otherwise (a random test encoder)."""
        tasks = self.routed_tasks
        if self.model.cfg.text.kind == "minilm":
            if self._router is None:
                self._router = Router(self.model.text_tokenizer, self.model.text_encoder)
            routing = self._router.route(_bounded(question), tasks, cached=cached)
        else:
            # By keywords, the sorter's words too: "pass or fail?" asks for its decision.
            sort = "defect" in tasks and "sort" in keyword_hits(question, tasks)
            routing = (
                Routing("defect", 1.0, 1.0, True, "sort")
                if sort
                else Routing(route_task(question, tasks), 1.0, 1.0, True)
            )
        custom = self._adapter_task
        if routing.task == "other" and custom is not None and custom not in TASKS:
            # An adapter for a label set chat has no phrasings for answers questions naming it.
            if custom.replace("_", " ").lower() in question.lower():
                return Routing(custom, 1.0, 1.0, True)
        return routing

    def _ask(self, ctx, question, history, task, max_new_tokens) -> Answer:
        t0 = time.perf_counter()
        question = _bounded(question)
        routing = None
        if not task:
            routing = self.routing(question)
            task = routing.task
        label = confidence = None
        scores: dict[str, float] = {}
        # A closed-set label and a chosen description are properties of the pair, scored on the
        # question alone (as their confidences were calibrated): the same question gets the
        # same label first or fifth in a chat, and agrees with the station's verdict. Free
        # text follows the conversation.
        known = self.familiarity(ctx, task)
        version = self.version_for(task)
        if task in self.tasks:
            classes = self.tasks[task]
            probs, _ = self.class_scores(ctx, task, SCORED_AS.get(task, question), classes)
            if self.press_scores(ctx, task, classes) is not None:
                version["press"] = True  # read with the force the rig recorded as it pressed
            # An input the calibration never covered does not get its confidence.
            probs = temper(probs, known)
            best = int(torch.argmax(probs))
            label, confidence = classes[best], float(probs[best])
            scores = {c: float(p) for c, p in zip(classes, probs, strict=True)}
            answer = label
        elif task == "material" and self.descriptions:
            answer, scores = self.describe(ctx, question)
            name = self.material_names.get(answer)
            if name is not None:  # named, from the closed set of the materials it knows
                names = [self.material_names.get(d, d) for d in scores]
                probs = temper(torch.tensor(list(scores.values())), known)  # as closed sets are
                scores = {n: float(p) for n, p in zip(names, probs, strict=True)}
                label, confidence = name, scores[name]
                answer = f"{name[:1].upper()}{name[1:]}: {answer}"
        else:
            answer = self.generate(
                ctx, question, history, max_new_tokens, no_repeat=task == "material", task=task
            )
        ms = (time.perf_counter() - t0) * 1000
        return Answer(
            answer,
            task,
            label,
            confidence,
            ms,
            version,
            scores,
            known,
            routing.to_dict() if routing is not None else None,
        )

    def version_for(self, task: str) -> dict:
        """The version that answers a task: a task adapter is named only on its own task."""
        used = self._adapter_name is not None and self._adapter_task in (None, task)
        return {"checkpoint": self.revision, "adapter": self.adapter_id if used else None}
