"""Few-shot heads on the frozen features, and the fused closed-set score of an adapter.

Stage 3 as the paper writes it trains LoRA on the LLM alone, and the LLM has to learn a new
distinction from a prefix that was never trained to carry it. The frozen features already hold
many such distinctions (a logistic probe on the ImageNet encoder's pooled features separates
rough from ground steel on a real GelSight Mini with ten examples a class). So an adapter also
carries linear heads on those features, one per component, and a fusion: its closed-set logits
are ``sum_c w_c * log p_c(class)`` over the components it chose (the LLM's own class scores
among them), with weights fitted on the run's validation split. A component that did not help
on validation has no weight, and a pair that lacks a component's modality is scored by the rest.

The components (what :func:`pair_features` computes for a pair):

- ``vision``: the frozen vision encoder's tokens of the RGB image, mean and max pooled;
- ``tactile``: the tactile encoder's tokens of the touch as the model reads it (the difference
  from the background, for the default), mean and max pooled;
- ``tactile_raw``: the frozen (ImageNet) vision encoder's tokens of the raw tactile frame, mean
  and max pooled: features no VitaSim training shaped, which carry over to real sensors;
- ``tactile_frame``: the frozen (ImageNet) vision encoder's tokens of the touch's difference from
  its background at the sensor's own frame shape (320 px on the long side: a GelSight Mini's
  320x240 frame as it is, where the other two read a 224x224 square), mean and max pooled: a
  defect a few pixels wide in grit keeps its size, and the features are again ones no VitaSim
  training shaped. An encoder that reads only squares (a ViT) reads its square;
- ``shared``: the pooled shared-space embedding of the pair (the prototype baseline's feature);
- ``shared_vision``, ``shared_tactile``: each image's own shared-space embedding (its Q-Former's
  queries projected and pooled). The pair's ``shared`` is their normalised sum, where a photo
  that says nothing of a defect dilutes a touch that shows it; each alone keeps what it knows;
- ``imprint``: the touch's imprint measured on its difference from the sensor's frame at rest
  (:func:`vitatouch.press.contact_features`: how deep, how sharp, how wide; estimated where no
  background is given), a handful of numbers no encoder shaped: how a real part gives shows
  there, on any sensor;
- ``imprint_growth``: how that imprint grows over a press clip
  (:func:`vitatouch.press.imprint_growth_features`), for hardness from a hand-held press with
  no force recorded (a single frame has none);
- ``llm``: not a feature, the LLM's (adapted) scores of the class names.

This module is pure: arrays in, arrays out; fitting lives in :mod:`finetune.heads`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vitatouch.errors import VitaTouchError

FEATURES = (
    "vision",
    "tactile",
    "tactile_raw",
    "tactile_frame",
    "shared",
    "shared_vision",
    "shared_tactile",
    "imprint",
    "imprint_growth",
)
COMPONENTS = (*FEATURES, "llm")
#: Features whose list only grows (:data:`vitatouch.press.CONTACT_FEATURES`): a head fitted on an
#: earlier, shorter list reads the first of a pair's features, which keep their meaning.
PREFIX_FEATURES = frozenset({"imprint"})
HEADS_FILE = "heads.safetensors"


def pool_tokens(tokens: torch.Tensor) -> torch.Tensor:
    """(B, L, d) encoder tokens -> (B, 2d): their mean and their max, side by side."""
    return torch.cat([tokens.mean(dim=1), tokens.amax(dim=1)], dim=-1)


@dataclass
class LinearHead:
    """A multinomial logistic head on standardised features: ``softmax(W ((x - mean) / scale) + b)``."""

    mean: torch.Tensor  # (D,)
    scale: torch.Tensor  # (D,)
    weight: torch.Tensor  # (C, D)
    bias: torch.Tensor  # (C,)

    def log_probs(self, x: torch.Tensor) -> torch.Tensor:
        """(D,) or (B, D) features -> (C,) or (B, C) log-probabilities."""
        z = (x.float() - self.mean) / self.scale
        return torch.log_softmax(z @ self.weight.T + self.bias, dim=-1)


@dataclass
class HeadSet:
    """An adapter's heads and the fusion that combines them with the LLM.

    Attributes:
        classes: the closed set, in the order of every head's outputs.
        heads: one :class:`LinearHead` per feature component it fitted.
        weights: the fusion's weight of each component (0 or missing: not used).
        report: what the run measured of each component (validation accuracy, NLL), kept so an
            engineer sees what the adaptation chose and why.
        modalities: the images of the pairs it was fitted on; it scores only pairs like them
            (the shared-space feature of one image is not that of a pair, and a weight fitted
            beside a head the pair lacks does not hold without it).
    """

    classes: list[str]
    heads: dict[str, LinearHead] = field(default_factory=dict)
    weights: dict[str, float] = field(default_factory=dict)
    report: dict = field(default_factory=dict)
    modalities: tuple[str, ...] = ("vision", "tactile")

    @property
    def used(self) -> list[str]:
        """The components with a weight, in :data:`COMPONENTS` order."""
        return [c for c in COMPONENTS if self.weights.get(c, 0.0) > 0]

    def needs(self) -> set[str]:
        """The features a pair must carry for this fusion (the heads with a weight)."""
        return {c for c in self.used if c != "llm"}

    def covers(self, modalities: Sequence[str], features: Mapping[str, torch.Tensor]) -> bool:
        """Whether the fusion scores this pair: it has every feature a weighted head reads, and
        where the shared-space head is weighted, the same images the fusion was fitted on (one
        image's embedding is not a pair's)."""
        needs = self.needs()
        same_images = set(modalities) == set(self.modalities)
        return (
            needs <= set(features)
            and ("shared" not in needs or same_images)
            and all(_reads(self.heads[c], features[c], c) for c in needs if c in self.heads)
        )

    def logits(
        self,
        llm_scores: torch.Tensor | None,
        features: Mapping[str, torch.Tensor],
        modalities: Sequence[str] | None = None,
    ) -> torch.Tensor | None:
        """Fused logits (C,) of one pair, or None when the fusion does not cover it (another set
        of images than it was fitted on, a feature a weighted head reads missing, or no
        component with a weight): the caller then falls back to the LLM's calibrated scores."""
        if not self.used or not self.covers(modalities or self.modalities, features):
            return None
        if "llm" in self.used and llm_scores is None:
            return None
        parts = []
        for c in self.used:
            w = float(self.weights[c])
            if c == "llm":
                parts.append(w * torch.log_softmax(llm_scores.float(), dim=-1))
            else:
                head = self.heads[c]
                x = features[c]
                if c in PREFIX_FEATURES:  # an adapter fitted before the list grew
                    x = x[..., : head.mean.shape[-1]]
                parts.append(w * head.log_probs(x))
        return sum(parts)

    # -- files ------------------------------------------------------------------------------

    def save(self, folder: str | Path) -> dict:
        """Write the heads to ``folder/heads.safetensors``; returns the JSON part (classes,
        weights, report) for ``vitatouch_task.json``."""
        from safetensors.torch import save_file

        tensors = {
            f"{name}.{part}": getattr(head, part).float().contiguous()
            for name, head in self.heads.items()
            for part in ("mean", "scale", "weight", "bias")
        }
        if tensors:
            save_file(tensors, str(Path(folder) / HEADS_FILE))
        return {
            "classes": list(self.classes),
            "weights": dict(self.weights),
            "report": self.report,
            "modalities": list(self.modalities),
        }

    @classmethod
    def load(cls, folder: str | Path, info: Mapping) -> HeadSet:
        """The heads of an adapter folder, as ``info`` (``vitatouch_task.json``'s ``fusion``) names them.

        Raises:
            VitaTouchError: the file is missing or does not match the classes.
        """
        from safetensors.torch import load_file

        try:
            classes = [str(c) for c in info["classes"]]
            weights = {str(k): float(v) for k, v in dict(info["weights"]).items() if k in COMPONENTS}
        except (KeyError, TypeError, ValueError) as exc:
            raise VitaTouchError(f"{folder}: the adapter's fusion is unreadable ({exc})") from None
        if any(not (math.isfinite(w) and w >= 0) for w in weights.values()):
            raise VitaTouchError(f"{folder}: the adapter's fusion has a negative or undefined weight")
        modalities = tuple(str(m) for m in info.get("modalities", ("vision", "tactile")))
        heads: dict[str, LinearHead] = {}
        wanted = [c for c, w in weights.items() if c != "llm" and w > 0]
        if wanted:
            path = Path(folder) / HEADS_FILE
            if not path.is_file():
                raise VitaTouchError(
                    f"{folder}: the adapter's fusion names heads but {HEADS_FILE} is missing"
                )
            t = load_file(str(path))
            for name in wanted:
                try:
                    head = LinearHead(*(t[f"{name}.{p}"] for p in ("mean", "scale", "weight", "bias")))
                except KeyError:
                    raise VitaTouchError(f"{folder}: {HEADS_FILE} has no head {name!r}") from None
                d = head.mean.shape[-1]
                shapes_ok = (
                    head.mean.shape == head.scale.shape == (d,)
                    and head.weight.shape == (len(classes), d)
                    and head.bias.shape == (len(classes),)
                )
                if not shapes_ok:
                    raise VitaTouchError(f"{folder}: head {name!r} does not have one output per class")
                if not all(torch.isfinite(t).all() for t in (head.mean, head.scale, head.weight, head.bias)):
                    raise VitaTouchError(f"{folder}: head {name!r} holds values that are not finite")
                heads[name] = head
        return cls(classes, heads, weights, dict(info.get("report", {})), modalities)


