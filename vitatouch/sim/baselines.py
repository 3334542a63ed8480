"""Baselines for the datasheet: colour histograms vs. frozen-feature linear probes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vitatouch.imageio import load_rgb


def colour_histogram(image: np.ndarray, bins: int = 16) -> np.ndarray:
    """Per-channel normalised histograms, concatenated (3 * bins,)."""
    return (
        np.concatenate(
            [np.bincount(image[..., c].ravel() // (256 // bins), minlength=bins) for c in range(3)]
        ).astype(np.float32)
        / image[..., 0].size
    )


def _tactile_change(tactile: np.ndarray, background: np.ndarray) -> np.ndarray:
    # What the gel shows relative to its own unit's background, amplified around mid-grey: the
    # usual input of tactile learning, and independent of the unit's LED colours.
    diff = tactile.astype(np.int16) - background.astype(np.int16)
    return np.clip(128 + 2 * diff, 0, 255).astype(np.uint8)


def _probe(train_x, train_y, test_x, test_y) -> float:
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if len(set(train_y)) < 2:
        return float(np.mean(np.asarray(test_y) == train_y[0]))
    clf = make_pipeline(StandardScaler(), LogisticRegression(C=0.05, max_iter=2000))
    clf.fit(train_x, train_y)
    return float(clf.score(test_x, test_y))


def run_baselines(out: Path, rows: list[dict], *, batch: int = 32) -> dict:
    """Fit every baseline on the train split and score it on the test split."""
    import torch

    from vitatouch.encoders import efficientnet_lite0, to_tensor

    train = [r for r in rows if r["split"] == "train"]
    test = [r for r in rows if r["split"] == "test"] or [r for r in rows if r["split"] == "val"]
    if not train or not test:
        return {"note": "too few objects for a train/test split; no baselines", "tasks": {}}
    model = efficientnet_lite0(pretrained=True)
    backgrounds: dict[str, np.ndarray] = {}

    def features(subset: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hist, vis, tac = [], [], []
        for i in range(0, len(subset), batch):
            chunk = subset[i : i + batch]
            rgbs = [load_rgb(out / r["rgb"]) for r in chunk]
            tacs = []
            for r in chunk:
                bg_path = r["tactile_background"]
                if bg_path not in backgrounds:
                    backgrounds[bg_path] = load_rgb(out / bg_path)
                raw = load_rgb(out / r["tactile"])
                hist.append(np.concatenate([colour_histogram(rgbs[len(tacs)]), colour_histogram(raw)]))
                tacs.append(_tactile_change(raw, backgrounds[bg_path]))
            with torch.inference_mode():
                vis.append(model.extract_features(to_tensor(rgbs)).mean((2, 3)).numpy())
                tac.append(model.extract_features(to_tensor(tacs)).mean((2, 3)).numpy())
        return np.stack(hist), np.concatenate(vis), np.concatenate(tac)

    h_tr, v_tr, t_tr = features(train)
    h_te, v_te, t_te = features(test)
    results = {}
    for task in ("hardness", "roughness", "defect", "defect_site"):
        y_tr = [r["labels"][task] for r in train]
        y_te = [r["labels"][task] for r in test]
        majority = max(set(y_tr), key=y_tr.count)
        results[task] = {
            "classes": len(set(y_tr) | set(y_te)),
            "majority": float(np.mean(np.asarray(y_te) == majority)),
            "colour_histogram": _probe(h_tr, y_tr, h_te, y_te),
            "vision_probe": _probe(v_tr, y_tr, v_te, y_te),
            "touch_probe": _probe(t_tr, y_tr, t_te, y_te),
            "fused_probe": _probe(np.hstack([v_tr, t_tr]), y_tr, np.hstack([v_te, t_te]), y_te),
        }
    summary = {t: {k: round(v, 3) for k, v in r.items() if k != "classes"} for t, r in results.items()}
    return {
        "note": (
            "Logistic regression fitted on the train split, accuracy on the test "
            f"split ({len(train)} / {len(test)} pairs). Probes use frozen ImageNet "
            "EfficientNet-Lite0 features (tactile: change from the unit's background)."
        ),
        "tasks": results,
        "summary": summary,
    }
