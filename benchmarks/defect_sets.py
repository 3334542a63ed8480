"""The defect sets the stage-3 benchmarks read (``bench adapt``, ``fusion``, ``ceiling``), and
how their examples are drawn: a product line's VitaSim set or the mixed-material one, generated
or read ready, its rows and backgrounds, K examples a class from as many parts as there are, and
a balanced test.
"""

from __future__ import annotations

import json
import random
import tempfile
from collections import defaultdict
from pathlib import Path

#: How every generated defect set is made: 120 objects x 7 pairs, seed 7, 80% defective.
SET_CONFIG = {"objects": 120, "pairs_per_object": 7, "seed": 7, "defect_rate": 0.8}


def _check_kept(folder: Path, line: str) -> None:
    """A kept line set (``--lines-dir``) is used only if it is the set this would generate: its
    datasheet's seed, size and defect rate are :data:`SET_CONFIG`'s and its rows are the line's;
    anything else is refused in one line rather than measured as if it were."""
    from vitatouch.errors import VitaTouchError

    try:
        sheet = json.loads((folder / "datasheet.json").read_text())
        made = {key: sheet[key] for key in SET_CONFIG}
        with open(folder / "pairs.jsonl", encoding="utf-8") as f:
            first = json.loads(next(ln for ln in f if ln.strip()))
    except (OSError, ValueError, KeyError, StopIteration) as exc:
        raise VitaTouchError(f"--lines-dir {folder}: cannot tell how the set was made ({exc})") from None
    if made != SET_CONFIG or first.get("line") != line:
        raise VitaTouchError(
            f"--lines-dir {folder}: not the {line} set the bench makes ({made}, line "
            f"{first.get('line')!r}, where the bench makes {SET_CONFIG}); move it away or give "
            "another --lines-dir"
        )


DEFAULT_LINES = ("machined_aluminium", "sheet_steel_panel", "ceramic_tile", "cast_iron_housing")


def defect_set(
    line: str | None = None, *, defect_data: str | Path | None = None, lines_dir: str | Path | None = None
) -> tuple[Path, object]:
    """The bench's defect set: a product line's (``line``) or the mixed-material hard row.

    ``defect_data`` (``--defect-data``) names a ready mixed set and ``lines_dir``
    (``--lines-dir``) a folder of ready line sets (one sub-folder per line, as this writes them;
    a line missing there is written there for the next run); otherwise each is generated into a
    temporary folder: 120 objects x 7 pairs, seed 7, 80% defective.
    """
    from vitatouch.sim.writer import SimConfig, write_dataset

    if line is None and defect_data:
        return Path(defect_data), None
    if line is not None and lines_dir and (Path(lines_dir) / line / "pairs.jsonl").is_file():
        kept = Path(lines_dir) / line
        _check_kept(kept, line)
        return kept, None
    tmp = None
    if line is not None and lines_dir:
        out = Path(lines_dir) / line  # kept for the next run
    else:
        tmp = tempfile.TemporaryDirectory(prefix="vitatouch-bench-adapt-")
        out = Path(tmp.name) / (line or "defects")
    kinds = {"line": line} if line else {"defect_types": ("scratch", "dent")}
    cfg = SimConfig(**SET_CONFIG, baselines=False, clips=False, **kinds)
    write_dataset(out, cfg, progress=False)
    return out, tmp


def pair_rows(data: Path) -> list[dict]:
    """A VitaSim folder's ``pairs.jsonl`` rows (labels, split, physical truth)."""
    return [json.loads(line) for line in open(data / "pairs.jsonl", encoding="utf-8") if line.strip()]


def background(data: Path, row: dict):
    """A pair's tactile background (one per sensor unit, read once), or None."""
    from vitatouch.data import read_background

    rel = row.get("tactile_background")
    return read_background(data / rel) if rel else None


def class_order(classes: set[str]) -> list[str]:
    """A label set's classes in the order the tables print them: Normal first, the rest by name."""
    return sorted(classes, key=lambda c: (c != "Normal", c))


def round_robin(parts: list[list[dict]], n: int) -> list[dict]:
    """``n`` touches from ``parts``: the first touch of each part, then the second of each, ..."""
    out: list[dict] = []
    for i in range(max((len(p) for p in parts), default=0)):
        out += [p[i] for p in parts if i < len(p)]
    return out[:n]


def split_k(
    rows: list[dict], label_set: str, k: int, seed: int, *, spread: bool = True
) -> tuple[list[dict], list[dict]]:
    """K per class for training and up to val_per_class(K) from other parts for validation.

    ``spread`` (the table's protocol): the K examples of a class come from as many of its parts as
    there are, one touch of each part in turn, as an operator labels K parts of a line; a part gives
    examples to one split only, and validation takes a quarter of the class's parts (at least one,
    at most val_per_class(K)). Without it each part gives all its touches before the next part is
    taken, the protocol before 2026-12-22: with 7 touches a part, K=5 is one part a class, and a
    Defective class at K=5 holds one defect type (docs/benchmarks.md#adaptation)."""
    from finetune.jobs import val_per_class

    rng = random.Random(seed)
    by_obj: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_obj[r["object_id"]].append(r)
    objs = sorted(by_obj)
    rng.shuffle(objs)
    train, val = [], []
    n_val = val_per_class(k)
    for c in class_order({r["labels"][label_set] for r in rows}):
        mine = [o for o in objs if by_obj[o][0]["labels"][label_set] == c]
        if spread:
            held = min(n_val, max(1, len(mine) // 4))
            fit = round_robin([by_obj[o] for o in mine[: len(mine) - held]], k) if len(mine) > 1 else []
            check = round_robin([by_obj[o] for o in mine[len(mine) - held :]], n_val) if fit else []
            train += fit
            val += check
            got, vcount = len(fit), len(check)
        else:
            got, vcount = 0, 0
            for o in mine:
                if got < k:
                    take = by_obj[o][: k - got]
                    train += take
                    got += len(take)
                elif vcount < n_val:
                    take = by_obj[o][: n_val - vcount]
                    val += take
                    vcount += len(take)
        if got < k or vcount == 0:
            raise RuntimeError(f"the bench data has too few examples of {c!r} for K={k}")
    return train, val


TEST_PER_CLASS = 14  # test pairs per class (balanced): all the 5-category set has of its rarest


def balanced_test(rows: list[dict], label_set: str, seed: int) -> list[dict]:
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups[r["labels"][label_set]].append(r)
    n = min(TEST_PER_CLASS, *(len(g) for g in groups.values()))
    rng = random.Random(seed)
    out = []
    for c in class_order(set(groups)):
        out += rng.sample(groups[c], n)
    return out
