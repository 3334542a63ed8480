"""The paper's losses: symmetric InfoNCE (eqs. 9-10 and the vision-touch coupling), perceptual-
text matching with hard negatives (eq. 12), and the autoregressive VQA loss (eq. 14)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def same_matrix(keys: list) -> torch.Tensor:
    """(N, N) bool: True where items i and j share a key (the same answer, the same object)."""
    codes = {k: i for i, k in enumerate(dict.fromkeys(keys))}
    idx = torch.tensor([codes[k] for k in keys])
    return idx[:, None] == idx[None, :]


def infonce(
    a: torch.Tensor, b: torch.Tensor, scale: torch.Tensor | float, same: torch.Tensor | None = None
) -> torch.Tensor:
    """Symmetric InfoNCE between l2-normalised (N, d) embeddings, row i of ``a`` matching row i of
    ``b``.

    ``same[i, j]`` marks pairs that are true matches although ``i != j``. With two or three classes
    per task most of a batch shares an answer, and pushing "Hard" away from another "Hard" would
    teach the model to separate samples by noise instead of by property; such pairs are removed
    from the denominators (they are neither positives nor negatives), as supervised-contrastive
    and TVL-style training do.
    """
    logits = scale * a @ b.t()  # (N, N)
    if same is not None:
        off_diag = same & ~torch.eye(len(a), dtype=torch.bool, device=a.device)
        logits = logits.masked_fill(off_diag.to(a.device), float("-inf"))
    target = torch.arange(len(a), device=a.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target))


def sample_hard_negatives(
    sim: torch.Tensor, same: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """For each row, one column sampled from softmax(sim) with every true match zeroed (BLIP-2's
    image-text matching). Rows whose every column is a match get -1."""
    weights = torch.softmax(sim.detach().float(), dim=1).masked_fill(same.to(sim.device), 0.0)
    valid = weights.sum(dim=1) > 0
    picks = torch.full((len(sim),), -1, dtype=torch.long)
    if valid.any():
        picks[valid.cpu()] = (
            torch.multinomial(weights[valid] + 1e-12, 1, generator=generator).squeeze(1).cpu()
        )
    return picks


def matching_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy of match logits against 0/1 labels (eq. 12)."""
    return F.binary_cross_entropy_with_logits(logits, labels.float())
