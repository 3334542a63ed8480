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

import functools
import json
import os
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
    labels: tuple[str, ...] = ()  # the links' words where there are several files (else their names)
    #: Where many files make one figure: one link (words, target relative to the root) to the
    #: page's generated table of them, in the row instead of a link a file.
    table: tuple[str, str] | None = None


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


def _from_newest(kind: str, match: Callable[[dict], bool] | None = None):
    """Make ``fn(path, data, run, *args)`` a reader ``(root, *args)`` of the newest result file
    of ``kind`` (:func:`newest`; ``run`` is ``data[kind]``), None where there is none."""

    def wrap(fn):
        @functools.wraps(fn)
        def read(root: Path, *args):
            got = newest(root, kind, match)
            return None if got is None else fn(got[0], got[1], got[1][kind], *args)

        return read

    return wrap


def _shipped_eval(root: Path) -> tuple[Path, dict] | None:
    """The shipped checkpoint's own evaluation (``vitatouch eval`` when it shipped), or None."""
    path = root / "checkpoints" / "default" / "eval.json"
    return (path, _load(path)) if path.is_file() else None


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


def _seed(run: dict) -> int:
    """The draw a real run made (its ``seed``; runs before the flag drew with 0)."""
    return int(run.get("seed", (run.get("settings") or {}).get("seed", 0)))


def _protocol(run: dict) -> tuple:
    """What two draws of one measurement share: the model, the data, the split and the settings
    (all but the seed)."""
    settings = {k: v for k, v in (run.get("settings") or {}).items() if k != "seed"}
    return (
        run.get("checkpoint"),
        run.get("data"),
        run.get("label_set"),
        run.get("touch"),
        run.get("split_by"),
        run.get("pairs"),
        json.dumps(settings, sort_keys=True),
    )


def real_draws(
    root: Path, data_name: str, label_set: str, touch: str | None = None
) -> list[tuple[Path, dict]]:
    """Every draw of the newest real measurement of ``data_name`` / ``label_set`` (/ ``touch``):
    the runs with its model, data, split and settings, the newest of each seed, in seed order.
    One draw of K examples a class is a noisy figure where K is small; their mean is the
    measurement."""
    got = _real(root, data_name, label_set, touch)
    if got is None:
        return []
    ref = _protocol(got[1]["real"])
    by_seed: dict[int, tuple[str, Path, dict]] = {}
    for path in sorted((root / "docs" / "results").glob("*.json")):
        try:
            data = _load(path)
        except (OSError, ValueError):
            continue
        run = data.get("real") if isinstance(data, dict) else None
        if not isinstance(run, dict) or _protocol(run) != ref:
            continue
        seed, when = _seed(run), _when(path, data)
        if seed not in by_seed or when > by_seed[seed][0]:
            by_seed[seed] = (when, path, data)
    return [(p, d) for _, (_, p, d) in sorted(by_seed.items())]


def _draws_mean(draws: list[tuple[Path, dict]], k: str, key: str) -> float | None:
    values = [d["real"]["summary"].get(k, {}).get(key) for _, d in draws]
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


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
        real_draws(root, "octopi-train", "hardness", "frame"),
        real_draws(root, "octopi-train", "hardness", "clip"),
    )
    if not frame or not clip:
        return None
    f, c = _draws_mean(frame, "k10", "adapted"), _draws_mean(clip, "k10", "adapted")
    if f is None or c is None:
        return None
    onboarded = min(
        _draws_mean(frame, "k10", "zero_shot_onboarded") or 0,
        _draws_mean(clip, "k10", "zero_shot_onboarded") or 0,
    )
    met = f >= 0.75 and c >= 0.80 and onboarded > 0.55
    if len(frame) == len(clip):
        draws = "" if len(frame) == 1 else f", the mean of {len(frame)} draws"
    else:
        draws = f", the mean of {len(frame)} and {len(clip)} draws"
    return Figure(
        f"unseen objects ({clip[-1][1]['real'].get('pairs', '?')} presses), K=10{draws}: {f:.3f} from a "
        f"frame, {c:.3f} from the clip "
        f"(targets 0.75 / 0.80), zero-shot onboarded {onboarded:.2f} (> 0.55)",
        met,
        tuple(p for p, _ in frame + clip),
        tuple(
            f"{kind} seed {_seed(d['real'])}"
            for kind, got in (("frame", frame), ("clip", clip))
            for _, d in got
        ),
        ("the draws' files", "docs/benchmarks.md#k-means-k") if len(frame) + len(clip) > 2 else None,
    )


