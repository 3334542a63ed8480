"""How like what the model learnt an input is: a familiarity score for each image of a pair.

The model has seen VitaSim only, and its softmax is most confident where it knows least (a real
GelSight Mini frame of a metal bead, touch only: "Soft", 99%). So each image's pooled frozen
features (those the adapter heads read, :mod:`vitatouch.heads`: the vision encoder's tokens of
the RGB image, the tactile encoder's of the touch) are compared with the features of the data a
model or an adapter was fitted on. The features are standardised and projected onto their
leading principal directions; the distance is the Mahalanobis distance inside that subspace
plus the residual outside it, each per feature so the two weigh alike. It is divided by the
distance that :data:`QUANTILE` of held-out fitting data stays within (the conformal quantile,
so the share holds for new data like it however few examples there were), so a score of 1 is
the edge of what was seen and above 1 the input is unfamiliar.

A checkpoint's reference is fitted at pretraining (on its training pairs, the threshold on its
validation pairs); an adapter's on its run's labelled examples (the threshold out of fold). A
pair's score for an image is the lower of the two: a sensor or product the station has adapted
to becomes familiar, one it has not stays unfamiliar.

This module is pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from vitatouch.errors import VitaTouchError
from vitatouch.files import atomic_write

FAMILIARITY_FILE = "familiarity.safetensors"
#: Share of held-out fitting data inside the threshold: about 1 in 100 familiar inputs is flagged.
QUANTILE = 0.99
#: The feature each image is judged by (vitatouch.heads.FEATURES).
MODALITY_FEATURE = {"vision": "vision", "tactile": "tactile"}
COMPONENTS = 32  # principal directions kept (fewer when there are few examples)
#: How far an unfamiliar answer's probabilities are drawn towards chance: the weight left on the
#: model's own is ``SHRINK / score`` (so at most half), the rest spread evenly over the classes.
SHRINK = 0.5


@dataclass
class Reference:
    """One image's reference: the features' statistics and the threshold."""

    mean: torch.Tensor  # (D,)
    scale: torch.Tensor  # (D,) per-feature spread (floored)
    basis: torch.Tensor  # (k, D) principal directions of the standardised features
    var: torch.Tensor  # (k,) their variances
    resid: float  # variance per feature left outside the basis
    threshold: float  # the distance QUANTILE of held-out fitting data stays within
    n: int  # examples it was fitted on

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """(D,) or (B, D) features -> () or (B,) distances (root mean square, per feature)."""
        z = (x.float() - self.mean) / self.scale
        p = z @ self.basis.T
        inside = (p**2 / self.var).sum(-1)
        outside = ((z - p @ self.basis) ** 2).sum(-1) / self.resid
        return torch.sqrt((inside + outside) / z.shape[-1])

    def score(self, x: torch.Tensor) -> torch.Tensor:
        """Distance over the threshold: at most 1 is familiar."""
        return self.distance(x) / self.threshold


def _fit(x: torch.Tensor, components: int) -> Reference:
    n, d = x.shape
    mean = x.mean(0)
    spread = x.std(0) if n > 1 else torch.ones(d)
    # A feature that hardly varies in the fitting data would make any change in it look huge.
    floor = max(float(spread.median()) * 0.1, 1e-6)
    scale = spread.clamp(min=floor)
    z = (x - mean) / scale
    k = max(0, min(components, n - 2))
    if k:
        _, s, vh = torch.linalg.svd(z, full_matrices=False)
        basis, var = vh[:k], (s[:k] ** 2 / (n - 1)).clamp(min=1e-3)
        left = z - (z @ basis.T) @ basis
    else:
        basis, var, left = torch.zeros(0, d), torch.zeros(0), z
    resid = max(float((left**2).sum() / max(1, n - 1 - k) / d), 1e-3)
    return Reference(mean, scale, basis, var, resid, 1.0, n)


def fit_reference(
    x: torch.Tensor,
    calibration: torch.Tensor | None = None,
    *,
    components: int = COMPONENTS,
    quantile: float = QUANTILE,
    folds: int = 5,
    seed: int = 0,
) -> Reference:
    """A reference fitted on ``x`` (N, D); its threshold is the ``quantile`` of the distances
    of ``calibration`` (held-out examples of the same data), or, without it, of each example's
    distance from a fit on the other folds."""
    x = torch.as_tensor(x).float()
    if x.ndim != 2 or x.shape[0] < 3:
        raise VitaTouchError("a familiarity reference needs at least 3 examples")
    ref = _fit(x, components)
    if calibration is not None and len(calibration):
        held = ref.distance(torch.as_tensor(calibration).float())
    else:
        order = torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(seed))
        parts = [order[i::folds] for i in range(min(folds, x.shape[0]))]
        held = torch.cat(
            [
                _fit(x[torch.cat([p for j, p in enumerate(parts) if j != i])], components).distance(x[part])
                for i, part in enumerate(parts)
            ]
        )
    # The conformal quantile: the ceil((n + 1) q)-th smallest held-out distance, which at least a
    # share q of new examples like them stays within (for 99% and up to 99 examples: the largest).
    k = min(len(held), math.ceil((len(held) + 1) * quantile))
    ref.threshold = max(float(torch.sort(held).values[k - 1]), 1e-6)
    return ref


@dataclass
class Familiarity:
    """The references of one model or adapter, one per image it was fitted on."""

    references: dict[str, Reference]
    source: str = "model"  # "model" (the checkpoint's) or "adapter"

    def scores(self, features: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """Each image's score (a modality it has no reference of, or a feature the pair lacks,
        is left out)."""
        out = {}
        for modality, ref in self.references.items():
            x = features.get(MODALITY_FEATURE[modality])
            if x is not None and x.shape[-1] == ref.mean.shape[0]:
                out[modality] = float(ref.score(x))
        return out

    def save(self, folder: str | Path) -> dict:
        """Write :data:`FAMILIARITY_FILE` into ``folder``; returns what the folder's JSON keeps."""
        from safetensors.torch import save

        tensors, info = {}, {"file": FAMILIARITY_FILE, "quantile": QUANTILE, "references": {}}
        for m, r in self.references.items():
            for name in ("mean", "scale", "basis", "var"):
                tensors[f"{m}.{name}"] = getattr(r, name).contiguous().float()
            info["references"][m] = {"resid": r.resid, "threshold": r.threshold, "n": r.n}
        path = Path(folder) / FAMILIARITY_FILE
        try:  # whole or not at all, readable by whoever shares the folder
            atomic_write(path, save(tensors))
        except OSError as exc:
            raise VitaTouchError(f"cannot write {path}: {exc.strerror or exc}") from None
        return info

    @classmethod
    def load(cls, folder: str | Path, info: Mapping | None, source: str = "model") -> Familiarity | None:
        """The references ``info`` (from ``save``) names, or None without them; a damaged
        file is one clear error."""
        if not info or not isinstance(info, Mapping) or not info.get("references"):
            return None
        from safetensors.torch import load_file

        path = Path(folder) / FAMILIARITY_FILE
        try:
            t = load_file(str(path))
        except Exception as exc:  # a missing or corrupt file: safetensors raises its own types
            raise VitaTouchError(f"{folder}: {FAMILIARITY_FILE} is unreadable ({exc})") from None
        refs = {}
        for m, meta in info["references"].items():
            if m not in MODALITY_FEATURE:
                continue
            try:
                mean, scale, basis, var = (t[f"{m}.{p}"] for p in ("mean", "scale", "basis", "var"))
                ref = Reference(
                    mean, scale, basis, var, float(meta["resid"]), float(meta["threshold"]), int(meta["n"])
                )
            except (KeyError, TypeError, ValueError):
                raise VitaTouchError(f"{folder}: {FAMILIARITY_FILE} has no usable {m!r} reference") from None
            d = mean.shape[0]
            ok = scale.shape == (d,) and basis.shape[1:] == (d,) and var.shape == basis.shape[:1]
            finite = all(bool(torch.isfinite(v).all()) for v in (mean, scale, basis, var))
            if not (ok and finite and ref.resid > 0 and ref.threshold > 0 and bool((scale > 0).all())):
                raise VitaTouchError(f"{folder}: the {m!r} familiarity reference is damaged")
            refs[m] = ref
        return cls(refs, source) if refs else None


