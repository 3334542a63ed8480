"""The evaluation's scores that need no model: descriptor recall, semantic similarity (MiniLM
sentence embeddings), and the confidence's reliability: bins, expected calibration error and
what a calibrated model shows of it by chance."""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np
import torch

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