def _vitasim_model(root: Path) -> Figure | None:
    got = _shipped_eval(root)
    if got is None:
        return None
    path, data = got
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
    got = _shipped_eval(root)
    if got is None:
        return None
    path, data = got
    routing = data.get("routing") or {}
    if not routing:
        return None
    worst = min(v["accuracy"] for v in routing.values())
    n = sum(v["n"] for v in routing.values())
    return Figure(
        f"held-out paraphrases routed right: {worst:.3f} on the worst task, {n} questions", None, (path,)
    )


@_from_newest("reconstruct")
def _reconstruct(path: Path, data: dict, r: dict) -> Figure | None:
    mini = next((s for s in r["speed"] if s["sensor"].lower().startswith("gelsight")), None)
    if mini is None:
        return None
    return Figure(
        f"GelSight Mini frame in {mini['median_ms']} ms median, {mini['fps_one_core']} fps on one core "
        "(target 200 fps)",
        mini["fps_one_core"] >= 200,
        (path,),
    )


@_from_newest("latency")
def _latency(path: Path, data: dict, r: dict) -> Figure | None:
    warm, first = r.get("closed_warm", {}).get("p50_ms"), r.get("closed_cold", {}).get("p50_ms")
    if warm is None or first is None:
        return None
    return Figure(
        f"warm follow-up p50 {warm} ms (target 50 ms), the first question of a pair and its clip "
        f"p50 {first} ms (target 300 ms)",
        warm <= 50 and first <= 300,
        (path,),
    )


@_from_newest("storage")
def _storage(path: Path, data: dict, r: dict) -> Figure | None:
    slowest = max(r["queries_ms"].values())
    return Figure(
        f"slowest query over {r['rows']:,} samples {slowest} ms (target {r['target_ms']} ms)",
        slowest < r["target_ms"],
        (path,),
    )


@_from_newest("familiarity")
def _familiarity(path: Path, data: dict, r: dict) -> Figure | None:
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


@_from_newest("load")
def _load_bench(path: Path, data: dict, r: dict) -> Figure | None:
    idle, ratio, failed = r["idle"]["ask"]["p95_ms"], r.get("p95_ratio"), r.get("failed_requests", 0)
    return Figure(
        f"{r['sessions']} sessions: /ask p95 {idle} ms idle (target 1000 ms), {ratio}x that while an "
        f"adaptation trains (target under 2), {failed} requests failed",
        idle <= 1000 and ratio is not None and ratio < 2 and not failed,
        (path,),
    )


#: The lines the paper's table is the target on (issue 52: judged per line, not averaged).
RESOLVED_LINES = ("machined_aluminium", "sheet_steel")


@_from_newest("adapt", lambda r: bool(r.get("sets")))
def _defect_table(path: Path, data: dict, r: dict) -> Figure | None:
    parts, met = [], True
    for line, cells in r["sets"].items():
        judged = [c for c in cells if "full" in c and c.get("paper") is not None]
        at = sum(100 * c["full"]["accuracy"] >= c["paper"] - 1e-9 for c in judged)
        parts.append(f"{line.replace('_', ' ')} {at} of {len(judged)} cells at or above the paper")
        met = met and (line not in RESOLVED_LINES or at == len(judged))
    missing = [x.replace("_", " ") for x in RESOLVED_LINES if x not in r["sets"]]
    text = "; ".join(parts) + " (bench adapt's fixed split)"
    if missing:
        text += f"; not measured: {', '.join(missing)}"
    return Figure(text, met and not missing, (path,))


