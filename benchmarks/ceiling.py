"""What the data allows: supervised ceilings on the splits the targets are judged on.

``vitatouch bench ceiling`` trains plain supervised models with more freedom and far more labels
than the paper's design permits, to tell a model that falls short of a target from data that
cannot reach it:

- **properties**: two EfficientNet-Lite0 encoders (the RGB image, and the touch difference the
  model reads), both fine-tuned end to end from ImageNet (the paper freezes vision), with heads for
  hardness, roughness and the material, on the default VitaSim set's training split; accuracy on
  its validation and test splits (held-out objects) after each epoch. Where the set has press
  clips, the same reference is trained twice on the same split and seed: on one frame (the
  deepest), and on the press (the frames the model reads, ``select_frames``: each through the
  touch encoder, with a learnt embedding of its position in the press, pooled beside the deepest
  frame's own feature).
  Data: ``--property-data``, else ``vitatouch sim``'s default set (seed 0) generated into a
  temporary folder.
- **defects**: EfficientNet-Lite0 on the touch difference at the frame's full size, fine-tuned end
  to end for defect presence on every labelled pair there is (the ``bench adapt`` defect set's
  train and validation pairs plus the whole property set), tested on the defect set's held-out
  pairs: balanced accuracy and AUROC after each epoch. Data: ``--defect-data``, else generated as
  ``bench adapt`` does. And the same on each product line alone
  (``defects_lines``): trained on the line's training and validation parts, tested on the
  held-out parts ``bench adapt`` tests on (``--lines``: which lines, default ``bench adapt``'s
  four; ``--lines-dir`` keeps their sets); with ``--source difference,deformation`` again on
  VitaSim's ground-truth gel deformation of
  the same touches (``defects_lines_deformation``), where the sensor's optics lose nothing. On the same
  lines, the mixed-data reference's encoder, frozen, is probed few-shot on ``bench adapt``'s own
  K examples beside the ImageNet encoder (``line_probes``): does an encoder trained to see
  defects elsewhere let a few examples find a line's?

Few-shot adaptation reads frozen features from 5-50 examples a class, so it cannot pass what
full supervision of the encoder reaches on the same pairs.
"""

from __future__ import annotations

import random
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _property_data(quick: bool = False, given: str | Path | None = None) -> tuple[Path, object]:
    """The property set: ``given`` (``--property-data``), else generated (the default set, or
    a small one for ``quick``); the second value is the temporary folder to clean up, or None."""
    if given:
        return Path(given), None
    from vitatouch.sim.writer import SimConfig, write_dataset

    tmp = tempfile.TemporaryDirectory(prefix="vitatouch-bench-ceiling-")
    out = Path(tmp.name) / "default"
    small = {"objects": 12, "pairs_per_object": 3} if quick else {}
    write_dataset(out, SimConfig(seed=0, baselines=False, **small), progress=False)
    return out, tmp


