"""What the tabs share: errors said in one line, badges and the verdict box, upload checks, and
the depth/3D viewer helpers."""

from __future__ import annotations

import base64
import binascii
import html
import os
import re
import urllib.parse
import uuid
from pathlib import Path

import gradio as gr

from app.services import (
    MAX_UPLOAD_BYTES,
    AccessDenied,
    Inspection,
    Station,
    defect_probability,
    measured_words,
)
from storage.blobs import inspect_image
from storage.errors import StorageError
from vitatouch.errors import VitaTouchError, one_line
from vitatouch.familiarity import worst_score
from vitatouch.imageio import open_image

USER_ERRORS = (VitaTouchError, StorageError, AccessDenied)
#: 3D view pages kept on disk (each ~1.2 MB: viser's client and one mesh); older ones are removed.
VIEWS_KEPT = 64


def _user(request: gr.Request | None) -> str | None:
    return getattr(request, "username", None) if request is not None else None


def _fail(exc: Exception) -> None:
    raise gr.Error(one_line(exc), print_exception=False)


def _badge(
    label: str | None,
    confidence: float | None,
    model: dict,
    familiarity: dict | None = None,
    p_defect: float | None = None,
) -> str:
    version = html.escape(str(model.get("checkpoint") or "?"))
    if model.get("adapter"):
        version += f" + {html.escape(str(model['adapter']))}"
    # An input unlike what the model learnt is marked on the badge itself, in red.
    odd = ""
    if familiarity is not None and not familiarity["familiar"]:
        odd = f" · <span style='color:red'><b>unfamiliar input</b> ({worst_score(familiarity):.1f}x)</span>"
    label = html.escape(label) if label is not None else None
    if label is None:
        return f"<sub>free text{odd} · {version}</sub>"
    colour = "green" if (confidence or 0) >= 0.8 else "orange" if (confidence or 0) >= 0.5 else "red"
    # A defect answer's confidence is its class's; the verdict decides on any defect at all, so
    # both figures are named (Scratch 36% and any defect 68% are one answer, not two).
    any_defect = f" · any defect {100 * p_defect:.0f}%" if p_defect is not None else ""
    return (
        f"<sub><b>{label}</b> · <span style='color:{colour}'>confidence {100 * (confidence or 0):.0f}%</span>"
        f"{any_defect}{odd} · {version}</sub>"
    )


def _answer_text(ans) -> str:
    """A chat answer as the page shows it: the answer, what an unfamiliar input means (in plain
    words, with the remedy), and the badge."""
    from vitatouch.familiarity import words
    from vitatouch.routing import reading_words

    warning = words(ans.familiarity)
    body = f"{ans.answer}\n\n*{warning}*" if warning else ans.answer
    reading = reading_words(getattr(ans, "routing", None))
    if reading:  # the router was unsure: say how the question was taken
        body = f"*{reading}:* {body}"
    p_defect = defect_probability(ans.scores) if ans.task == "defect" else None
    return f"{body}\n\n{_badge(ans.label, ans.confidence, ans.model, ans.familiarity, p_defect)}"


def _date(text: str | None):
    """A YYYY-MM-DD filter as an aware datetime, None when blank; anything else is one line."""
    import datetime as dt

    text = (text or "").strip()
    if not text:
        return None
    try:
        return dt.datetime.fromisoformat(text).replace(tzinfo=dt.UTC)
    except ValueError:
        _fail(VitaTouchError(f"'{text}' is not a date (YYYY-MM-DD)"))


def _pct(x) -> str:
    return f"{100 * x:.1f}%" if isinstance(x, int | float) else ""


def _label_sets(station: Station):
    """The handler that fills a label-set dropdown with the store's sets: one for the page, given
    to the Labels and Adapt tabs (one function, so one concurrency group, as it always was)."""

    def label_sets(request: gr.Request):
        try:
            return gr.update(choices=station.label_sets(_user(request)))
        except USER_ERRORS as exc:
            _fail(exc)

    return label_sets


def _checked_upload(what: str):
    """An ``upload`` handler (raw payload) that lets an image through and refuses anything else
    with its one-line reason, clearing the slot."""

    def check(payload):
        path = payload.get("path") if isinstance(payload, dict) else None
        if not path:
            return gr.update()
        try:
            # Only a file Gradio itself received (the payload comes from the browser).
            upload_root = Path(gr.utils.get_upload_folder()).resolve()
            if not Path(path).resolve().is_relative_to(upload_root):
                raise StorageError(f"{what} is not an uploaded file")
            with open(path, "rb") as f:
                inspect_image(f.read(), what=what)
        except (StorageError, OSError) as exc:
            gr.Warning(one_line(exc))
            return None
        return gr.update()

    return check


