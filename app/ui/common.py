"""What the tabs share: errors said in one line, badges and the verdict box, upload checks, and
the depth/3D viewer helpers."""

from __future__ import annotations

import base64
import binascii
import html
import re
import urllib.parse
import uuid
from pathlib import Path

import gradio as gr

from app.security import MAX_UPLOAD_BYTES, AccessDenied
from app.services import (
    Inspection,
    Station,
    clip_words,
    defect_probability,
    measured_words,
)
from storage.blobs import inspect_image
from storage.errors import StorageError
from vitatouch.errors import VitaTouchError, one_line
from vitatouch.familiarity import worst_score
from vitatouch.files import atomic_write
from vitatouch.imageio import open_image
from vitatouch.tactile.clip import Clip, is_clip_bytes, pack

USER_ERRORS = (VitaTouchError, StorageError, AccessDenied)
#: 3D view pages kept on disk (each ~1.2 MB: viser's client and one mesh); older ones are removed.
VIEWS_KEPT = 64
#: What the press clip upload takes: videos OpenCV reads, and the station's own .zip of frames.
CLIP_TYPES = [".mp4", ".mov", ".avi", ".mkv", ".zip"]
#: A press clip is played slowed down to last at least this long (a press at 25 fps is over in
#: half a second, too fast to see the contact grow).
CLIP_PLAY_S = 2.0
#: Longest side, in pixels, of the press clip the page plays (a GelSight Mini's frame is 320).
CLIP_PLAY_SIDE = 640


def _user(request: gr.Request | None) -> str | None:
    return getattr(request, "username", None) if request is not None else None


#: The characters Markdown gives a meaning to (CommonMark lets a backslash escape any of them).
_MARKDOWN = re.compile(r"([\\`*_{}\[\]()#+\-.!|~])")


def md_text(value) -> str:
    """What a user or a robot typed (a question, an answer, a label name), as text inside the
    page's Markdown: HTML is escaped, Markdown is escaped, lines are joined. A stored question
    is shown to other operators, so it must never become a form, a style or an image."""
    words = " ".join(str(value).split())
    return _MARKDOWN.sub(r"\\\1", html.escape(words, quote=False))


def toast(message: str) -> str:
    """A message for gradio's toasts (``gr.Error``, ``gr.Warning``, ``gr.Info``), which render
    HTML: the message as text (a label name in an error must not become markup)."""
    return html.escape(message, quote=False)


def _fail(exc: Exception) -> None:
    raise gr.Error(toast(one_line(exc)), print_exception=False)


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
    if model.get("press"):  # the answer read the force the rig recorded as it pressed
        version = f"read with the press's force · {version}"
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


def _upload_check(name: str, problem):
    """An ``upload`` handler (raw payload): a file Gradio itself received passes when
    ``problem(path)`` raises nothing; anything else is refused with its one-line reason and the
    slot cleared. ``name`` says the file in that reason."""

    def check(payload):
        path = payload.get("path") if isinstance(payload, dict) else None
        if not path:
            return gr.update()
        try:
            # Only a file Gradio itself received (the payload comes from the browser).
            upload_root = Path(gr.utils.get_upload_folder()).resolve()
            if not Path(path).resolve().is_relative_to(upload_root):
                raise VitaTouchError(f"{name} is not an uploaded file")
            problem(path)
        except (StorageError, VitaTouchError, OSError) as exc:
            gr.Warning(toast(one_line(exc)))
            return None
        return gr.update()

    return check


def _checked_upload(what: str):
    """The image uploads' ``upload`` handler: an image passes (checked from its header)."""

    def problem(path):
        with open(path, "rb") as f:
            inspect_image(f.read(), what=what)

    return _upload_check(what, problem)


def _clip_problem(path: str | Path, what: str) -> None:
    """Refuse a file that is over the upload limit or, by its first bytes, not a clip (a video
    or the station's zip container); its frames are checked when the station reads it."""
    p = Path(path)
    if p.stat().st_size > MAX_UPLOAD_BYTES:
        raise VitaTouchError(f"the {what} is over the {MAX_UPLOAD_BYTES // 2**20} MB limit")
    with open(p, "rb") as f:
        head = f.read(64)
    if not head:
        raise VitaTouchError(f"the {what} is an empty file")
    if not is_clip_bytes(head):
        kinds = ", ".join(CLIP_TYPES)
        raise VitaTouchError(f"the {what} is not a video or a clip of frames ({kinds})")


def _checked_clip_upload(what: str = "press clip"):
    """The clip upload's ``upload`` handler: a clip passes (a video or the station's zip, by
    its first bytes; its frames are checked when the station reads it)."""
    return _upload_check(f"the {what}", lambda path: _clip_problem(path, what))


