"""How well the familiarity score tells VitaSim from real sensors (``vitatouch bench familiarity``).

Negatives: VitaSim pairs of objects the checkpoint never saw (``--data``: a VitaSim
folder, its test split; else generated: 40 new objects x 5 pairs, seed 101, the
training data's generator). Positives, each real set the project has: the Taxim GelSight ball
presses (touch, with their background), the real DIGIT background frame (touch, its background
estimated) and, where ``../shared/data/real`` (or ``$VITATOUCH_REAL_DATA``) has it, the real
GelSight Mini + phone-RGB billets (both images, no background).

For each set: the AUROC of the pair's score (its highest image score) between VitaSim and the
set, the share flagged unfamiliar, and the same per image. Then, as ``adapt --k K`` would fit
them (:func:`vitatouch.familiarity.fit_familiarity` on the run's examples, all K a class, as
:func:`benchmarks.real.draw_k` draws them), the adapter's references on the billets of all but
one billet in turn, and the share of the held-out billet's pairs now familiar, with the VitaSim
share flagged and the Taxim share still unfamiliar beside it. Then the station's sorter on the
new VitaSim objects, the shipped defect adapter on: the defective parts it passed, and whether a
flag warned of them (:func:`tally_sorting`). Last, the milliseconds a pair's judgement takes
(median).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path


def auroc(negatives: list[float], positives: list[float]) -> float | None:
    """P(a positive scores above a negative), ties counting half (scikit-learn's ROC AUC, the
    Mann-Whitney statistic); None without both kinds."""
    if not negatives or not positives:
        return None
    from sklearn.metrics import roc_auc_score

    scores = [*negatives, *positives]
    return round(float(roc_auc_score([0] * len(negatives) + [1] * len(positives), scores)), 4)


def _vitasim(quick: bool, given: str | Path | None = None):
    from vitatouch.data import load_pairs
    from vitatouch.sim.writer import SimConfig, write_dataset

    if given:
        return load_pairs(given, splits=("test",)), None, f"{Path(given).name} (test split)"
    tmp = tempfile.TemporaryDirectory(prefix="vitatouch-bench-familiarity-")
    n = 6 if quick else 40
    write_dataset(
        Path(tmp.name), SimConfig(objects=n, pairs_per_object=5, seed=101, baselines=False), progress=False
    )
    return load_pairs(tmp.name), tmp, f"generated: {n} new objects x 5 pairs, seed 101"


REPO = Path(__file__).resolve().parents[1]


def _real_sets(quick: bool) -> tuple[dict[str, list[tuple]], dict[str, str]]:
    """Each real set's rows (rgb, tactile, background, group, label) and where it was read."""
    import csv

    from benchmarks import real_data_dir
    from vitatouch.imageio import load_rgb

    shared = real_data_dir()
    copies = REPO / "tests" / "data" / "real"  # the MIT captures the tests keep

    def first(*names: str) -> Path | None:
        for root in (shared, copies):
            if root is not None and (root / names[0]).exists():
                return root
        return None

    sets: dict[str, list[tuple]] = {}
    where: dict[str, str] = {}
    if root := first("taxim_ball_presses"):
        folder = root / "taxim_ball_presses"
        bg = load_rgb(folder / "background_f0.png")
        frames = sorted(folder.glob("press_*.png"))[: 8 if quick else None]
        sets["taxim_gelsight"] = [(None, load_rgb(f), bg, f.stem, None) for f in frames]
        where["taxim_gelsight"] = f"{folder.name}: {len(frames)} presses, touch only"
    if root := first("digit_background"):
        frame = load_rgb(root / "digit_background" / "bg_digit_240_320.jpg")
        sets["digit"] = [(None, frame, None, "bg", None)]
        where["digit"] = "digit_background: 1 frame, touch only, background estimated"
    billets = shared / "billets_gsmini_dev" if shared is not None else None
    if billets is not None and (billets / "manifest.csv").is_file():
        with open(billets / "manifest.csv", newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))[: 16 if quick else None]
        sets["billets_gsmini"] = [
            (
                load_rgb(billets / r["rgb"]),
                load_rgb(billets / r["tactile"]),
                None,
                r["billet"],
                r["roughness"],
            )
            for r in rows
        ]
        where["billets_gsmini"] = f"billets_gsmini_dev: {len(rows)} pairs, RGB + touch, no background"
    return sets, where


def _images_of(features: dict) -> tuple[str, ...]:
    return tuple(m for m in ("vision", "tactile") if m in features)


def _pair_scores(judged: list[dict | None]) -> list[float]:
    from vitatouch.familiarity import worst_score

    return [worst_score(j) for j in judged if j]


def _image_scores(judged: list[dict | None], image: str) -> list[float]:
    return [j["images"][image]["score"] for j in judged if j and image in j["images"]]


def _flagged(scores: list[float]) -> float | None:
    return round(sum(s > 1 for s in scores) / len(scores), 4) if scores else None


PASS = "pass to the next station"