def _reads(head: LinearHead, x: torch.Tensor, name: str) -> bool:
    """Whether ``head`` can read a pair's feature ``x``: as wide as it was fitted on, or wider
    where the list only grows (:data:`PREFIX_FEATURES`)."""
    d, w = int(head.mean.shape[-1]), int(x.shape[-1])
    return w >= d if name in PREFIX_FEATURES else w == d


def read_fusion(folder: str | Path) -> HeadSet | None:
    """The :class:`HeadSet` of an adapter folder, or None for an adapter of the LLM alone."""
    path = Path(folder) / "vitatouch_task.json"
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise VitaTouchError(f"{path} is unreadable ({exc})") from None
    return HeadSet.load(folder, info["fusion"]) if isinstance(info, dict) and info.get("fusion") else None


def touch_frame_pixels(model, frame: np.ndarray, background: np.ndarray | None = None) -> torch.Tensor:
    """A touch as the ``tactile_frame`` head's encoder reads it: its difference from the
    ``background`` (estimated when None; :meth:`~vitatouch.model.VitaTouch.touch_difference`)
    at its own aspect, (1, 3, H, W) (:func:`vitatouch.encoders.frame_size`); an encoder that
    reads only squares (a ViT) gets its square. Image work only, no encoder."""
    from vitatouch.encoders import to_frame_tensor, to_tensor

    size = model.cfg.vision.image_size
    diff = model.touch_difference(frame, background)
    if getattr(model.vision_encoder, "any_shape", False):
        return to_frame_tensor(diff, size)
    return to_tensor([diff], size)