def clip_path(payload, what: str = "press clip") -> str | None:
    """A clip input's file (``preprocess=False``), checked from its first bytes (size, a video
    or the station's container) before anything decodes it; None when nothing was given.

    Raises:
        gr.Error: the file is refused, with its one-line reason.
    """
    if payload is None:
        return None
    path = payload.get("path") if isinstance(payload, dict) else payload if isinstance(payload, str) else None
    try:
        if not path:
            raise VitaTouchError(f"the {what} has no file; upload it again")
        _clip_problem(path, what)
    except (VitaTouchError, OSError) as exc:
        _fail(exc)
    return str(path)


def save_press(clip: Clip) -> str:
    """A captured press as the station's container (lossless frames, its rate), written into the
    upload folder, where the clip input takes it from (returns the file's path)."""
    folder = Path(gr.utils.get_upload_folder()) / uuid.uuid4().hex
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "press.zip"
    path.write_bytes(pack(clip))
    return str(path)


def clip_video(clip: Clip, folder: Path) -> tuple[Path, float]:
    """The clip as a WebM (VP8) the browser's player plays, written into ``folder``; slowed down
    to last at least :data:`CLIP_PLAY_S`. Returns (the file, the rate it plays at)."""
    import cv2

    fps = clip.fps or 25.0
    play = max(1.0, min(fps, len(clip) / CLIP_PLAY_S))
    h, w = clip.frames.shape[1:3]
    # The player shows the press, not the sensor's full frame: a larger clip is played at
    # CLIP_PLAY_SIDE on its longer side (encoding 1080p frames in VP8 took seconds a clip).
    scale = min(1.0, CLIP_PLAY_SIDE / max(h, w))
    w, h = max(2, round(w * scale)), max(2, round(h * scale))
    size = (w + w % 2, h + h % 2)  # the encoder wants even sides
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{uuid.uuid4().hex}.webm"
    # WebM/VP8 plays in every Chromium (an mp4 needs H.264, which OpenCV's wheels do not write).
    # OpenCV prints one harmless line that the tag is mapped to the codec's own.
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP80"), play, size)
    if not out.isOpened():
        raise VitaTouchError("this station cannot write a video to play the clip")
    try:
        # One frame alone does not play: a clip of one frame is held for the whole second.
        frames = list(clip.frames) if len(clip) > 1 else [clip.frames[0]] * max(2, round(play))
        for frame in frames:
            if (frame.shape[1], frame.shape[0]) != size:
                frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
            out.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        out.release()
    return path, play


def _clip_view(ins: Inspection):
    """The player's update for the inspected part: its press clip, labelled with its frames and
    rate, or hidden when the touch was one frame."""
    if ins.clip is None:
        return gr.update(value=None, visible=False)
    try:
        path, play = clip_video(ins.clip, Path(gr.utils.get_upload_folder()) / "clips")
    except (VitaTouchError, OSError) as exc:
        gr.Warning(toast(f"the press clip cannot be shown: {one_line(exc)}"))
        return gr.update(value=None, visible=False)
    words = clip_words(ins.clip_info or ins.clip.info()) or f"press clip, {len(ins.clip)} frames"
    fps = ins.clip.fps
    # A press of one frame (already at full depth) is a still: no speed to say (issue 54, 8:
    # "played at 0.04x").
    slowed = f", played at {play / fps:.2g}x" if fps and play < fps - 1e-6 and len(ins.clip) > 1 else ""
    return gr.update(value=str(path), visible=True, label=f"{words[0].upper()}{words[1:]}{slowed}")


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
    return _verdict_box(v) + "".join(
        "<div class='verdict-warning' style='padding:6px 10px;margin-top:6px;border-left:4px solid "
        f"#e67e22;background:#fff4e5;color:#5a3a00'>Check the images: {html.escape(w)}.</div>"
        for w in v.get("warnings") or ()
    )


def _verdict_box(v: dict) -> str:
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
    if v.get("familiar") is False:
        # Unlike anything the model learnt: the verdict is a guess (issue 54, 7: "DEFECT ·
        # P(defect) 83%" in large type read as a finding). It leads with the hold; the guess
        # is said small, as a guess.
        return (
            f"<div style='padding:10px;border-radius:6px;background:{colour};color:white'>"
            "<b style='font-size:1.3em;color:inherit'>UNFAMILIAR: HELD</b>"
            f"<br>Sorter: {sorter}"
            f"<br><small style='color:inherit'>The model's guess, not a finding: "
            f"{html.escape(v['verdict'])}, most likely {html.escape(str(v.get('label')))}</small>"
            f"{_measured_line(v)}</div>"
        )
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
    atomic_write(path, page)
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
