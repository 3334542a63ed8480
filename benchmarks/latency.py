"""Answer latency of the inference engine on this machine's CPU.

Pairs come from a dataset folder (``--data``, else a small VitaSim set generated
into a temporary folder, test split objects of seed 1). For each pair the operator's four
questions are asked in a random order: the first one is *cold* (it includes encoding the pair:
both encoders, both Q-Formers and the LLM over the prefix), the others are *warm* (the pair's
prefix cache is reused); a checkpoint that reads press clips gets each pair's clip, encoded once
with the pair. Timed apart, once a pair: judging its familiarity, and the ``tactile_frame``
feature (the touch difference through the frozen encoder at the frame's shape) that an adapter
weighing that head computes when it first scores the pair. Closed-set questions (hardness,
roughness) are answered by candidate scoring, descriptions by generation. The paper's robot loop
reached p50 278 ms and mean 633 ms per sample on a GPU.
"""

from __future__ import annotations

import random
import statistics
import tempfile
import time
from pathlib import Path

PAPER = {"p50_ms": 278.0, "mean_ms": 633.0}


def _pairs(n: int, given: str | Path | None = None):
    from vitatouch.data import load_pairs

    if given:
        return load_pairs(given)[:n], None
    from vitatouch.sim.writer import SimConfig, write_dataset

    tmp = tempfile.TemporaryDirectory(prefix="vitatouch-bench-")
    out = Path(tmp.name) / "sim"
    write_dataset(
        out,
        SimConfig(objects=max(4, n // 2), pairs_per_object=2, seed=1, workers=1, baselines=False),
        progress=False,
    )
    return load_pairs(out)[:n], tmp


def _summary(ms: list[float]) -> dict:
    ms = sorted(ms)
    return {
        "n": len(ms),
        "p50_ms": round(statistics.median(ms), 1),
        "mean_ms": round(statistics.fmean(ms), 1),
        "p90_ms": round(ms[min(len(ms) - 1, int(0.9 * len(ms)))], 1),
        "max_ms": round(ms[-1], 1),
    }


def run(*, quick: bool = False, checkpoint: str | None = None, data: str | Path | None = None) -> dict:
    import torch

    from vitatouch.data import read_background
    from vitatouch.familiarity import judge
    from vitatouch.heads import touch_frame_features
    from vitatouch.imageio import load_rgb
    from vitatouch.inference import Engine
    from vitatouch.tactile.clip import read_clip

    n = 4 if quick else 24
    pairs, tmp = _pairs(n, data)
    t0 = time.perf_counter()
    engine = Engine.load(checkpoint)
    load_s = time.perf_counter() - t0
    rng = random.Random(0)
    kinds: dict[str, list[float]] = {
        "closed_cold": [],
        "closed_warm": [],
        "description_cold": [],
        "description_warm": [],
        "encode": [],
        "familiarity": [],
        "routing": [],
        "clip_read": [],
        "tactile_frame": [],
    }
    reads_clips = engine.model.cfg.tactile.frames > 1
    every: list[float] = []
    try:
        # One untimed warm-up pair: the first call pays for lazy initialisation in torch.
        p = pairs[0]
        warm_bg = read_background(p.tactile_background) if p.tactile_background else None
        warm = engine.encode(load_rgb(p.rgb), load_rgb(p.tactile), background=warm_bg)
        engine.ask(warm, "Is it hard or soft?")
        for pair in pairs:
            rgb, tac = load_rgb(pair.rgb), load_rgb(pair.tactile)
            bg = read_background(pair.tactile_background) if pair.tactile_background else None
            clip = None
            if reads_clips and pair.tactile_clip is not None:
                # A model that reads presses gets the pair's clip (decoding it is timed apart;
                # encoding its frames is part of the encode).
                t1 = time.perf_counter()
                clip = read_clip(pair.tactile_clip)
                kinds["clip_read"].append((time.perf_counter() - t1) * 1000)
            questions = list(pair.questions.values())
            rng.shuffle(questions)
            ctx = None
            for i, q in enumerate(questions):
                # What reading the question costs (by meaning, not from the router's memory).
                t1 = time.perf_counter()
                engine.routing(q.instruction, cached=False)
                kinds["routing"].append((time.perf_counter() - t1) * 1000)
                start = time.perf_counter()
                if ctx is None:
                    ctx = engine.encode(rgb, tac, background=bg, clip=clip)
                    kinds["encode"].append(ctx.encode_ms)
                answer = engine.ask(ctx, q.instruction, task=q.task if q.task != "defect" else None)
                ms = (time.perf_counter() - start) * 1000
                kind = ("closed" if answer.label is not None else "description") + (
                    "_cold" if i == 0 else "_warm"
                )
                kinds[kind].append(ms)
                every.append(ms)
                if i == 0:  # timed apart, once a pair, outside the question's time:
                    # judging the pair's familiarity (the engine does it once a pair) ...
                    t1 = time.perf_counter()
                    judge(ctx.features, ctx.modalities, engine.model_familiarity, engine.adapter_familiarity)
                    kinds["familiarity"].append((time.perf_counter() - t1) * 1000)
                    # ... and the full-frame touch feature, which an adapter that weighs that
                    # head adds when it first scores the pair (the starter may not weigh it).
                    t1 = time.perf_counter()
                    touch_frame_features(engine.model, [(tac, bg)])
                    kinds["tactile_frame"].append((time.perf_counter() - t1) * 1000)
    finally:
        if tmp is not None:
            tmp.cleanup()
    result = {
        "checkpoint": engine.version,
        "pairs": len(pairs),
        "questions": len(every),
        "load_s": round(load_s, 2),
        "torch_threads": torch.get_num_threads(),
        "tactile_frames": engine.model.cfg.tactile.frames,
        "all_questions": _summary(every),
        **{k: _summary(v) for k, v in kinds.items() if v},
        "paper_gpu": PAPER,
    }
    result["meets_paper"] = (
        result["all_questions"]["p50_ms"] <= PAPER["p50_ms"]
        and result["all_questions"]["mean_ms"] <= PAPER["mean_ms"]
    )
    return result