PIECES: tuple[Piece, ...] = (
    Piece("tactile optics: calibration, reconstruction, capture", "docs/tactile.md", _reconstruct),
    Piece("VitaSim: paired RGB and tactile data with ground truth", "docs/vitasim.md"),
    Piece("the model on VitaSim (stages 1-2, the shipped default)", "docs/model.md", _vitasim_model),
    Piece(
        "hardness on a real sensor (hand-held GelSight Mini presses)", "docs/benchmarks.md#k-means-k", _octopi
    ),
    Piece("stage 3: adaptation from the store (real roughness)", "docs/adaptation.md", _billets),
    Piece("the defect table on VitaSim's product lines", "docs/benchmarks.md#adaptation", _defect_table),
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
        words = figure.labels or tuple(p.name for p in figure.sources)
        files = ", ".join(
            f"[{w}]({p.relative_to(root).as_posix()})" for w, p in zip(words, figure.sources, strict=True)
        )
        if figure.table is not None:
            files = f"[{figure.table[0]}]({figure.table[1]})"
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


# -- the docs' figure tables ---------------------------------------------------------------
# A page holds a generated table between ``<!-- figures:NAME -->`` and ``<!-- /figures:NAME -->``
# lines; ``vitatouch status --write`` fills each from its result file, as it does the README's
# status, and the test fails on a table edited by hand or left stale.


def _source_line(path: Path, data: dict, page: Path, extra: str = "") -> str:
    machine = data.get("machine") or {}
    rel = Path(os.path.relpath(path, page.parent)).as_posix()
    return (
        f"From [{path.name}]({rel}) (commit {str(machine.get('commit', '?'))[:7]}, "
        f"{str(machine.get('date', '?'))[:10]}, {machine.get('cpu_count', '?')} CPU cores{extra}):"
    )


@_from_newest("reconstruct")
def _reconstruct_table(path: Path, data: dict, r: dict, page: Path) -> str | None:
    lines = [
        _source_line(path, data, page),
        "",
        "| sensor | frame | median | p90 | frames/s (one thread) | sensor frame time |",
        "|---|---|---|---|---|---|",
    ]
    for s in r["speed"]:
        lines.append(
            f"| {s['sensor']} | {s['frame'][0]}x{s['frame'][1]} | {s['median_ms']} ms | {s['p90_ms']} ms "
            f"| {s['fps_one_core']:.0f} | {s['frame_budget_ms']} ms |"
        )
    return "\n".join(lines)


LATENCY_ROWS = (
    ("all questions (hardness, roughness, material, defect)", "all_questions"),
    ("the first of a pair (encoding included)", "closed_cold"),
    ("the others", "closed_warm"),
    ("encoding a pair (both images, the clip's frames)", "encode"),
    ("reading the clip from disk", "clip_read"),
    ("routing a question by meaning", "routing"),
    ("judging familiarity", "familiarity"),
)


@_from_newest("latency")
def _latency_table(path: Path, data: dict, r: dict, page: Path) -> str | None:
    model = r.get("checkpoint") or {}
    on = f"; {model.get('checkpoint')}" + (f" with {model['adapter']}" if model.get("adapter") else "")
    lines = [
        _source_line(path, data, page, on),
        "",
        "| questions | n | p50 | mean | p90 |",
        "|---|---|---|---|---|",
    ]
    for name, key in LATENCY_ROWS:
        if key in r:
            s = r[key]
            lines.append(f"| {name} | {s['n']} | {s['p50_ms']} ms | {s['mean_ms']} ms | {s['p90_ms']} ms |")
    return "\n".join(lines)


@_from_newest("storage")
def _storage_table(path: Path, data: dict, r: dict, page: Path) -> str | None:
    lines = [
        _source_line(path, data, page),
        "",
        f"| query, over {r['rows']:,} samples | ms |",
        "|---|---|",
        *(f"| {name.replace('_', ' ')} | {ms} |" for name, ms in r["queries_ms"].items()),
        "",
        f"Inserting pairs: {r['insert']['pairs_per_s']} pairs/s ({r['insert']['pairs']} pairs).",
    ]
    return "\n".join(lines)


def _real_table(root: Path, page: Path) -> str | None:
    """Real hardness and roughness at K=10, each draw and their mean (``bench real --seed``)."""
    rows = []
    for title, args in (
        ("octopi hardness, one frame", ("octopi-train", "hardness", "frame")),
        ("octopi hardness, the clip", ("octopi-train", "hardness", "clip")),
        ("billets roughness", ("billets_gsmini_dev", "roughness", None)),
    ):
        draws = real_draws(root, *args)
        if not draws:
            continue
        cells = []
        for key in ("adapted", "adapted_cv", "lora_only", "zero_shot_onboarded"):
            values = [d["real"]["summary"].get("k10", {}).get(key) for _, d in draws]
            shown = " / ".join("-" if v is None else f"{v:.3f}" for v in values)
            mean = _draws_mean(draws, "k10", key)
            cells.append(shown + (f" (**{mean:.3f}**)" if mean is not None and len(values) > 1 else ""))
        probes = ("probe_rgb", "probe_touch", "probe_touch_frame")
        probe = [
            max(
                (v for v in (d["real"]["summary"].get("k10", {}).get(k) for k in probes) if v is not None),
                default=0.0,
            )
            for _, d in draws
        ]
        files = ", ".join(
            f"[{_seed(d['real'])}]({Path(os.path.relpath(p, page.parent)).as_posix()})" for p, d in draws
        )
        machine = draws[-1][1].get("machine") or {}
        rows.append(
            f"| {title} | {files} | {cells[0]} | {cells[1]} | {cells[2]} | "
            f"{' / '.join(f'{v:.3f}' for v in probe)} | {cells[3]} | "
            f"{str(machine.get('commit', '?'))[:7]}, {draws[-1][1]['real'].get('checkpoint')} |"
        )
    if not rows:
        return None
    return "\n".join(
        [
            "K=10, each fold held out in turn; one value a draw of the K examples (seed order), the "
            "mean in bold:",
            "",
            "| set | draws (seed: file) | adapted | its own cross-validation | LoRA only | best probe "
            "| zero-shot, onboarded | commit, model |",
            "|---|---|---|---|---|---|---|---|",
            *rows,
        ]
    )


#: name: ``make(root, page)``, the table ``page`` shows, from the result files under ``root``.
TABLES: dict[str, Callable[[Path, Path], str | None]] = {
    "reconstruct": _reconstruct_table,
    "latency": _latency_table,
    "storage": _storage_table,
    "real": _real_table,
}


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- figures:{name} -->", f"<!-- /figures:{name} -->"


def doc_pages(root: Path = ROOT) -> list[Path]:
    """The pages under ``root/docs`` holding at least one generated table."""
    return [
        p for p in sorted((root / "docs").glob("*.md")) if "<!-- figures:" in p.read_text(encoding="utf-8")
    ]


def fill_tables(text: str, root: Path, page: Path) -> str:
    """``text`` with every generated table made again from its result file."""
    for name, make in TABLES.items():
        begin, end = _markers(name)
        start = text.find(begin)
        if start < 0:
            continue
        stop = text.find(end, start)
        if stop < 0:
            raise ValueError(f"{page}: {begin} has no {end}")
        body = make(root, page) or "No result file under docs/results yet."
        text = text[: start + len(begin)] + "\n" + body + "\n" + text[stop:]
    return text


def stale_pages(root: Path = ROOT) -> list[Path]:
    """The doc pages whose generated tables are not the ones their result files make."""
    return [
        p
        for p in doc_pages(root)
        if fill_tables(p.read_text(encoding="utf-8"), root, p) != p.read_text(encoding="utf-8")
    ]


def write_tables(root: Path = ROOT) -> list[Path]:
    """Fill every doc page's generated tables; the pages that changed."""
    changed = []
    for page in doc_pages(root):
        text = page.read_text(encoding="utf-8")
        new = fill_tables(text, root, page)
        if new != text:
            page.write_text(new, encoding="utf-8")
            changed.append(page)
    return changed