def fit_familiarity(
    fit: Sequence[Mapping[str, torch.Tensor]],
    calibration: Sequence[Mapping[str, torch.Tensor]] = (),
    *,
    source: str = "model",
) -> Familiarity | None:
    """References for each image that at least 3 of ``fit``'s pairs have (their features, as
    :func:`vitatouch.heads.pair_features` gives them); thresholds on ``calibration``'s, or out
    of fold without them."""
    refs = {}
    for modality, feature in MODALITY_FEATURE.items():
        rows = [f[feature] for f in fit if feature in f]
        if len(rows) < 3:
            continue
        held = [f[feature] for f in calibration if feature in f]
        refs[modality] = fit_reference(torch.stack(rows), torch.stack(held) if len(held) >= 10 else None)
    return Familiarity(refs, source) if refs else None


def judge(
    features: Mapping[str, torch.Tensor],
    modalities: Sequence[str],
    model: Familiarity | None,
    adapter: Familiarity | None = None,
) -> dict | None:
    """A pair's familiarity: each present image's score, and ``familiar`` (every present image
    within 1). ``adapter``: the references of the adapter that answers; where it has one of an
    image, that image is judged by it alone (what the model learnt does not make an adapter's
    answer about another product or sensor trustworthy), else by the model's. None where
    neither has a reference of any present image (a checkpoint fitted before familiarity
    existed): not judged, rather than judged familiar."""
    images = {}
    model_scores = model.scores(features) if model else {}
    adapter_scores = adapter.scores(features) if adapter else {}
    for m in modalities:
        if adapter_scores.get(m) is not None:
            score, by = adapter_scores[m], "adapter"
        elif model_scores.get(m) is not None:
            score, by = model_scores[m], "model"
        else:
            continue
        if not math.isfinite(score):
            score = float("inf")
        images[m] = {"score": round(score, 3), "familiar": score <= 1.0, "by": by if score <= 1.0 else None}
    if not images:
        return None
    return {"familiar": all(v["familiar"] for v in images.values()), "images": images}