def tally_sorting(outcomes: list[dict]) -> dict:
    """The sorter's outcomes on pairs whose truth is known (``outcomes``: each ``{"defective":
    bool, "sort": str, "familiar": bool | None, "material": str | None}``): the defective parts
    it passed (a miss no flag warned of: issue 54, 7, a dented polypropylene part read "NORMAL,
    pass"), the normal parts it rejected, those held, and the misses by material."""
    defective = [o for o in outcomes if o["defective"]]
    normal = [o for o in outcomes if not o["defective"]]
    missed = [o for o in defective if o["sort"] == PASS]
    by_material: dict[str, list[int]] = {}
    for o in defective:
        counts = by_material.setdefault(str(o.get("material") or "-"), [0, 0])
        counts[0] += o["sort"] == PASS
        counts[1] += 1

    def share(part: list, of: list) -> float | None:
        return round(len(part) / len(of), 4) if of else None

    return {
        "pairs": len(outcomes),
        "defective": len(defective),
        "defective_passed": len(missed),
        "defective_passed_share": share(missed, defective),
        "defective_passed_unflagged": sum(o["familiar"] is not False for o in missed),
        "normal_rejected": sum(o["sort"] == "reject bin" for o in normal),
        "held": sum(o["sort"] not in (PASS, "reject bin") for o in outcomes),
        "held_unfamiliar": sum(o["familiar"] is False for o in outcomes),
        "misses_by_material": {
            m: {"passed": c[0], "of": c[1]} for m, c in sorted(by_material.items()) if c[0]
        },
    }


def _sorting_misses(checkpoint: str | None, pairs) -> dict:
    """The station's own verdict (:meth:`app.services.Station.verdict`, the shipped default
    adapter on) on each pair of ``pairs`` that has a ``defect_presence`` label, tallied by
    :func:`tally_sorting`; ``{"skipped": why}`` where the checkpoint has no defect adapter."""
    from app.services import Station

    labelled = [p for p in pairs if p.labels.get("defect_presence") in ("Normal", "Defective")]
    if not labelled:
        return {"skipped": "no pair has a defect_presence label"}
    with tempfile.TemporaryDirectory(prefix="vitatouch-bench-sorting-") as tmp:
        station = Station(Path(tmp) / "data", checkpoint=checkpoint, spawn_workers=False)
        try:
            if "defect" not in station.engine.tasks:
                return {"skipped": "the checkpoint has no defect adapter: the sorter holds every part"}
            outcomes = []
            for p in labelled:
                ins = station.start(
                    None,
                    str(p.rgb) if p.rgb else None,
                    str(p.tactile) if p.tactile else None,
                    background_path=str(p.tactile_background) if p.tactile_background else None,
                    part=p.object_id,
                )
                v = station.verdict(None, ins)
                outcomes.append(
                    {
                        "defective": p.labels["defect_presence"] == "Defective",
                        "sort": v["sort"],
                        "familiar": v.get("familiar"),
                        "material": p.labels.get("material_name"),
                    }
                )
            return {"adapter": station.engine.adapter_id, **tally_sorting(outcomes)}
        finally:
            station.close()