def image_path(payload, what: str) -> str | None:
    """An image input's file, checked from its header (pixels, size, is it an image) before
    anything decodes it; for events wired with ``preprocess=False``. ``gr.Image``'s own
    preprocessing decodes and re-saves an upload that is not RGB or arrives as a ``data:`` URL
    before a handler sees it (a 140 KB PNG of 144 megapixels cost 4.6 s and 0.7 GB).

    Returns:
        The file's path (a ``data:`` URL is written to the upload folder first), or None when
        nothing was given.

    Raises:
        gr.Error: the file is refused, with its one-line reason.
    """
    if payload is None:
        return None
    url = (payload.get("url") if isinstance(payload, dict) else None) or ""
    path = payload.get("path") if isinstance(payload, dict) else None
    try:
        if url.startswith("data:"):
            if len(url) > MAX_UPLOAD_BYTES * 4 // 3 + 1024:  # base64 of the upload limit
                raise VitaTouchError(f"the {what} is over the {MAX_UPLOAD_BYTES // 2**20} MB limit")
            try:
                data = base64.b64decode(url.partition(",")[2])
            except (binascii.Error, ValueError):
                raise VitaTouchError(f"the {what} is not a readable data URL") from None
            open_image(data, what=what)
            folder = Path(gr.utils.get_upload_folder()) / uuid.uuid4().hex
            folder.mkdir(parents=True, exist_ok=True)
            saved = folder / "image"
            saved.write_bytes(data)
            return str(saved)
        if not path:
            raise VitaTouchError(f"the {what} has no file; upload it again")
        if Path(path).stat().st_size > MAX_UPLOAD_BYTES:
            raise VitaTouchError(f"the {what} is over the {MAX_UPLOAD_BYTES // 2**20} MB limit")
        open_image(Path(path).read_bytes(), what=what)
    except (VitaTouchError, OSError) as exc:
        _fail(exc)
    return str(path)


def _verdict_html(v: dict) -> str:
    if v.get("verdict") is None:
        why = html.escape(str(v.get("why") or v.get("error") or ""))
        return f"<div style='padding:8px;border:1px solid #999'>No verdict: {why}</div>"
    # The colour says what happens to the part: rejected, passed, or held for a person (also a
    # verdict the sorter may not act on). Inline colours: the page's styles would make <b> and
    # <small> dark grey on the coloured box.
    colour = {"reject bin": "#c0392b", "pass to the next station": "#27ae60"}.get(v["sort"], "#e67e22")
    sorter = html.escape(v["sort"])
    if v.get("why"):  # the sorter holds whatever the verdict: say so, and why
        sorter = f"<b style='color:inherit'>{sorter}</b> ({html.escape(v['why'])})"
    return (
        f"<div style='padding:10px;border-radius:6px;background:{colour};color:white'>"
        f"<b style='font-size:1.3em;color:inherit'>{html.escape(v['verdict'].upper())}</b>"
        f" · P(defect) {100 * v.get('p_defect', 0):.0f}% · most likely {html.escape(str(v.get('label')))}"
        f"{_label_share(v)}"
        f"<br>Sorter: {sorter}{_measured_line(v)}</div>"
    )


def _label_share(v: dict) -> str:
    """The most likely class's own probability, beside P(defect) (the chat's figure for it)."""
    share = (v.get("scores") or {}).get(v.get("label"))
    return f" ({100 * share:.0f}%)" if isinstance(share, float) else ""


def _measured_line(v: dict) -> str:
    """How far the verdict's adapter can be trusted: what it measured on its held-out pairs."""
    m, name = v.get("adapter_measured"), (v.get("model") or {}).get("adapter")
    if not name:
        return ""
    line = "<br><small style='color:inherit'>Adapter {}: {}</small>"
    if not m:
        return line.format(html.escape(str(name)), "not measured on held-out pairs")
    if m.get("product"):  # the product line the adapter was adapted to: its verdicts hold there
        name = f"{name} (knows {m['product']})"
    without = f" ({_pct(m['accuracy_before'])} without it)" if m.get("accuracy_before") is not None else ""
    return line.format(html.escape(str(name)), html.escape(measured_words(m) + without))


def _note_html(note: str | None) -> str:
    """A depth view's warning (an uncalibrated sensor, implausible depths) where it is read:
    above the view, as a warning, with its command in code type rather than backticks."""
    if not note:
        return ""
    text = re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(note))
    return (
        "<div style='padding:6px 10px;margin-bottom:6px;border-left:4px solid #e67e22;"
        f"background:#fff4e5;color:#5a3a00'>Depth view: {text}</div>"
    )


def _viewer():
    try:
        from app.heightmap import HeightmapViewer
    except ImportError:
        return None
    return HeightmapViewer()


def _views_dir(station: Station) -> Path:
    """Where the 3D views are written: the only folder the app serves files from as pages."""
    return (station.data_dir / "views").resolve()


def _save_view(folder: Path, page: str, keep: int = VIEWS_KEPT) -> Path:
    """Write one view page under a random name (atomically) and drop the oldest beyond ``keep``."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{uuid.uuid4().hex}.html"
    tmp = path.with_suffix(".part")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, path)
    pages = sorted(folder.glob("*.html"), key=lambda p: p.stat().st_mtime)
    for old in pages[:-keep]:
        old.unlink(missing_ok=True)
    return path


def _touch_views(viewer, ins: Inspection, views_dir: Path):
    """The 2D depth plot and the 3D viewer's iframe for the session's tactile image."""
    if ins.tactile is None:
        return None, "<i>No tactile image: nothing to show in 3D.</i>"
    try:
        from app.heightmap import depth_figure_png, depth_map

        result = depth_map(ins.tactile, ins.background)
        img = depth_figure_png(result, None)
        if viewer is None:
            return img, ""
        page = viewer.snapshot_html(ins.session_key, result, ins.tactile, title=f"sample {ins.sample_id}")
        try:
            saved = _save_view(views_dir, page)
        except OSError as exc:  # a full disk costs the 3D view, not the inspection
            return img, f"<i>3D view not saved: {html.escape(exc.strerror or str(exc))}</i>"
        url = "gradio_api/file=" + urllib.parse.quote(str(saved))
        frame = (
            f"{_note_html(result.note)}"
            f"<iframe src='{html.escape(url)}' style='width:100%;height:420px;border:0'></iframe>"
        )
        return img, frame
    except USER_ERRORS as exc:
        return None, f"<i>No depth: {html.escape(one_line(exc))}</i>"
