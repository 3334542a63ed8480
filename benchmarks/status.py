"""The README's status table, made from the result files: one truth for every figure.

Each row is a piece of the station: its state, its headline figure against its target, and a
link. The figure is read from the newest result file of its kind under ``docs/results/`` (the
JSON a ``vitatouch bench`` command wrote, carrying its commit, machine and date, and the
checkpoint's revision), or from the evaluation the shipped checkpoint carries
(``checkpoints/default/eval.json``, which ``vitatouch eval`` wrote when the default shipped);
where a target is named, the state says whether the figure meets it. A piece with no result
file says so instead of a figure typed by hand.

``vitatouch status --write`` puts the table between the README's two markers;
``tests/test_status.py`` fails when the README's table is not the one these files make.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BEGIN = "<!-- status: made by `vitatouch status --write` from the result files; edit those, not this -->"
END = "<!-- /status -->"

#: The paper's figures the VitaSim evaluation is held against (its tables).
PAPER = {"hardness": 0.8889, "roughness": 0.7513, "descriptor_recall": 0.5481, "similarity": 0.90}


@dataclass(frozen=True)
class Figure:
    """A row's headline: its text, whether it meets its targets (None: no target), its file."""

    text: str
    met: bool | None
    sources: tuple[Path, ...]


@dataclass(frozen=True)
class Piece:
    name: str
    link: str  # relative to the repository root
    read: Callable[[Path], Figure | None] | None = None
    state: str = "works"  # without a figure, or beside one without a target


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _when(path: Path, data: dict) -> str:
    """A result file's date: the run's own (``machine.date``), else the date its name begins with."""
    return str((data.get("machine") or {}).get("date") or path.name[:10])


def newest(root: Path, kind: str, match: Callable[[dict], bool] | None = None) -> tuple[Path, dict] | None:
    """The newest result file under ``root/docs/results`` holding ``kind`` (a top-level key, as
    ``bench KIND --json`` writes it) and satisfying ``match``, by the date of its run."""
    found = []
    for path in sorted((root / "docs" / "results").glob("*.json")):
        try:
            data = _load(path)
        except (OSError, ValueError):
            continue
        if (
            isinstance(data, dict)
            and isinstance(data.get(kind), dict)
            and (match is None or match(data[kind]))
        ):
            found.append((_when(path, data), path.name, path, data))
    if not found:
        return None
    _, _, path, data = max(found)
    return path, data


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def _real(root: Path, data_name: str, label_set: str, touch: str | None = None) -> tuple[Path, dict] | None:
    return newest(
        root,
        "real",
        lambda r: (
            r.get("data") == data_name
            and r.get("label_set") == label_set
            and (touch is None or r.get("touch") == touch)
            and r.get("split_by") != "fixed"
        ),  # never a fixed split's figure for "K means K"
    )


def _billets(root: Path) -> Figure | None:
    got = _real(root, "billets_gsmini_dev", "roughness")
    if got is None:
        return None
    path, data = got
    s = data["real"]["summary"]
    k5, k10 = s.get("k5", {}).get("adapted"), s.get("k10", {}).get("adapted")
    if k5 is None or k10 is None:
        return None
    return Figure(
        f"real billets, each held out: roughness {k5:.3f} at K=5, {k10:.3f} at K=10 (targets 0.90 / 0.95)",
        k5 >= 0.90 and k10 >= 0.95,
        (path,),
    )


def _octopi(root: Path) -> Figure | None:
    frame, clip = (
        _real(root, "octopi-train", "hardness", "frame"),
        _real(root, "octopi-train", "hardness", "clip"),
    )
    if frame is None or clip is None:
        return None
    f, c = frame[1]["real"]["summary"]["k10"], clip[1]["real"]["summary"]["k10"]
    onboarded = min(f.get("zero_shot_onboarded") or 0, c.get("zero_shot_onboarded") or 0)
    met = f["adapted"] >= 0.75 and c["adapted"] >= 0.80 and onboarded > 0.55
    return Figure(
        f"unseen objects, K=10: {f['adapted']:.3f} from a frame, {c['adapted']:.3f} from the clip "
        f"(targets 0.75 / 0.80), zero-shot onboarded {onboarded:.2f} (> 0.55)",
        met,
        (frame[0], clip[0]),
    )


def _vitasim_model(root: Path) -> Figure | None:
    path = root / "checkpoints" / "default" / "eval.json"
    if not path.is_file():
        return None
    data = _load(path)
    m = data["metrics"]
    sim = m["semantic_similarity"]
    return Figure(
        f"{data['pairs']} test pairs of unseen objects: hardness {_pct(m['hardness_accuracy'])} "
        f"(paper {_pct(PAPER['hardness'])}), roughness {_pct(m['roughness_accuracy'])} "
        f"({_pct(PAPER['roughness'])}), similarity {sim:.3f} ({PAPER['similarity']:.2f})",
        m["hardness_accuracy"] >= PAPER["hardness"]
        and m["roughness_accuracy"] >= PAPER["roughness"]
        and sim >= PAPER["similarity"],
        (path,),
    )


def _routing(root: Path) -> Figure | None:
    path = root / "checkpoints" / "default" / "eval.json"
    if not path.is_file():
        return None
    routing = _load(path).get("routing") or {}
    if not routing:
        return None
    worst = min(v["accuracy"] for v in routing.values())
    n = sum(v["n"] for v in routing.values())
    return Figure(
        f"held-out paraphrases routed right: {worst:.3f} on the worst task, {n} questions", None, (path,)
    )


