"""The VitaTouch model: two perception encoders, a dual Q-Former, projections, a frozen LLM.

Pure ``nn.Module`` code: losses live in :mod:`vitatouch.losses`, the loop in
:mod:`vitatouch.train`. Every path (training, evaluation, inference) encodes a modality through
:meth:`VitaTouch.encode_vision` / :meth:`VitaTouch.encode_tactile` and builds the LLM's input
through :func:`build_inputs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vitatouch.config import QFormerConfig, VitaTouchConfig
from vitatouch.encoders import ImageEncoder, load_text_encoder
from vitatouch.llm import load_llm, load_tokenizer
from vitatouch.tactile.clip import MAX_POSITIONS
from vitatouch.tactile.difference import difference_image

IGNORE_INDEX = -100
PREFIX_SENTINEL = "\x00vitatouch-prefix\x00"


class QFormer(nn.Module):
    """Learnable queries that read a modality's tokens through a ``Blip2QFormerModel``."""

    def __init__(self, cfg: QFormerConfig, encoder_dim: int) -> None:
        super().__init__()
        from transformers import Blip2QFormerConfig, Blip2QFormerModel

        self.query_tokens = nn.Parameter(torch.randn(1, cfg.num_queries, cfg.hidden_size) * 0.02)
        self.model = Blip2QFormerModel(
            Blip2QFormerConfig(
                hidden_size=cfg.hidden_size,
                num_hidden_layers=cfg.num_layers,
                num_attention_heads=cfg.num_heads,
                intermediate_size=cfg.intermediate_size,
                cross_attention_frequency=cfg.cross_attention_frequency,
                encoder_hidden_size=encoder_dim,  # derived from the encoder, as Blip2Config does
                hidden_dropout_prob=cfg.dropout,
                attention_probs_dropout_prob=cfg.dropout,
                use_qformer_text_input=False,
            )
        )

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, L, d_enc) perception tokens (``mask`` (B, L): which are real) -> (B, L_q, d_q)."""
        queries = self.query_tokens.expand(tokens.shape[0], -1, -1)
        return self.model(
            query_embeds=queries,
            encoder_hidden_states=tokens,
            encoder_attention_mask=None if mask is None else mask.long(),
        ).last_hidden_state

    @torch.no_grad()
    def seed_from_bert(self, bert: nn.Module) -> int:
        """Copy self-attention and feed-forward weights from a BERT's first layers (BLIP-2's
        initialisation); cross-attention stays random. Returns the number of layers seeded."""
        ours = self.model.encoder.layer
        theirs = bert.encoder.layer
        if (
            bert.config.hidden_size != self.model.config.hidden_size
            or bert.config.intermediate_size != self.model.config.intermediate_size
        ):
            raise ValueError(
                "QFormerConfig.hidden_size/intermediate_size must match the text encoder to seed from it"
            )
        n = min(len(ours), len(theirs))
        for dst, src in zip(ours[:n], theirs[:n], strict=True):
            dst.attention.attention.load_state_dict(src.attention.self.state_dict())
            dst.attention.output.load_state_dict(src.attention.output.state_dict())
            dst.intermediate_query.load_state_dict(src.intermediate.state_dict())
            dst.output_query.load_state_dict(src.output.state_dict())
        self.model.layernorm.load_state_dict(bert.embeddings.LayerNorm.state_dict())
        return n


class MatchHead(nn.Module):
    """Perceptual-text matching: does this text describe this perception? -> one logit.

    The text's token states attend to the Q-Former's query outputs (one cross-attention block and
    a feed-forward, like the text side of BLIP-2's Q-Former in its matching pass), are pooled
    over the text's real tokens and classified. Cross-attention from the text keeps the cost at
    the text's length, which matters on a CPU.
    """

    def __init__(self, query_dim: int, text_dim: int, heads: int) -> None:
        super().__init__()
        self.text_in = nn.Linear(text_dim, query_dim)
        self.modality = nn.Embedding(2, query_dim)  # 0 vision, 1 touch
        self.attn = nn.MultiheadAttention(query_dim, heads, dropout=0.1, batch_first=True)
        self.norm1 = nn.LayerNorm(query_dim)
        self.ff = nn.Sequential(
            nn.Linear(query_dim, 2 * query_dim), nn.GELU(), nn.Linear(2 * query_dim, query_dim)
        )
        self.norm2 = nn.LayerNorm(query_dim)
        self.out = nn.Linear(query_dim, 1)

    def forward(
        self, queries: torch.Tensor, modality: int, text_states: torch.Tensor, text_mask: torch.Tensor
    ) -> torch.Tensor:
        """queries (B, L_q, d_q), text_states (B, L_t, d_text), text_mask (B, L_t) -> (B,) logits."""
        q = queries + self.modality.weight[modality]  # (B, L_q, d_q)
        t = self.text_in(text_states)  # (B, L_t, d_q)
        t = self.norm1(t + self.attn(t, q, q, need_weights=False)[0])
        t = self.norm2(t + self.ff(t))
        m = text_mask[..., None].to(t.dtype)
        pooled = (t * m).sum(dim=1) / m.sum(dim=1).clamp(min=1.0)  # (B, d_q)
        return self.out(pooled).squeeze(-1)


@dataclass
class Encoded:
    """A modality's query outputs, or ``None`` where the modality is absent."""

    vision: torch.Tensor | None  # (B, L_q, d_q)
    tactile: torch.Tensor | None  # (B, L_q, d_q)


class VitaTouch(nn.Module):
    """The VitaTouch model.

    Frozen components (loaded from PyPI packages or local folders, never saved): the vision
    encoder, the text encoder and the LLM. Trained and saved: both Q-Formers, the shared-space
    and LLM projections, the matching head, the temperature and (from stage 2 on) the tactile
    encoder. Random components of the ``test`` preset are saved too, see :meth:`saved_state`.
    """

    def __init__(self, cfg: VitaTouchConfig, *, tokenizer=None, llm=None) -> None:
        super().__init__()
        self.cfg = cfg
        # 1. Perception encoders.
        self.vision_encoder = ImageEncoder(cfg.vision)
        self.tactile_encoder = ImageEncoder(cfg.tactile)
        # A press clip's frames enter the tactile Q-Former together, each frame's tokens with the
        # embedding of its position in the press (0: the deepest frame); one frame has none.
        if cfg.tactile.frames > 1:
            self.tactile_frame_embedding = self._new_frame_embedding()
        # 2. Text encoder (stage 1) and its tokenizer.
        self.text_encoder, self.text_tokenizer = load_text_encoder(cfg.text)
        d_text = self.text_encoder.config.hidden_size
        # 3. Dual Q-Former, seeded from the text encoder like BLIP-2's from BERT.
        self.qformer_vision = QFormer(cfg.qformer_vision, self.vision_encoder.out_dim)
        self.qformer_tactile = QFormer(cfg.qformer_tactile, self.tactile_encoder.out_dim)
        for qf, qcfg in (
            (self.qformer_vision, cfg.qformer_vision),
            (self.qformer_tactile, cfg.qformer_tactile),
        ):
            if qcfg.seed_from_text_encoder:
                qf.seed_from_bert(self.text_encoder)
        dq_v, dq_t = cfg.qformer_vision.hidden_size, cfg.qformer_tactile.hidden_size
        # 4. Shared embedding space (W_p^v, W_p^t, W_t) and the matching head.
        self.proj_vision = nn.Linear(dq_v, cfg.embed_dim)
        self.proj_tactile = nn.Linear(dq_t, cfg.embed_dim)
        self.proj_text = nn.Linear(d_text, cfg.embed_dim)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / cfg.temperature)))
        if dq_v != dq_t:
            raise ValueError(
                "qformer_vision.hidden_size and qformer_tactile.hidden_size must match "
                "(the matching head reads both)"
            )
        self.match_head = MatchHead(dq_v, d_text, cfg.qformer_vision.num_heads)
        # 5. The frozen LLM and the projections into its embedding space.
        self.tokenizer = tokenizer if tokenizer is not None else load_tokenizer(cfg.llm)
        self.llm = llm if llm is not None else load_llm(cfg.llm, len(self.tokenizer))
        d_llm = self.llm.get_input_embeddings().weight.shape[1]
        self.llm_proj_vision = nn.Linear(dq_v, d_llm)
        self.llm_proj_tactile = nn.Linear(dq_t, d_llm)
        # Start the prefix at the scale of the LLM's own token embeddings: a prefix far louder
        # than any word drowns the prompt in the first steps.
        target = float(self.llm.get_input_embeddings().weight.detach().float().pow(2).mean().sqrt())
        with torch.no_grad():
            for proj, dq in ((self.llm_proj_vision, dq_v), (self.llm_proj_tactile, dq_t)):
                proj.weight.normal_(0.0, target / math.sqrt(dq))
                proj.bias.zero_()
        for module in (self.vision_encoder, self.text_encoder):
            module.eval()
            for p in module.parameters():
                p.requires_grad_(False)

    def read_clips(self, frames: int) -> None:
        """Make this one-frame model one that reads ``frames`` frames of each press clip (a
        warm start: ``vitatouch pretrain --init ONE_FRAME --tactile-frames F``). Every weight is
        kept; the frame-position embedding is new and starts at zero, so a single frame (a clip of
        one frame at position 0) is answered exactly as before, and what the press adds is learnt
        on top of what one frame already gives.

        Raises:
            ValueError: the model already reads clips, or ``frames`` is under 2.
        """
        if self.cfg.tactile.frames != 1:
            raise ValueError(
                f"the model already reads {self.cfg.tactile.frames} frames of a press; only a "
                "one-frame model grows into one that reads clips"
            )
        if frames < 2:
            raise ValueError(f"a clip model reads 2 frames or more, not {frames}")
        self.cfg = replace(self.cfg, tactile=replace(self.cfg.tactile, frames=frames))
        self.tactile_frame_embedding = self._new_frame_embedding()

    def _new_frame_embedding(self) -> nn.Parameter:
        """The embedding of a frame's position in the press, at zero (position 0, the deepest
        frame, adds nothing), in the tactile encoder's precision."""
        dtype = next(self.tactile_encoder.parameters()).dtype
        return nn.Parameter(torch.zeros(MAX_POSITIONS, self.tactile_encoder.out_dim, dtype=dtype))

    # -- what a checkpoint holds -------------------------------------------------------------

    def saved_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes a checkpoint stores: everything not loaded from frozen weights."""
        keep = [
            "qformer_vision.",
            "qformer_tactile.",
            "proj_vision.",
            "proj_tactile.",
            "proj_text.",
            "logit_scale",
            "match_head.",
            "llm_proj_vision.",
            "llm_proj_tactile.",
            "tactile_encoder.",
            "tactile_frame_embedding",
        ]
        if self.cfg.vision.kind == "tiny_cnn":
            keep.append("vision_encoder.")
        if self.cfg.text.kind == "tiny_bert":
            keep.append("text_encoder.")
        if self.cfg.llm.kind == "tiny_llama":
            keep.append("llm.")
        return tuple(keep)

    def saved_state(self) -> dict[str, torch.Tensor]:
        prefixes = self.saved_prefixes()
        return {k: v for k, v in self.state_dict().items() if k.startswith(prefixes)}

    # -- encoding: one path per modality -----------------------------------------------------

    def tactile_input(self, frame: np.ndarray, background: np.ndarray | None = None) -> np.ndarray:
        """A tactile frame (uint8 RGB) as this model's tactile encoder takes it: the frame itself,
        or its difference from the sensor's flat-gel ``background`` (estimated from the frame
        when ``None``), as ``cfg.tactile.input`` says. Every path (training, evaluation,
        inference, adaptation) prepares touch through here.

        A frame far larger than any tactile sensor gives (a phone photo uploaded by mistake, a
        36-megapixel export) is first reduced to :data:`MAX_TACTILE_SIDE` on its long side, with
        its background: the encoder reads 224 px anyway, and the difference at full size took
        seconds and gigabytes on the station's CPU."""
        if self.cfg.tactile.input == "difference":
            return self.touch_difference(frame, background)
        return _bounded_tactile(frame, background)[0]

    def touch_difference(self, frame: np.ndarray, background: np.ndarray | None = None) -> np.ndarray:
        """A tactile frame's difference from its ``background`` (estimated when ``None``), at
        the frame's own size bounded as :meth:`tactile_input` bounds it, whatever this model's
        encoder reads (the few-shot heads' ``tactile_frame`` reads it through the frozen one)."""
        frame, background = _bounded_tactile(frame, background)
        return difference_image(frame, background)

    def tactile_clip_input(
        self, clip, background: np.ndarray | None = None
    ) -> tuple[list[np.ndarray], list[int]]:
        """A press clip (:class:`vitatouch.tactile.clip.Clip`) as this model reads it: the
        frames :func:`vitatouch.tactile.clip.select_frames` picks (``cfg.tactile.frames`` of
        them; one, the deepest, for a single-frame model), each prepared as
        :meth:`tactile_input` prepares a frame, and their positions (0: the deepest frame)."""
        from vitatouch.tactile.clip import select_frames

        chosen, positions = select_frames(clip.frames, self.cfg.tactile.frames)
        return [self.tactile_input(clip.frames[i], background) for i in chosen], positions

    @torch.no_grad()
    def encode_touches(self, touches: list[tuple]) -> tuple[torch.Tensor, torch.Tensor]:
        """Touches as the tactile Q-Former reads them, in one batch: ``touches`` are
        ``(frame, background, clip)`` (background and clip may be None; the frame is the clip's
        deepest). Returns the query outputs (B, L_q, d_q) and each touch's deepest frame's
        encoder tokens (B, L, d) (what the few-shot heads and familiarity pool). A model that
        reads clips gets each clip's selected frames (a touch without a clip: its one frame),
        padded at the front to ``cfg.tactile.frames``."""
        from vitatouch.encoders import to_tensor

        size, f = self.cfg.tactile.image_size, self.cfg.tactile.frames
        if f == 1:
            tokens = self.tactile_tokens(to_tensor([self.tactile_input(t[0], t[1]) for t in touches], size))
            return self.encode_tactile(tokens=tokens), tokens
        frames, slots = [], []
        positions = torch.zeros(len(touches), f, dtype=torch.long)
        mask = torch.zeros(len(touches), f, dtype=torch.bool)
        for n, (frame, background, clip) in enumerate(touches):
            ims, pos = (
                self.tactile_clip_input(clip, background)
                if clip is not None
                else ([self.tactile_input(frame, background)], [0])
            )
            k = len(ims)
            frames += ims
            slots += [(n, f - k + j) for j in range(k)]
            positions[n, f - k :] = torch.tensor(pos)
            mask[n, f - k :] = True
        flat = self.tactile_tokens(to_tensor(frames, size))  # only the frames that are there
        tokens = flat.new_zeros(len(touches), f, *flat.shape[1:])
        for (n, j), tok in zip(slots, flat, strict=True):
            tokens[n, j] = tok
        return self.encode_tactile(tokens=tokens, positions=positions, frame_mask=mask), tokens[:, -1]

    def vision_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, L_v, d_v) frozen vision-encoder tokens."""
        with torch.no_grad():
            return self.vision_encoder(pixels)

    def tactile_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, L_t, d_t), or a clip's (B, F, 3, S, S) -> (B, F, L_t, d_t);
        gradients flow when the tactile encoder is trained."""
        if pixels.ndim == 5:
            b, f = pixels.shape[:2]
            tokens = self.tactile_encoder(pixels.flatten(0, 1))
            return tokens.view(b, f, *tokens.shape[1:])
        return self.tactile_encoder(pixels)

    def encode_vision(
        self, pixels: torch.Tensor | None = None, *, tokens: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Vision -> Q-Former query outputs (B, L_q, d_q). ``tokens`` skips the frozen encoder
        when its output is cached (training reads precomputed features)."""
        if tokens is None:
            tokens = self.vision_tokens(pixels)  # (B, 49, 1280)
        return self.qformer_vision(tokens)  # (B, 32, d_q)

    def encode_tactile(
        self,
        pixels: torch.Tensor | None = None,
        *,
        tokens: torch.Tensor | None = None,
        positions: torch.Tensor | None = None,
        frame_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Touch -> Q-Former query outputs (B, L_q, d_q).

        One frame: pixels (B, 3, S, S) or tokens (B, L, d). A press clip: pixels (B, F, 3, S, S)
        or tokens (B, F, L, d), with each frame's ``positions`` (B, F) counted back from the
        deepest frame and ``frame_mask`` (B, F) of the frames that are there (a shorter clip is
        padded); the frames' tokens, each plus its position's embedding, are read by the same
        queries in one cross-attention. One frame of a clip model is a clip of one frame at
        position 0."""
        if tokens is None:
            tokens = self.tactile_tokens(pixels)  # (B, 49, 1280) or (B, F, 49, 1280)
        mask = None
        if self.cfg.tactile.frames > 1:
            if tokens.ndim == 3:
                tokens = tokens[:, None]
                positions = torch.zeros(tokens.shape[0], 1, dtype=torch.long)
            if positions is None:
                raise ValueError("a clip's tokens need their frame positions")
            emb = self.tactile_frame_embedding[positions.clamp(0, MAX_POSITIONS - 1)]  # (B, F, d)
            tokens = tokens + emb[:, :, None, :].to(tokens.dtype)
            b, f, n = tokens.shape[:3]
            if frame_mask is not None:
                # A row with no frame at all (a pair without touch, in a batch) keeps its last
                # slot, zeros: its queries stay finite, and the caller masks them out.
                frame_mask = frame_mask.bool().clone()
                frame_mask[~frame_mask.any(dim=1), -1] = True
                mask = frame_mask[:, :, None].expand(b, f, n).reshape(b, f * n)
            tokens = tokens.reshape(b, f * n, tokens.shape[-1])
        elif tokens.ndim == 4:
            raise ValueError("this model reads one tactile frame (its config has tactile.frames = 1)")
        return self.qformer_tactile(tokens, mask)  # (B, 32, d_q)

    def shared_embedding(self, queries: torch.Tensor, modality: str) -> torch.Tensor:
        """Per-query projection into the shared space, l2-normalised (the paper's q-hat), then
        averaged over queries (z-hat) and re-normalised so inner products are cosines."""
        proj = self.proj_vision if modality == "vision" else self.proj_tactile
        q_hat = F.normalize(proj(queries), dim=-1)  # (B, L_q, d)
        return F.normalize(q_hat.mean(dim=1), dim=-1)  # (B, d)

    def text_states(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
        """Frozen text-encoder token states (B, L, d_text)."""
        with torch.no_grad():
            return self.text_encoder(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state

    def text_embedding(self, states: torch.Tensor) -> torch.Tensor:
        """The ``[CLS]`` state projected into the shared space and normalised (t-hat), (B, d)."""
        return F.normalize(self.proj_text(states[:, 0]), dim=-1)

    def prefix(self, enc: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        """Query outputs -> LLM prefix (B, 2 L_q, d_llm) and its mask (B, 2 L_q).

        An absent modality (``None``) contributes masked zeros, so batches stay rectangular; a
        per-sample absence (modality dropout) is a zero row in ``present``, see
        :meth:`prefix_with_presence`.
        """
        batch = (enc.vision if enc.vision is not None else enc.tactile).shape[0]
        ones = torch.ones(batch, dtype=torch.bool)
        return self.prefix_with_presence(
            enc, ones if enc.vision is not None else ~ones, ones if enc.tactile is not None else ~ones
        )

    def prefix_with_presence(
        self, enc: Encoded, has_vision: torch.Tensor, has_tactile: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        parts, masks = [], []
        for queries, proj, present, qcfg in (
            (enc.vision, self.llm_proj_vision, has_vision, self.cfg.qformer_vision),
            (enc.tactile, self.llm_proj_tactile, has_tactile, self.cfg.qformer_tactile),
        ):
            batch = has_vision.shape[0]
            if queries is None:
                d_llm = proj.out_features
                parts.append(proj.weight.new_zeros(batch, qcfg.num_queries, d_llm))
                masks.append(torch.zeros(batch, qcfg.num_queries, dtype=torch.long))
            else:
                parts.append(proj(queries) * present[:, None, None].to(queries.dtype))  # (B, 32, d_llm)
                masks.append(present[:, None].long().expand(-1, qcfg.num_queries))
        # The projections train in float32; the prefix enters the LLM in its own precision
        # (LLMConfig.dtype), as its token embeddings do (the cast passes gradients through).
        prefix = torch.cat(parts, dim=1).to(self.llm_dtype)
        return prefix, torch.cat(masks, dim=1).to(parts[0].device)

    @property
    def llm_dtype(self) -> torch.dtype:
        """The precision of the frozen LLM's weights (and so of the prefix it reads)."""
        return self.llm.get_input_embeddings().weight.dtype

    def embed_ids(self, ids: torch.Tensor) -> torch.Tensor:
        return self.llm.get_input_embeddings()(ids)


# -- the chat text around the prefix ----------------------------------------------------------


@dataclass
class ChatTokens:
    """A conversation tokenised around the prefix.

    ``head`` comes before the prefix (system message, start of the first user turn); ``segments``
    follow it, each ``(ids, is_target)``: user turns and template glue are not targets, the
    assistant's answers (with their end-of-turn token) are.
    """

    head: list[int]
    segments: list[tuple[list[int], bool]]

    @property
    def length(self) -> int:
        return len(self.head) + sum(len(ids) for ids, _ in self.segments)


def tokenize_chat(tokenizer, system_prompt: str, turns: list[tuple[str, str | None]]) -> ChatTokens:
    """Tokenise ``[(question, answer), ...]`` with the LLM's own chat template.

    The prefix goes at the start of the first user message. The last answer may be ``None``: the
    text then ends with the template's generation prompt. The template is rendered once per turn
    and the differences are tokenised separately, so the answer spans are exact for any template
    whose renderings of successive turns extend each other (ChatML, Llama, Vicuna do).
    """
    if not turns:
        raise ValueError("a conversation needs at least one question")
    messages = [{"role": "system", "content": system_prompt}] if system_prompt else []
    rendered: list[tuple[str, bool]] = []
    done = ""
    for i, (question, answer) in enumerate(turns):
        content = (PREFIX_SENTINEL if i == 0 else "") + question
        messages.append({"role": "user", "content": content})
        text = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        if not text.startswith(done):
            raise ValueError("the LLM's chat template does not render turns incrementally")
        rendered.append((text[len(done) :], False))
        done = text
        if answer is None:
            if i != len(turns) - 1:
                raise ValueError("only the last turn may lack an answer")
            break
        messages.append({"role": "assistant", "content": answer})
        text = tokenizer.apply_chat_template(messages, tokenize=False)
        if not text.startswith(done):
            raise ValueError("the LLM's chat template does not render turns incrementally")
        rendered.append((text[len(done) :], True))
        done = text
    first = rendered[0][0]
    head_text, after = first.split(PREFIX_SENTINEL, 1)
    rendered[0] = (after, False)

    def ids(text: str) -> list[int]:
        return tokenizer(text, add_special_tokens=False).input_ids

    return ChatTokens(head=ids(head_text), segments=[(ids(t), tgt) for t, tgt in rendered if t])


#: The long side a tactile frame is reduced to before it is read (GelSight Mini and DIGIT frames
#: are 320-640 px; a frame below this is read as it is).
MAX_TACTILE_SIDE = 1280


def _bounded_tactile(frame: np.ndarray, background: np.ndarray | None):
    import cv2

    h, w = frame.shape[:2]
    if max(h, w) <= MAX_TACTILE_SIDE:
        return frame, background
    scale = MAX_TACTILE_SIDE / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    if background is not None:
        background = cv2.resize(background, size, interpolation=cv2.INTER_AREA)
    return frame, background


def packed_positions(attention_mask: torch.Tensor) -> torch.Tensor:
    """Position ids that skip masked tokens (an absent modality's block, padding), as
    ``generate`` derives them and as the inference engine runs a pair without the absent block:
    training with these sees the same relative positions as every answer does."""
    return (attention_mask.long().cumsum(-1) - 1).clamp(min=0)


def build_inputs(
    prefix: torch.Tensor,
    prefix_mask: torch.Tensor,
    chats: list[ChatTokens],
    embed: nn.Module,
    *,
    padding_side: str = "right",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Assemble the LLM's input: head text, the 2x32 prefix, the rest of the chat.

    Args:
        prefix: (B, P, d_llm) prefix embeddings.
        prefix_mask: (B, P) 1 where a prefix token is present (an absent modality is 0).
        chats: one tokenised conversation per sample.
        embed: the LLM's input embedding table.
        padding_side: ``right`` for training and scoring, ``left`` for batched generation.

    Returns:
        ``(inputs_embeds (B, T, d_llm), attention_mask (B, T), labels (B, T))``: labels hold the
        token to predict at each position's own index (the LLM shifts them), and
        :data:`IGNORE_INDEX` on padding, head, prefix and every non-answer token.
    """
    if prefix.shape[0] != len(chats):
        raise ValueError(f"{prefix.shape[0]} prefixes but {len(chats)} conversations")
    n_prefix = prefix.shape[1]
    total = max(c.length for c in chats) + n_prefix
    batch, d_llm = len(chats), prefix.shape[2]
    device = prefix.device
    embeds = prefix.new_zeros(batch, total, d_llm)
    mask = torch.zeros(batch, total, dtype=torch.long, device=device)
    labels = torch.full((batch, total), IGNORE_INDEX, dtype=torch.long, device=device)
    for b, chat in enumerate(chats):
        ids = list(chat.head)
        targets = [IGNORE_INDEX] * len(chat.head)
        for seg, is_target in chat.segments:
            ids.extend(seg)
            targets.extend(seg if is_target else [IGNORE_INDEX] * len(seg))
        n_head = len(chat.head)
        length = len(ids) + n_prefix
        start = total - length if padding_side == "left" else 0
        tok = torch.tensor(ids, dtype=torch.long, device=device)
        tok_embeds = embed(tok)  # (T_b, d_llm)
        # head | prefix | rest
        embeds[b, start : start + n_head] = tok_embeds[:n_head]
        embeds[b, start + n_head : start + n_head + n_prefix] = prefix[b]
        embeds[b, start + n_head + n_prefix : start + length] = tok_embeds[n_head:]
        mask[b, start : start + n_head] = 1
        mask[b, start + n_head : start + n_head + n_prefix] = prefix_mask[b]
        mask[b, start + n_head + n_prefix : start + length] = 1
        tgt = torch.tensor(targets, dtype=torch.long, device=device)
        labels[b, start + n_head + n_prefix : start + length] = tgt[n_head:]
    return embeds, mask, labels  # padding: zero embeddings, mask 0, label ignored
