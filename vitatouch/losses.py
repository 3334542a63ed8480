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


def prefix_grounding(
    prefix: torch.Tensor,
    targets: torch.Tensor,
    target_mask: torch.Tensor,
    vocab_embeds: torch.Tensor,
    temperature: float = 0.07,
) -> torch.Tensor:
    """Prefix tokens that spell the perceptual caption in the LLM's own word embeddings.

    Prefix token ``k`` of a sample is pulled towards the LLM input embedding of the caption's
    ``k``-th token ("Hard, Smooth, metallic, polished, ..."): a classification by cosine against
    the caption vocabulary, plus a squared distance so the token also has a word's scale. A frozen
    LLM reads such a prefix from the first step of stage 2 instead of after many thousands of
    steps (BLIP-2's budget), which a CPU cannot afford.

    Args:
        prefix: (B, L_q, d_llm) prefix tokens of one modality.
        targets: (B, L) indices into ``vocab_embeds`` (L <= L_q).
        target_mask: (B, L) 1 where a target exists.
        vocab_embeds: (V, d_llm) the LLM's embeddings of the caption vocabulary.
    """
    length = targets.shape[1]
    p = prefix[:, :length]  # (B, L, d)
    logits = F.normalize(p, dim=-1) @ F.normalize(vocab_embeds, dim=-1).t() / temperature  # (B, L, V)
    keep = target_mask.bool()
    if not keep.any():
        return prefix.sum() * 0.0
    ce = F.cross_entropy(logits[keep], targets[keep])
    scale = vocab_embeds.pow(2).sum(-1).mean()
    mse = (p[keep] - vocab_embeds[targets[keep]]).pow(2).sum(-1).mean() / scale
    return ce + mse