def _reconstruct(root: Path) -> Figure | None:
    got = newest(root, "reconstruct")
    if got is None:
        return None
    path, data = got
    mini = next((s for s in data["reconstruct"]["speed"] if s["sensor"].lower().startswith("gelsight")), None)
    if mini is None:
        return None
    return Figure(
        f"GelSight Mini frame in {mini['median_ms']} ms median, {mini['fps_one_core']} fps on one core "
        "(target 200 fps)",
        mini["fps_one_core"] >= 200,
        (path,),
    )


def _latency(root: Path) -> Figure | None:
    got = newest(root, "latency")
    if got is None:
        return None
    path, data = got
    r = data["latency"]
    warm, first = r.get("closed_warm", {}).get("p50_ms"), r.get("closed_cold", {}).get("p50_ms")
    if warm is None or first is None:
        return None
    return Figure(
        f"warm follow-up p50 {warm} ms (target 50 ms), the first question of a pair and its clip "
        f"p50 {first} ms (target 300 ms)",
        warm <= 50 and first <= 300,
        (path,),
    )


def _storage(root: Path) -> Figure | None:
    got = newest(root, "storage")
    if got is None:
        return None
    path, data = got
    r = data["storage"]
    slowest = max(r["queries_ms"].values())
    return Figure(
        f"slowest query over {r['rows']:,} samples {slowest} ms (target {r['target_ms']} ms)",
        slowest < r["target_ms"],
        (path,),
    )


def _familiarity(root: Path) -> Figure | None:
    got = newest(root, "familiarity")
    if got is None:
        return None
    path, data = got
    r = data["familiarity"]
    aurocs = {name: s.get("auroc") for name, s in (r.get("sets") or {}).items() if s.get("auroc") is not None}
    flagged = (r.get("vitasim") or {}).get("flagged")
    if not aurocs or flagged is None:
        return None
    worst = min(aurocs, key=aurocs.get)
    n = r["sets"][worst].get("n")
    return Figure(
        f"real sets told from VitaSim at AUROC {aurocs[worst]:.3f} or better (worst: {worst}"
        + (f", n={n}" if n else "")
        + f"; target 0.95), {_pct(flagged)} of new VitaSim pairs flagged (target 5%)",
        aurocs[worst] >= 0.95 and flagged <= 0.05,
        (path,),
    )


def _load_bench(root: Path) -> Figure | None:
    got = newest(root, "load")
    if got is None:
        return None
    path, data = got
    r = data["load"]
    idle, ratio, failed = r["idle"]["ask"]["p95_ms"], r.get("p95_ratio"), r.get("failed_requests", 0)
    return Figure(
        f"{r['sessions']} sessions: /ask p95 {idle} ms idle (target 1000 ms), {ratio}x that while an "
        f"adaptation trains (target under 2), {failed} requests failed",
        idle <= 1000 and ratio is not None and ratio < 2 and not failed,
        (path,),
    )


PIECES: tuple[Piece, ...] = (
    Piece("tactile optics: calibration, reconstruction, capture", "docs/tactile.md", _reconstruct),
    Piece("VitaSim: paired RGB and tactile data with ground truth", "docs/vitasim.md"),
    Piece("the model on VitaSim (stages 1-2, the shipped default)", "docs/model.md", _vitasim_model),
    Piece(
        "hardness on a real sensor (hand-held GelSight Mini presses)", "docs/benchmarks.md#k-means-k", _octopi
    ),
    Piece("stage 3: adaptation from the store (real roughness)", "docs/adaptation.md", _billets),
    Piece(
        "the defect table on VitaSim's product lines",
        "docs/benchmarks.md#adaptation",
        lambda root: None,
        "under the paper's table",
    ),
    Piece("familiarity: an input unlike what the model learnt", "docs/familiarity.md", _familiarity),
    Piece("questions in the operator's own words", "docs/routing.md", _routing),
    Piece("answer latency", "docs/benchmarks.md#latency", _latency),
    Piece("the store (SQLite or PostgreSQL), import, export, backup", "docs/store.md", _storage),
    Piece("line speed: many sessions at once", "docs/benchmarks.md#load", _load_bench),
    Piece("the operator app and the robot API", "docs/app.md"),
    Piece("security and reliability", "docs/security.md"),
)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def table(root: Path = ROOT, pieces: tuple[Piece, ...] = PIECES) -> str:
    """The status table as Markdown, every figure read from its file under ``root``."""
    lines = ["| piece | state | headline figure (result file) |", "|---|---|---|"]
    for piece in pieces:
        name = f"[{piece.name}]({piece.link})"
        figure = piece.read(root) if piece.read is not None else None
        if figure is None:
            words = "no result file under docs/results yet" if piece.read is not None else ""
            lines.append(f"| {name} | {piece.state} | {words} |")
            continue
        state = {True: "meets its target", False: "under its target", None: piece.state}[figure.met]
        files = ", ".join(f"[{p.name}]({p.relative_to(root).as_posix()})" for p in figure.sources)
        lines.append(f"| {name} | {state} | {_cell(figure.text)} ({files}) |")
    return "\n".join(lines)


def block(root: Path = ROOT) -> str:
    return f"{BEGIN}\n{table(root)}\n{END}"


def in_readme(text: str) -> str | None:
    """The status block as it stands in a README's ``text`` (None where its markers are missing)."""
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        return None
    return text[start : end + len(END)]


def write(readme: Path, root: Path = ROOT) -> bool:
    """Put the table between ``readme``'s markers; True where it changed."""
    text = readme.read_text(encoding="utf-8")
    old = in_readme(text)
    if old is None:
        raise ValueError(f"{readme} has no status markers ({BEGIN!r} ... {END!r})")
    new = block(root)
    if new == old:
        return False
    readme.write_text(text.replace(old, new), encoding="utf-8")
    return True