def _touch(data: Path, row: dict, size: tuple[int, int]) -> np.ndarray:
    """The touch difference the model reads, resized to ``size`` (width, height)."""
    import cv2

    from benchmarks.defect_sets import background
    from vitatouch.imageio import load_rgb
    from vitatouch.tactile.difference import difference_image

    image = difference_image(load_rgb(data / row["tactile"]), background(data, row))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _press(data: Path, row: dict, size: tuple[int, int], frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The touch differences of the frames the model reads of a pair's press clip, padded at the
    front to ``frames`` by repeating the first (F, H, W, 3), and their positions counted back
    from the deepest frame (F,); a pair without a clip gives its one frame at position 0."""
    import cv2

    from benchmarks.defect_sets import background
    from vitatouch.tactile.clip import read_clip, select_frames
    from vitatouch.tactile.difference import difference_image

    if not row.get("tactile_clip"):
        return np.repeat(_touch(data, row, size)[None], frames, 0), np.zeros(frames, np.int64)
    clip, rest = read_clip(data / row["tactile_clip"]), background(data, row)
    chosen, positions = select_frames(clip.frames, frames)
    ims = [
        cv2.resize(difference_image(clip.frames[i], rest), size, interpolation=cv2.INTER_AREA)
        for i in chosen
    ]
    pad = frames - len(ims)
    return np.stack([ims[0]] * pad + ims), np.array([positions[0]] * pad + positions, np.int64)


#: What the per-line defect reference reads (:func:`line_defects`): the touch difference the
#: model reads, or VitaSim's ground-truth gel deformation (no optics, no noise, no markers).
SOURCES = ("difference", "deformation")


def deformation_image(height_mm: np.ndarray) -> np.ndarray:
    """A gel deformation map (mm) as an RGB uint8 image an ImageNet encoder can read: its detail
    (the map less its 8-pixel Gaussian blur, 1/1500 mm a level about 128), its depth (1/600 mm
    a level) and its Laplacian (1/4000 a level about 128). Each channel clips: a pit or crack
    deeper than the grit saturates, as a defect should."""
    import cv2

    h = np.nan_to_num(height_mm.astype(np.float32))
    detail = h - cv2.GaussianBlur(h, (0, 0), 8)
    curv = cv2.Laplacian(h, cv2.CV_32F)
    img = np.stack([128 + detail * 1500, h * 600, 128 + curv * 4000], -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _deformation(data: Path, row: dict, size: tuple[int, int]) -> np.ndarray:
    """A pair's ground-truth gel deformation (``heightmaps/<pair>.npy``, written by ``vitatouch
    sim --heightmaps``) as :func:`deformation_image` draws it, resized to ``size``."""
    import cv2

    path = data / "heightmaps" / f"{row['pair_id']}.npy"
    if not path.is_file():
        from vitatouch.errors import VitaTouchError

        raise VitaTouchError(
            f"{path} is missing: the deformation reference needs a set written with --heightmaps"
        )
    return cv2.resize(deformation_image(np.load(path)), size, interpolation=cv2.INTER_AREA)


def _reader(source: str):
    """How a pair's touch is read for ``source`` (:data:`SOURCES`): ``(data, row, size)`` to an
    RGB uint8 image."""
    return {"difference": _touch, "deformation": _deformation}[source]


def _rgb(data: Path, row: dict, size: tuple[int, int]) -> np.ndarray:
    import cv2

    from vitatouch.imageio import load_rgb

    return cv2.resize(load_rgb(data / row["rgb"]), size, interpolation=cv2.INTER_AREA)


def _batch(images: np.ndarray, idx: np.ndarray, rng: random.Random | None, vflip: bool):
    """ImageNet-normalised tensors of ``images[idx]``; with ``rng``, random flips."""
    import torch

    from vitatouch.encoders import normalise

    b = images[idx].copy()
    if rng is not None:
        for i in range(len(b)):
            if rng.random() < 0.5:
                b[i] = b[i][:, ::-1]
            if vflip and rng.random() < 0.5:  # a touch has no up; a camera view has
                b[i] = b[i][::-1]
    return normalise(torch.from_numpy(np.ascontiguousarray(b)))


def properties(
    data: Path, *, quick: bool = False, epochs: int = 6, size: int = 224, seed: int = 0, frames: int = 1
) -> dict:
    """Hardness, roughness and material with both encoders trained (see the module's text);
    ``frames`` > 1 reads that many frames of each pair's press clip."""
    import torch

    from benchmarks.defect_sets import pair_rows
    from vitatouch.encoders import efficientnet_lite0
    from vitatouch.tactile.clip import MAX_POSITIONS

    torch.manual_seed(seed)
    rng, nprng = random.Random(seed), np.random.default_rng(seed)
    rows = pair_rows(data)
    splits = {s: [r for r in rows if r["split"] == s] for s in ("train", "val", "test")}
    if quick:
        splits = {s: v[:12] for s, v in splits.items()}
        epochs, size = 1, 64
    tasks = {
        "hardness": sorted({r["labels"]["hardness"] for r in rows}),
        "roughness": sorted({r["labels"]["roughness"] for r in rows}),
        "material": sorted({r["labels"]["material_name"] for r in rows}),
    }
    wh = (size, size)
    images, positions = {}, {}
    for s, v in splits.items():
        images[s] = {"vision": np.stack([_rgb(data, r, wh) for r in v])}
        if frames == 1:
            images[s]["tactile"] = np.stack([_touch(data, r, wh) for r in v])
        else:
            press = [_press(data, r, wh, frames) for r in v]
            images[s]["tactile"] = np.stack([p[0] for p in press])  # (N, F, H, W, 3)
            positions[s] = np.stack([p[1] for p in press])
    truth = {
        s: {t: np.array([c.index(r["labels"][_key(t)]) for r in v]) for t, c in tasks.items()}
        for s, v in splits.items()
    }

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.enc = torch.nn.ModuleDict({m: efficientnet_lite0() for m in ("vision", "tactile")})
            self.drop = torch.nn.Dropout(0.3)
            width = 2 * 1280 if frames == 1 else 3 * 1280  # a press: its deepest frame and the press pooled
            self.position = torch.nn.Embedding(MAX_POSITIONS, 1280) if frames > 1 else None
            if self.position is not None:
                torch.nn.init.zeros_(self.position.weight)
            self.heads = torch.nn.ModuleDict({t: torch.nn.Linear(width, len(c)) for t, c in tasks.items()})

        def forward(self, xs: dict) -> dict:
            parts = [self.enc["vision"].extract_features(xs["vision"]).mean((2, 3))]
            if self.position is None:
                parts.append(self.enc["tactile"].extract_features(xs["tactile"]).mean((2, 3)))
            else:
                b = xs["positions"].shape[0]
                f = self.enc["tactile"].extract_features(xs["tactile"]).mean((2, 3)).view(b, frames, -1)
                parts += [f[:, -1], (f + self.position(xs["positions"])).mean(1)]
            return {t: h(self.drop(torch.cat(parts, 1))) for t, h in self.heads.items()}

    net = Net()
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4, weight_decay=0.01)

    def inputs(split: str, idx: np.ndarray, train: bool) -> dict:
        xs = {"vision": _batch(images[split]["vision"], idx, rng if train else None, vflip=False)}
        if frames == 1:
            xs["tactile"] = _batch(images[split]["tactile"], idx, rng if train else None, vflip=True)
        else:  # the frames of one press flipped alike
            press = images[split]["tactile"][idx]
            if train:
                press = press.copy()
                for i in range(len(press)):
                    if rng.random() < 0.5:
                        press[i] = press[i][:, :, ::-1]
                    if rng.random() < 0.5:
                        press[i] = press[i][:, ::-1]
            flat = press.reshape(-1, *press.shape[2:])
            xs["tactile"] = _batch(flat, np.arange(len(flat)), None, vflip=True)
            xs["positions"] = torch.from_numpy(positions[split][idx])
        return xs

    def accuracy(split: str) -> dict:
        net.eval()
        n = len(splits[split])
        with torch.no_grad():
            outs = [net(inputs(split, np.arange(i, min(i + 32, n)), False)) for i in range(0, n, 32)]
        return {
            t: round(float((torch.cat([o[t] for o in outs]).argmax(1).numpy() == truth[split][t]).mean()), 3)
            for t in tasks
        }

    history, t0 = [], time.perf_counter()
    for epoch in range(1, epochs + 1):
        net.train()
        order = nprng.permutation(len(splits["train"]))
        for i in range(0, len(order), 16):
            idx = order[i : i + 16]
            out = net(inputs("train", idx, True))
            loss = sum(
                torch.nn.functional.cross_entropy(out[t], torch.from_numpy(truth["train"][t][idx]))
                for t in tasks
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
        history.append(
            {
                "epoch": epoch,
                "val": accuracy("val"),
                "test": accuracy("test"),
                "wall_s": round(time.perf_counter() - t0),
            }
        )
        print(f"bench ceiling: properties, epoch {epoch}: {history[-1]}", file=sys.stderr, flush=True)
    best_val = {t: max(history, key=lambda h, t=t: h["val"][t]) for t in tasks}
    return {
        "pairs": {s: len(v) for s, v in splits.items()},
        "frames": frames,
        "size": size,
        "epochs": history,
        # test accuracy at the epoch that validation picks (what a run could report), and
        # the best epoch on test itself (optimistic: chosen on the figures it reports)
        "test_at_best_val": {t: best_val[t]["test"][t] for t in tasks},
        "test_max_over_epochs": {t: max(h["test"][t] for h in history) for t in tasks},
    }


def _objects(pairs: list[tuple[Path, dict]]) -> list[str]:
    """The objects of (dataset folder, row) pairs, as "folder/object_id"."""
    return sorted({f"{d.name}/{r['object_id']}" for d, r in pairs})


def _key(task: str) -> str:
    return "material_name" if task == "material" else task


def _presence(
    train: list[tuple[Path, dict]],
    test: list[tuple[Path, dict]],
    *,
    quick: bool,
    epochs: int,
    seed: int,
    label: str,
    source: str = "difference",
):
    """EfficientNet-Lite0 fine-tuned end to end on the touch difference at the frame's full size
    (or, ``source="deformation"``, on the ground-truth gel deformation: :func:`_deformation`)
    for defect presence on ``train`` (dataset folder, row) pairs, scored on ``test`` after each
    epoch: balanced accuracy and AUROC. Returns (the figures, the trained network)."""
    import torch
    from sklearn.metrics import balanced_accuracy_score, roc_auc_score

    from vitatouch.encoders import efficientnet_lite0

    torch.manual_seed(seed)
    rng, nprng = random.Random(seed), np.random.default_rng(seed)
    wh = (320, 240)  # the GelSight Mini frame's size (width, height)
    objects = {"train": _objects(train), "test": _objects(test)}  # all of them, before quick's cut
    if quick:  # a few pairs of each set, small frames, one epoch
        train, test, epochs, wh = train[:8] + train[-8:], test[:8], 1, (80, 60)
    read = _reader(source)
    x_train = np.stack([read(d, r, wh) for d, r in train])
    x_test = np.stack([read(d, r, wh) for d, r in test])
    y_train = np.array([r["labels"]["defect"] != "Normal" for _, r in train], dtype=np.float32)
    y_test = np.array([r["labels"]["defect"] != "Normal" for _, r in test], dtype=np.float32)

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.enc = efficientnet_lite0()
            self.head = torch.nn.Linear(2 * 1280, 1)

        def forward(self, x):
            f = self.enc.extract_features(x)  # mean and max: a small defect is a local peak
            return self.head(torch.cat([f.mean((2, 3)), f.amax((2, 3))], 1)).squeeze(1)

    net = Net()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-4, weight_decay=0.01)
    share = float(y_train.mean()) if len(y_train) else 0.5
    pos_weight = torch.tensor((1 - share) / share if 0 < share < 1 else 1.0)

    def scores() -> np.ndarray:
        net.eval()
        with torch.no_grad():
            out = [
                torch.sigmoid(net(_batch(x_test, np.arange(i, min(i + 32, len(x_test))), None, True)))
                for i in range(0, len(x_test), 32)
            ]
        return torch.cat(out).numpy()

    history, t0 = [], time.perf_counter()
    for epoch in range(1, epochs + 1):
        net.train()
        order = nprng.permutation(len(x_train))
        for i in range(0, len(order), 16):
            idx = order[i : i + 16]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                net(_batch(x_train, idx, rng, True)),
                torch.from_numpy(y_train[idx]),
                pos_weight=pos_weight,
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
        p = scores()
        two = len(set(y_test.tolist())) == 2
        history.append(
            {
                "epoch": epoch,
                "balanced_accuracy": round(float(balanced_accuracy_score(y_test, p > 0.5)), 3),
                "auroc": round(float(roc_auc_score(y_test, p)), 3) if two else None,
                "wall_s": round(time.perf_counter() - t0),
            }
        )
        print(f"bench ceiling: {label}, epoch {epoch}: {history[-1]}", file=sys.stderr, flush=True)
    return {
        "source": source,
        "train_pairs": len(train),
        "train_defective": int(y_train.sum()),
        "train_objects": objects["train"],
        "test_pairs": len(test),
        "test_defective": int(y_test.sum()),
        "test_objects": objects["test"],
        "frame": list(wh),
        "epochs": history,
        # no validation split here: the last epoch, and the best one on test (optimistic)
        "balanced_accuracy_last": history[-1]["balanced_accuracy"],
        "balanced_accuracy_max_over_epochs": max(h["balanced_accuracy"] for h in history),
        "paper_two_categories_k5": 0.9,
    }, net