@torch.no_grad()
def encode_frame_pixels(model, pixels: Sequence[torch.Tensor]) -> torch.Tensor:
    """The ``tactile_frame`` feature (B, 2d) of :func:`touch_frame_pixels`' tensors: the frozen
    vision encoder's tokens, mean and max pooled, batched by shape."""
    by_shape: dict[tuple[int, ...], list[int]] = {}
    for i, x in enumerate(pixels):
        by_shape.setdefault(tuple(x.shape), []).append(i)
    out: list[torch.Tensor | None] = [None] * len(pixels)
    for idx in by_shape.values():
        pooled = pool_tokens(model.vision_tokens(torch.cat([pixels[i] for i in idx])))
        for i, f in zip(idx, pooled, strict=True):
            out[i] = f
    return torch.stack(out)


def touch_frame_features(model, touches: Sequence[tuple[np.ndarray, np.ndarray | None]]) -> torch.Tensor:
    """The ``tactile_frame`` feature (B, 2d) of ``(frame, background)`` touches (a background
    may be None: estimated): :func:`touch_frame_pixels` then :func:`encode_frame_pixels`."""
    return encode_frame_pixels(model, [touch_frame_pixels(model, f, b) for f, b in touches])


def pair_features(
    model,
    vision_tokens: torch.Tensor | None,
    tactile_tokens: torch.Tensor | None,
    raw_tactile_pixels: torch.Tensor | None,
    shared: torch.Tensor | None,
    wanted: Sequence[str] = FEATURES,
    *,
    own_shared: Mapping[str, torch.Tensor] | None = None,
    touches: Sequence[tuple[np.ndarray, np.ndarray | None]] | None = None,
    clips: Sequence | None = None,
) -> list[dict[str, torch.Tensor]]:
    """Each pair's features of a batch, from what the encoders already computed.

    ``raw_tactile_pixels`` (B, 3, S, S): the raw tactile frames at the vision encoder's size;
    only encoded when ``tactile_raw`` is wanted (one more pass of the frozen encoder).
    ``touches``: each pair's ``(frame, background)``, for ``tactile_frame`` (one more pass, at
    the frame's own shape: :func:`touch_frame_features`).
    ``shared`` (B, d): the pair's shared-space embedding; ``own_shared``: each present
    modality's own (``{"vision": (B, d), "tactile": (B, d)}``).
    ``touches`` also give ``imprint``, and ``clips`` (each pair's press clip or None)
    ``imprint_growth``: a pair without a clip lacks that feature.
    """
    cols: dict[str, torch.Tensor] = {}
    if vision_tokens is not None and "vision" in wanted:
        cols["vision"] = pool_tokens(vision_tokens)
    if tactile_tokens is not None and "tactile" in wanted:
        cols["tactile"] = pool_tokens(tactile_tokens)
    if raw_tactile_pixels is not None and "tactile_raw" in wanted:
        cols["tactile_raw"] = pool_tokens(model.vision_tokens(raw_tactile_pixels))
    if touches is not None and "tactile_frame" in wanted:
        cols["tactile_frame"] = touch_frame_features(model, touches)
    if shared is not None and "shared" in wanted:
        cols["shared"] = shared
    for modality, z in (own_shared or {}).items():
        if z is not None and f"shared_{modality}" in wanted:
            cols[f"shared_{modality}"] = z
    n = next(iter(cols.values())).shape[0] if cols else 0
    out = [{k: v[i].detach().float().clone() for k, v in cols.items()} for i in range(n)]
    if touches is not None:
        for i, touch in enumerate(touches):
            clip = clips[i] if clips is not None else None
            out[i].update(imprint_features(touch[0], touch[1], clip, wanted))
    return out


def imprint_features(
    frame, background, clip=None, wanted: Sequence[str] = FEATURES
) -> dict[str, torch.Tensor]:
    """A touch's ``imprint`` (with a background) and ``imprint_growth`` (with a press clip)."""
    from vitatouch.press import contact_features, imprint_growth_features

    out = {}
    if "imprint" in wanted and (x := contact_features(frame, background)) is not None:
        out["imprint"] = torch.from_numpy(x)
    if "imprint_growth" in wanted and (x := imprint_growth_features(clip, background)) is not None:
        out["imprint_growth"] = torch.from_numpy(x)
    return out
