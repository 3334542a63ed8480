"""Confidence calibration across sets of parts (``vitatouch bench calibration``).

Does a recalibration fitted on one set of new parts hold on another? Each named set (a VitaSim
folder, one split or every pair) is read once through the checkpoint: the fused logits before any
recalibration, the answer and the familiarity of every closed-set answer
(:func:`vitatouch.fitting.calibration_logits`). Then each calibration, the checkpoint's own and
one fitted on each set named by ``fits`` (the code ``vitatouch recalibrate`` runs:
:func:`vitatouch.fitting.fit_confidence_calibration`), is read on every set through the
station's confidence path (:func:`vitatouch.inference.recalibrated`, then the familiarity's
tempering, as ``vitatouch eval`` shows it): the expected calibration error, what a perfectly
calibrated model with the same confidences shows by chance, and the spread of the error when
whole objects are resampled (an object's touches are right or wrong together, so a split of few
objects is noisier than its number of answers says).
"""

from __future__ import annotations

import numpy as np
import torch

TASKS = ("hardness", "roughness")


def shown_confidences(got: dict, calibration: dict | None) -> tuple[list[float], list[bool]]:
    """The confidence the station shows for each answer of one task of
    :func:`~vitatouch.fitting.calibration_logits`, under ``calibration``, and whether it is right."""
    from vitatouch.familiarity import temper
    from vitatouch.inference import recalibrated

    confidences, right = [], []
    for z, y, known in zip(got["logits"], got["answers"].tolist(), got["familiarity"], strict=True):
        p = temper(recalibrated(z, calibration), known)
        confidences.append(float(p.max()))
        right.append(int(p.argmax()) == y)
    return confidences, right


def object_spread(
    confidences: list[float], right: list[bool], objects: list[str], *, draws: int = 1000, seed: int = 0
) -> dict[str, float]:
    """The 5th, 50th and 95th percentiles of the expected calibration error over ``draws``
    resamples of whole objects (with replacement, each object's answers together)."""
    from vitatouch.metrics import expected_calibration_error

    rng = np.random.default_rng(seed)
    names = sorted(set(objects))
    index = {name: [i for i, o in enumerate(objects) if o == name] for name in names}
    eces = []
    for _ in range(draws):
        rows = [i for k in rng.integers(len(names), size=len(names)) for i in index[names[k]]]
        eces.append(expected_calibration_error([confidences[i] for i in rows], [right[i] for i in rows]))
    q5, q50, q95 = np.percentile(eces, [5, 50, 95])
    return {"q5": round(float(q5), 4), "median": round(float(q50), 4), "q95": round(float(q95), 4)}


def read(logits: dict[str, dict], objects: dict[str, str], calibration: dict, *, draws: int = 1000) -> dict:
    """Each task's figures on one set under one calibration (meta.json's ``calibration`` form)."""
    from vitatouch.metrics import calibration_noise, expected_calibration_error

    out = {}
    for task in TASKS:
        got = logits.get(task)
        if got is None:
            continue
        conf, right = shown_confidences(got, calibration.get(task))
        ece = expected_calibration_error(conf, right)
        out[task] = {
            "n": len(right),
            "objects": len({objects[p] for p in got["pairs"]}),
            "accuracy": round(sum(right) / len(right), 4),
            "ece": round(ece, 4),
            "chance": calibration_noise(conf, ece),
            "objects_resampled": object_spread(conf, right, [objects[p] for p in got["pairs"]], draws=draws),
        }
    return out


def run(
    sets: dict[str, tuple[str, tuple[str, ...] | None]],
    fits: tuple[str, ...] = (),
    *,
    checkpoint: str | None = None,
    draws: int = 1000,
    quick: bool = False,
) -> dict:
    """``sets``: name -> (VitaSim folder, its splits to read or None for every pair); ``fits``:
    the sets a calibration is also fitted on, each alone or several joined by ``+``. Returns the
    figures and a Markdown table; progress on stderr unless ``quick``."""
    progress = not quick
    from vitatouch.checkpoint import default_checkpoint
    from vitatouch.data import load_pairs
    from vitatouch.errors import VitaTouchError
    from vitatouch.fitting import calibration_logits, fit_confidence_calibration
    from vitatouch.inference import Engine

    if unknown := sorted({s for f in fits for s in f.split("+") if s not in sets}):
        raise VitaTouchError(f"--fit names sets that --sets does not give: {', '.join(unknown)}")
    folder = checkpoint or str(default_checkpoint())
    engine = Engine.load(folder, default_adapter=False)
    shipped = dict(engine.meta.get("calibration", {}))
    logits, objects = {}, {}
    for name, (data, splits) in sets.items():
        pairs = load_pairs(data, splits=splits) if splits else load_pairs(data)
        objects[name] = {p.pair_id: p.object_id for p in pairs}
        logits[name] = calibration_logits(engine, pairs, progress=progress)
    calibrations = {"checkpoint": shipped}
    fitted = {}
    for name in fits:  # "a+b": the sets' answers together
        parts = [logits[s] for s in name.split("+")]
        fitted[name] = fit_confidence_calibration(
            {
                task: {
                    "logits": torch.cat([p[task]["logits"] for p in parts]),
                    "answers": torch.cat([p[task]["answers"] for p in parts]),
                }
                for task in set.intersection(*(set(p) for p in parts))
            }
        )
        calibrations[f"fitted on {name}"] = fitted[name]
    table = {
        cal_name: {name: read(logits[name], objects[name], cal, draws=draws) for name in sets}
        for cal_name, cal in calibrations.items()
    }
    return {
        "checkpoint": folder,
        "sets": {name: {"data": str(d), "splits": list(s) if s else "all"} for name, (d, s) in sets.items()},
        "fitted": {
            name: {
                t: {k: v for k, v in c.items() if k != "confidence_map"} | {"map": "confidence_map" in c}
                for t, c in cal.items()
            }
            for name, cal in fitted.items()
        },
        "read": table,
        "markdown": markdown(table, fits),
    }


def markdown(table: dict, fits: tuple[str, ...]) -> str:
    """One row per calibration, one column per set: ECE hardness / roughness (the set a
    calibration was fitted on in brackets), then each reading's spread over resampled objects."""
    names = list(next(iter(table.values())))

    def cell(figures: dict) -> str:
        return " / ".join(f"{figures[t]['ece']:.3f}" for t in TASKS if t in figures)

    lines = [
        "| calibration | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for cal_name, row in table.items():
        own = cal_name.removeprefix("fitted on ").split("+")
        cells = [f"({cell(row[n])})" if n in own else cell(row[n]) for n in names]
        lines.append(f"| {cal_name} | " + " | ".join(cells) + " |")
    lines += ["", "Per set under the checkpoint's calibration (hardness / roughness):", ""]
    lines += ["| set | answers | objects | accuracy | ECE | chance median (p) | objects resampled, 5-95% |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for name, figures in table["checkpoint"].items():
        f = [figures[t] for t in TASKS if t in figures]
        lines.append(
            f"| {name} | {' / '.join(str(x['n']) for x in f)} | {f[0]['objects'] if f else 0} | "
            + " / ".join(f"{x['accuracy']:.1%}" for x in f)
            + " | "
            + " / ".join(f"{x['ece']:.3f}" for x in f)
            + " | "
            + " / ".join(f"{x['chance']['median']:.3f} ({x['chance']['p']:.2f})" for x in f)
            + " | "
            + " / ".join(f"{x['objects_resampled']['q5']:.3f}-{x['objects_resampled']['q95']:.3f}" for x in f)
            + " |"
        )
    return "\n".join(lines)