def worst_score(familiarity: dict) -> float:
    """A judged pair's score: its least familiar image's (what makes the pair unfamiliar)."""
    return max(v["score"] for v in familiarity["images"].values())


def temper(probs: torch.Tensor, familiarity: dict | None) -> torch.Tensor:
    """Probabilities as an unfamiliar pair may show them: drawn towards chance by its highest
    score (the calibration never covered such inputs, so its confidence is not the model's to
    give). Familiar or unjudged pairs keep theirs."""
    if not familiarity or familiarity["familiar"]:
        return probs
    keep = SHRINK / max(worst_score(familiarity), 1.0)
    return keep * probs + (1 - keep) / probs.shape[-1]


def words(familiarity: dict | None) -> str | None:
    """The operator's sentence for an unfamiliar pair (None when familiar or unjudged)."""
    if not familiarity or familiarity["familiar"]:
        return None
    names = {"vision": "RGB image", "tactile": "touch image"}
    odd = [m for m, v in familiarity["images"].items() if not v["familiar"]]
    what = " and the ".join(names.get(m, m) for m in odd)
    far = worst_score(familiarity)  # an unfamiliar image's score is above every familiar one
    verb = "are" if len(odd) > 1 else "is"
    return (
        f"The {what} {verb} unlike anything this model learnt ({far:.1f}x the edge of its training "
        "data): treat the answer as a guess. Label a few examples of this sensor or product and "
        "adapt, and it becomes familiar."
    )