def _pooled(encoder, images: np.ndarray) -> np.ndarray:
    """Mean- and max-pooled features (N, 2560) of an EfficientNet-Lite0 over touch differences."""
    import torch

    encoder.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(images), 32):
            f = encoder.extract_features(_batch(images, np.arange(i, min(i + 32, len(images))), None, True))
            out.append(torch.cat([f.mean((2, 3)), f.amax((2, 3))], 1).numpy())
    return np.concatenate(out)


def _line_probes(
    encoders: dict, lines: dict[str, Path], ks: tuple[int, ...], wh: tuple[int, int], read=None
) -> dict:
    """Few-shot defect presence on each product line read from each encoder's frozen features:
    a logistic probe (standardised, C=0.1, classes balanced) on ``bench adapt``'s own K examples
    a class (its training and validation examples of the cell), scored on its balanced test pairs
    (balanced accuracy). Says whether a touch encoder trained to see defects elsewhere lets a few
    examples find a line's defects, where the ImageNet one does not. ``lines``: each line's set;
    ``read``: how a pair's touch is read (default :func:`_touch`, the touch difference)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from benchmarks.defect_sets import balanced_test, pair_rows, split_k

    out: dict = {}
    for line, data in lines.items():
        rows = pair_rows(data)
        pool = [r for r in rows if r["split"] != "test"]
        test = balanced_test([r for r in rows if r["split"] == "test"], "defect_presence", seed=0)
        fits = {}
        for k in ks:
            fit, check = split_k(pool, "defect_presence", k, seed=k)
            fits[k] = fit + check
        needed = {r["pair_id"]: r for rs in (*fits.values(), test) for r in rs}
        ids = sorted(needed)
        at = {pid: n for n, pid in enumerate(ids)}
        images = np.stack([(read or _touch)(data, needed[pid], wh) for pid in ids])

        def y(rs: list[dict]) -> np.ndarray:
            return np.array([r["labels"]["defect_presence"] != "Normal" for r in rs])

        out[line] = {"test_pairs": len(test)}
        for name, encoder in encoders.items():
            feats = _pooled(encoder, images)
            scores = {}
            for k, fit in fits.items():
                if len(set(y(fit).tolist())) < 2:
                    scores[f"k{k}"] = None  # a class without examples: nothing to fit
                    continue
                probe = make_pipeline(
                    StandardScaler(), LogisticRegression(C=0.1, max_iter=2000, class_weight="balanced")
                )
                probe.fit(feats[[at[r["pair_id"]] for r in fit]], y(fit))
                guess = probe.predict(feats[[at[r["pair_id"]] for r in test]])
                scores[f"k{k}"] = round(float(balanced_accuracy_score(y(test), guess)), 3)
            out[line][name] = scores
            print(f"bench ceiling: few-shot probes on {line}, {name}: {scores}", file=sys.stderr, flush=True)
    return out


def defects(
    prop_data: Path,
    *,
    quick: bool = False,
    epochs: int = 8,
    seed: int = 0,
    probe_lines: dict[str, Path] | None = None,
    sets: dict | None = None,
) -> dict:
    """Defect presence from touch alone, on every labelled pair (see the module's text); with
    ``probe_lines`` (line name: its set), also few-shot probes on each of those lines from the
    trained encoder's frozen features beside the ImageNet encoder's (``line_probes``,
    :func:`_line_probes`). ``sets``: ``defect_data`` and ``lines_dir`` as
    :func:`benchmarks.defect_sets.defect_set` takes them."""
    sets = sets or {}
    from benchmarks.defect_sets import defect_set, pair_rows

    defect_data, tmp_d = defect_set(defect_data=sets.get("defect_data"), lines_dir=sets.get("lines_dir"))
    try:
        d_rows = pair_rows(defect_data)
        test = [(defect_data, r) for r in d_rows if r["split"] == "test"]
        held = {(defect_data.resolve(), r["object_id"]) for _, r in test}
        # Every other labelled pair trains, but never one of a test object (the two sets may be
        # the same folder, or overlap, when given by the environment).
        train = [
            (d, r)
            for d, rows in (
                (defect_data, [r for r in d_rows if r["split"] != "test"]),
                (prop_data, pair_rows(prop_data)),
            )
            for r in rows
            if (d.resolve(), r["object_id"]) not in held
        ]
        result, net = _presence(train, test, quick=quick, epochs=epochs, seed=seed, label="defects")
        if probe_lines:
            from vitatouch.encoders import efficientnet_lite0

            result["line_probes"] = _line_probes(
                {"imagenet": efficientnet_lite0(), "trained_on_defects": net.enc},
                probe_lines,
                (2,) if quick else (5, 15, 50),
                tuple(result["frame"]),
            )
        return result
    finally:
        if tmp_d is not None:
            tmp_d.cleanup()


def line_defects(
    line: str,
    data: Path,
    *,
    quick: bool = False,
    epochs: int = 8,
    seed: int = 0,
    source: str = "difference",
) -> dict:
    """Defect presence from touch alone on one product line: trained on every pair of the line's
    training and validation parts (the pool ``bench adapt`` draws its K examples from, 20 to 70
    times a few-shot run's), tested on its held-out parts, the pairs ``bench adapt`` tests on.
    Whether a touch encoder trained on the line's own surface can see its defects at all.
    ``data``: the line's set (``benchmarks.defect_sets.defect_set``). ``source="deformation"`` reads
    VitaSim's ground-truth gel deformation instead of the frame (the set written with
    heightmaps, :func:`_deformation_set`): what a reader would reach if the sensor's optics
    lost nothing, which tells the frame's limit from the geometry's."""
    from benchmarks.defect_sets import pair_rows

    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}: {', '.join(SOURCES)}")
    rows = pair_rows(data)
    train = [(data, r) for r in rows if r["split"] != "test"]
    test = [(data, r) for r in rows if r["split"] == "test"]
    label = f"defects on {line}" + ("" if source == "difference" else f" ({source})")
    return {
        "line": line,
        **_presence(train, test, quick=quick, epochs=epochs, seed=seed, label=label, source=source)[0],
    }


def _deformation_set(line: str, data: Path) -> tuple[Path, object]:
    """The line's set with its ground-truth deformation maps: ``data`` itself where it has every
    pair's map, else the same set written again with them into a temporary folder (about 260 MB
    for ``bench adapt``'s 840 pairs): its datasheet's seed, size and sensor units give the same
    parts, touches, labels and splits (checked), since the maps draw nothing at random.

    Raises:
        VitaTouchError: the set's datasheet is unreadable, or the set written again differs.
    """
    import json

    from benchmarks.defect_sets import pair_rows
    from vitatouch.errors import VitaTouchError
    from vitatouch.sim.writer import SimConfig, write_dataset

    rows = pair_rows(data)
    if all((data / "heightmaps" / f"{r['pair_id']}.npy").is_file() for r in rows):
        return data, None
    try:
        sheet = json.loads((data / "datasheet.json").read_text())
        cfg = SimConfig(
            objects=int(sheet["objects"]), pairs_per_object=int(sheet["pairs_per_object"]),
            seed=int(sheet["seed"]), sensor=str(sheet["sensor"]), sensor_units=int(sheet["sensor_units"]),
            defect_rate=float(sheet["defect_rate"]), baselines=False, clips=False, heightmaps=True,
            line=line,
        )  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise VitaTouchError(
            f"{data}: cannot tell how the set was made ({exc}); write it with --heightmaps"
        ) from None
    tmp = tempfile.TemporaryDirectory(prefix="vitatouch-bench-ceiling-")
    out = Path(tmp.name) / line
    write_dataset(out, cfg, progress=False)

    def key(rs: list[dict]) -> list:
        return [(r["pair_id"], r["split"], r["labels"]["defect_site"]) for r in rs]

    first = rows[0]["tactile"] if rows else None
    same_frame = first is None or (out / first).read_bytes() == (data / first).read_bytes()
    if key(pair_rows(out)) != key(rows) or not same_frame:
        tmp.cleanup()
        raise VitaTouchError(
            f"{data}: written again with heightmaps, the set differs; write it with --heightmaps"
        )
    return out, tmp


def _line_reading(line: str, folder: Path, source: str, fn):
    """``fn(data)`` on the line's set as ``source`` needs it: ``folder`` itself for the frame,
    the set with its deformation maps (:func:`_deformation_set`, removed after) for the true
    deformation."""
    data, tmp = _deformation_set(line, folder) if source == "deformation" else (folder, None)
    try:
        return fn(data)
    finally:
        if tmp is not None:
            tmp.cleanup()


def run(
    *,
    quick: bool = False,
    lines: tuple[str, ...] | None = None,
    sources: tuple[str, ...] = ("difference",),
    epochs: int | None = None,
    size: int = 224,
    lines_only: bool = False,
    property_data: str | Path | None = None,
    defect_data: str | Path | None = None,
    lines_dir: str | Path | None = None,
) -> dict:
    """Both measurements on one property set (``property_data``, else generated once); the
    properties also on the press where the set has clips (``properties_press``, the default
    model's five frames). ``epochs`` and ``size`` shape the properties half (6 epochs at 224 px
    by default); ``lines`` names the product lines of the per-line defect reference
    (``defects_lines``, :func:`line_defects`; default ``bench adapt``'s four, none for
    ``quick``); with ``deformation`` among ``sources`` it is also trained on each line's
    ground-truth gel deformation (``defects_lines_deformation``). ``lines_only``: the per-line
    reference and its probes alone, on each of ``sources`` (:func:`_lines_only`, 8 epochs by
    default). ``defect_data``, ``lines_dir``: ready sets (:func:`benchmarks.defect_sets.defect_set`)."""
    from benchmarks.defect_sets import DEFAULT_LINES, defect_set, pair_rows
    from vitatouch.tactile.clip import DEFAULT_FRAMES

    if lines is None:
        lines = () if quick and not lines_only else DEFAULT_LINES
    if epochs == 0 and not lines_only:
        from vitatouch.errors import VitaTouchError

        raise VitaTouchError(
            "bench ceiling: --epochs 0 trains nothing; it is for --lines-only (the probes alone)"
        )
    ready = {"defect_data": defect_data, "lines_dir": lines_dir}
    if lines_only:
        epochs = 8 if epochs is None else epochs
        result = _lines_only(lines, sources, epochs=epochs, quick=quick, lines_dir=lines_dir)
        return {"lines": result, "markdown": lines_markdown(result)}
    shape = {"epochs": 6 if epochs is None else epochs, "size": size}
    data, tmp = _property_data(quick, property_data)
    line_sets: dict[str, tuple[Path, object]] = {}
    try:
        # Each line's set once, for the probes and the per-line reference alike.
        for line in lines:
            line_sets[line] = defect_set(line, lines_dir=lines_dir)
        sets = {line: folder for line, (folder, _) in line_sets.items()}
        out = {
            "property_data": str(data) if tmp is None else "generated (vitatouch sim, seed 0)",
            "properties": properties(data, quick=quick, **shape),
        }
        if any(r.get("tactile_clip") for r in pair_rows(data)):
            out["properties_press"] = properties(data, quick=quick, frames=DEFAULT_FRAMES, **shape)
        out["defects"] = defects(data, quick=quick, probe_lines=sets, sets=ready)
        if sets:
            out["defects_lines"] = {
                line: line_defects(line, folder, quick=quick) for line, folder in sets.items()
            }
        if sets and "deformation" in sources:
            out["defects_lines_deformation"] = {
                line: _line_reading(
                    line,
                    folder,
                    "deformation",
                    lambda d, line=line: line_defects(line, d, quick=quick, source="deformation"),
                )
                for line, folder in sets.items()
            }
        return out
    finally:
        for t in (tmp, *(t for _, t in line_sets.values())):
            if t is not None:
                t.cleanup()


def _lines_only(
    lines: Sequence[str],
    sources: Sequence[str],
    *,
    epochs: int = 8,
    quick: bool = False,
    lines_dir: str | Path | None = None,
) -> dict:
    """The per-line defect reference alone (no property or mixed-set half): for each line
    (``bench adapt``'s set, kept in ``lines_dir`` when given) and each source
    (:data:`SOURCES`), :func:`line_defects` (``epochs=0``: none) and, under ``probes``, the
    few-shot logistic probe on the frozen ImageNet features of the same reading
    (:func:`_line_probes`, 2 categories, ``bench adapt``'s own examples at K = 5, 15, 50).
    ``{line: {source: result}}``."""
    from benchmarks.defect_sets import defect_set
    from vitatouch.encoders import efficientnet_lite0

    imagenet = {"imagenet": efficientnet_lite0()}
    wh, ks = ((80, 60), (2,)) if quick else ((320, 240), (5, 15, 50))
    out: dict = {}
    for line in lines:
        folder, tmp = defect_set(line, lines_dir=lines_dir)
        try:
            for source in sources:

                def measure(data: Path, line: str = line, source: str = source) -> dict:
                    result = (
                        line_defects(line, data, quick=quick, epochs=epochs, source=source) if epochs else {}
                    )
                    probes = _line_probes(imagenet, {line: data}, ks, wh, read=_reader(source))[line]
                    return {**result, "probes": probes}

                out.setdefault(line, {})[source] = _line_reading(line, folder, source, measure)
        finally:
            if tmp is not None:
                tmp.cleanup()
    return out


def lines_markdown(result: dict) -> str:
    """:func:`_lines_only`'s result as a table: balanced accuracy (AUROC) after each epoch, and
    the few-shot probe's balanced accuracy at each K."""
    history = next((r.get("epochs", []) for b in result.values() for r in b.values()), [])
    ks = next((list(r["probes"]["imagenet"]) for b in result.values() for r in b.values()), [])
    head = [f"epoch {h['epoch']}" for h in history] + [f"probe {k}" for k in ks]
    out = ["| line | reads | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(head)]
    for line, by_source in result.items():
        for source, r in by_source.items():
            cells = [
                f"{h['balanced_accuracy']:.3f} ({h['auroc'] if h['auroc'] is not None else '-'})"
                for h in r.get("epochs", [])
            ]
            cells += ["-" if v is None else f"{v:.3f}" for v in r["probes"]["imagenet"].values()]
            out.append(f"| {line} | {source} | " + " | ".join(cells) + " |")
    return "\n".join(out) + (
        "\n\n(balanced accuracy on the held-out parts, AUROC in brackets; the probe: few-shot, "
        "2 categories, on the balanced test pairs of bench adapt)"
    )