def run(
    *,
    quick: bool = False,
    checkpoint: str | None = None,
    ks: tuple[int, ...] = (10,),
    seed: int = 0,
    data: str | Path | None = None,
) -> dict:
    """The figures as a dict (``markdown`` holds the tables). ``ks``: the largest is the K
    examples a class the adaptation's familiarity is fitted on; ``data``: a VitaSim folder of
    unseen objects (its test split), else generated."""
    k = max(ks)
    from benchmarks.real import draw_k
    from vitatouch.errors import VitaTouchError
    from vitatouch.evaluate import image_features, pair_image_features
    from vitatouch.familiarity import fit_familiarity, judge
    from vitatouch.inference import Engine

    engine = Engine.load(checkpoint, default_adapter=False)
    model, known = engine.model, engine.model_familiarity
    if known is None:
        raise VitaTouchError(
            f"checkpoint {engine.meta.get('id')} has no familiarity references "
            "(fit them: vitatouch familiarity --data DIR)"
        )
    sim_pairs, tmp, sim_what = _vitasim(quick, data)
    try:
        sim_feats = pair_image_features(model, sim_pairs)
        # The parts the station passed that were defective, on the same new objects (issue 54, 7b).
        sorting = _sorting_misses(checkpoint, sim_pairs)
    finally:
        if tmp is not None:
            tmp.cleanup()
    mods = [_images_of(f) for f in sim_feats]
    sim_judged = [judge(f, m, known) for f, m in zip(sim_feats, mods, strict=True)]
    sim_scores = _pair_scores(sim_judged)
    real, where = _real_sets(quick)
    feats = {name: image_features(model, [r[:3] for r in rows]) for name, rows in real.items()}
    sets = {}
    for name, rows in real.items():
        judged = [judge(f, _images_of(f), known) for f in feats[name]]
        entry = {
            "what": where[name],
            "n": len(rows),
            "auroc": auroc(sim_scores, _pair_scores(judged)),
            "flagged": _flagged(_pair_scores(judged)),
            "median_score": round(statistics.median(_pair_scores(judged)), 2),
        }
        for image in ("vision", "tactile"):
            got = _image_scores(judged, image)
            if got:
                entry[image] = {
                    "auroc": auroc(_image_scores(sim_judged, image), got),
                    "flagged": _flagged(got),
                }
        sets[name] = entry

    # After adapting on the billets: the adapter's references, fitted as a run fits them.
    adapted = []
    if "billets_gsmini" in real:
        rows = [{"_i": i, "billet": r[3], "roughness": r[4]} for i, r in enumerate(real["billets_gsmini"])]
        classes = sorted({r["roughness"] for r in rows})
        for g in sorted({r["billet"] for r in rows}):
            drawn = draw_k([r for r in rows if r["billet"] != g], "roughness", classes, k, seed)
            if drawn is None:
                adapted.append({"held_out": g, "skipped": f"fewer than {k} of a class elsewhere"})
                continue
            fitted = [feats["billets_gsmini"][r["_i"]] for r in drawn]
            adapter = fit_familiarity(fitted, source="adapter")

            def share(fs: list[dict], adapter=adapter) -> float:
                js = [judge(f, _images_of(f), known, adapter) for f in fs]
                return round(sum(j["familiar"] for j in js) / len(js), 4)

            held = [feats["billets_gsmini"][r["_i"]] for r in rows if r["billet"] == g]
            adapted.append(
                {
                    "held_out": g,
                    "k": k,
                    "fitted_on": len(fitted),
                    "held_out_familiar": share(held),
                    "vitasim_flagged": round(1 - share(sim_feats), 4),
                    "taxim_still_unfamiliar": (
                        round(1 - share(feats["taxim_gelsight"]), 4) if "taxim_gelsight" in feats else None
                    ),
                }
            )
    # What judging a pair costs (both images; features already pooled by the encoding).
    times = []
    for f, m in zip(sim_feats * (1 if quick else 3), mods * (1 if quick else 3), strict=True):
        t0 = time.perf_counter()
        judge(f, m, known)
        times.append((time.perf_counter() - t0) * 1000)
    result = {
        "checkpoint": engine.revision,
        "vitasim": {"what": sim_what, "n": len(sim_scores), "flagged": _flagged(sim_scores)},
        "sets": sets,
        "after_adapting_on_billets": adapted,
        "sorting_new_objects": sorting,
        "judge_ms_p50": round(statistics.median(times), 3),
        "targets": {"auroc": 0.95, "vitasim_flagged_at_most": 0.05, "held_out_billets_familiar": 0.9},
    }
    result["markdown"] = markdown(result)
    return result


def markdown(r: dict) -> str:
    def pct(x) -> str:
        return "-" if x is None else f"{100 * x:.1f}%"

    lines = [
        f"VitaSim ({r['vitasim']['what']}): {r['vitasim']['n']} pairs, {pct(r['vitasim']['flagged'])} "
        "flagged unfamiliar.",
        "",
        "| real set | pairs | AUROC vs VitaSim | flagged | median score | RGB AUROC | touch AUROC |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in r["sets"].items():
        rgb = s.get("vision", {}).get("auroc")
        touch = s.get("tactile", {}).get("auroc")
        lines.append(
            f"| {name} | {s['n']} | {s['auroc']} | {pct(s['flagged'])} | {s['median_score']} | "
            f"{'-' if rgb is None else rgb} | {'-' if touch is None else touch} |"
        )
    if r["after_adapting_on_billets"]:
        lines += [
            "",
            "| held-out billet | K | fitted on | held-out pairs familiar | VitaSim flagged "
            "| Taxim still unfamiliar |",
            "|---|---|---|---|---|---|",
        ]
        for a in r["after_adapting_on_billets"]:
            if "skipped" in a:
                lines.append(f"| {a['held_out']} | - | - | {a['skipped']} | - | - |")
                continue
            lines.append(
                f"| {a['held_out']} | {a['k']} | {a['fitted_on']} | {pct(a['held_out_familiar'])} | "
                f"{pct(a['vitasim_flagged'])} | {pct(a['taxim_still_unfamiliar'])} |"
            )
    srt = r.get("sorting_new_objects") or {}
    if "skipped" in srt:
        lines += ["", f"Sorting the new objects: skipped ({srt['skipped']})."]
    elif srt:
        by = ", ".join(f"{m} {c['passed']} of {c['of']}" for m, c in srt["misses_by_material"].items())
        lines += [
            "",
            f"Sorting the new objects (adapter {srt['adapter']}): {srt['defective_passed']} of "
            f"{srt['defective']} defective pairs passed ({pct(srt['defective_passed_share'])}; "
            f"{srt['defective_passed_unflagged']} of them not flagged unfamiliar)"
            + (f" [{by}]" if by else "")
            + f"; {srt['normal_rejected']} normal pairs rejected; {srt['held']} of {srt['pairs']} held "
            f"({srt['held_unfamiliar']} as unfamiliar).",
        ]
    lines += ["", f"Judging a pair: {r['judge_ms_p50']} ms (median)."]
    return "\n".join(lines)
