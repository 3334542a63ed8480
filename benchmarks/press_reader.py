"""How a checkpoint's press reader reads hardness, and how much load-cell noise it stands
(``vitatouch bench press-reader --data D [--checkpoint C] [--split test] [--noise N,...] --json OUT``).

The reader (:mod:`vitatouch.press`) reads a pair's tactile embedding and the force its rig
recorded each frame of the press. VitaSim's forces are the contact model's, to the millinewton; a
station's load cell or robot wrist sensor reads them with noise. This encodes each pair of the
split once (the tactile path only, no LLM) and scores the checkpoint's reader alone on the forces
as recorded and with Gaussian noise of each ``--noise`` standard deviation (N) added to every
frame's force (one draw of noise a frame, scaled to each level). What the whole fusion answers with
and without the forces is ``vitatouch eval``'s to report. Pairs whose noisy press no longer reads
as one (a force that never rises) are counted, not scored.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

NOISE_N = (0.0, 0.01, 0.03, 0.1, 0.3)


@torch.no_grad()
def run(
    *, data: Path, checkpoint: Path | None = None, split: str = "test", noise=NOISE_N, seed: int = 0
) -> dict:
    """The reader's accuracy (and balanced accuracy) on ``split`` at each noise level."""
    from benchmarks.real import balanced_accuracy
    from vitatouch.checkpoint import checkpoint_revision, default_checkpoint, load_checkpoint
    from vitatouch.data import load_pairs
    from vitatouch.errors import VitaTouchError
    from vitatouch.evaluate import pair_clip
    from vitatouch.fitting import pair_tactile_embedding
    from vitatouch.press import PressReader, press_features
    from vitatouch.tactile.clip import Clip

    folder = Path(checkpoint or default_checkpoint())
    model, meta = load_checkpoint(folder)
    info = meta.get("fusion", {}).get("hardness", {}).get("press")
    reader = PressReader.from_dict("hardness", info) if info else None
    if reader is None:
        raise VitaTouchError(f"{folder} has no press reader (fit one with: vitatouch fusion --data D)")
    pairs = [p for p in load_pairs(data, splits=(split,)) if p.tactile_clip is not None]
    pairs = [
        p for p in pairs if p.questions.get("hardness") and p.questions["hardness"].answer in reader.classes
    ]
    if not pairs:
        raise VitaTouchError(f"{data}: no {split} pair with a press clip and a hardness answer")
    t0 = time.perf_counter()
    rows = []
    model.eval()
    for pair in pairs:
        clip = pair_clip(pair, ("tactile",), model)
        answer = reader.classes.index(pair.questions["hardness"].answer)
        rows.append((pair_tactile_embedding(model, pair, clip), clip, answer))
    encode_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    draws = [rng.standard_normal(len(c.forces)) if c.forces else None for _, c, _ in rows]
    levels = []
    for sigma in noise:
        got, truth, unread = [], [], 0
        for (emb, clip, y), z in zip(rows, draws, strict=True):
            forces = None if clip.forces is None else list(np.asarray(clip.forces) + sigma * z)
            feats = press_features(Clip(clip.frames, clip.fps, forces))
            if feats is None:
                unread += 1
                continue
            got.append(int(reader.log_probs(emb, feats).argmax()))
            truth.append(y)
        got, truth = np.array(got), np.array(truth)
        levels.append(
            {
                "noise_n": sigma,
                "pairs": len(got),
                "unread": unread,
                "accuracy": round(float((got == truth).mean()), 4) if len(got) else None,
                "balanced_accuracy": round(balanced_accuracy(truth.tolist(), got.tolist(), []), 4)
                if len(got)
                else None,
            }
        )
    result = {
        "checkpoint": checkpoint_revision(meta, folder),
        "data": Path(data).name,
        "split": split,
        "pairs": len(rows),
        "fusion_val": info.get("val"),
        "levels": levels,
        "encode_s": round(encode_s, 1),
    }
    return {**result, "markdown": markdown(result)}


def markdown(result: dict) -> str:
    lines = [
        f"Press reader of {result['checkpoint']} on {result['pairs']} {result['split']} pairs",
        "",
        "| load-cell noise (N, per frame) | pairs read | accuracy | balanced accuracy |",
        "|---|---|---|---|",
    ]
    for r in result["levels"]:
        acc = "n/a" if r["accuracy"] is None else f"{100 * r['accuracy']:.2f}%"
        bal = "n/a" if r["balanced_accuracy"] is None else f"{100 * r['balanced_accuracy']:.2f}%"
        lines.append(f"| {r['noise_n']:g} | {r['pairs']} ({r['unread']} not a press) | {acc} | {bal} |")
    return "\n".join(lines)
