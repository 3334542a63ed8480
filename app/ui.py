"""The operator workstation: a Gradio 6 app over :class:`app.services.Station`.

Tabs: Inspect (pair, chat, correction, verdict, 3D touch), Review (samples, queue), Labels,
Adapt, Data. Every handler is a plain function of component values and the request; errors
the operator can fix are shown as one-line messages (``gr.Warning``) and change nothing.
The named API endpoint ``/inspect`` lets a robot cell call the station without a browser
(gradio_client).
"""

from __future__ import annotations

import html
import json
import os
import urllib.parse
import uuid
from pathlib import Path

import gradio as gr
import pandas as pd

from app.capture import BACKGROUND_FRAMES, SensorRegistry, device_choices, sensor_names
from app.services import HOLD, QUICK_QUESTIONS, AccessDenied, Inspection, Station, measured_words
from storage.blobs import inspect_image
from storage.errors import StorageError
from storage.repository import AUDIT_ACTIONS, SampleFilter
from vitatouch.errors import VitaTouchError, one_line

USER_ERRORS = (VitaTouchError, StorageError, AccessDenied)
_FEEDBACK = {1: "like", -1: "dislike"}
QUEUE_COLUMNS = ["turn", "sample", "task", "answer", "confidence", "feedback"]
RUN_COLUMNS = ["run", "label set", "status", "before", "after", "adapter id", "adapter", "active", "error"]
#: Changes the audit history shows at a time (newest first).
AUDIT_SHOWN = 200
#: 3D view pages kept on disk (each ~1.2 MB: viser's client and one mesh); older ones are removed.
VIEWS_KEPT = 64

SHORTCUTS_JS = """
() => {
  document.addEventListener('keydown', (e) => {
    const tag = (e.target && e.target.tagName) || '';
    if (['INPUT', 'TEXTAREA'].includes(tag)) return;
    const id = {j: 'review-next', k: 'review-prev', l: 'review-like', d: 'review-dislike'}[e.key];
    if (id) { const b = document.getElementById(id); if (b) { b.click(); e.preventDefault(); } }
  });
}
"""


def _user(request: gr.Request | None) -> str | None:
    return getattr(request, "username", None) if request is not None else None


def _fail(exc: Exception) -> None:
    raise gr.Error(one_line(exc), print_exception=False)


def _badge(label: str | None, confidence: float | None, model: dict) -> str:
    version = html.escape(str(model.get("checkpoint") or "?"))
    if model.get("adapter"):
        version += f" + {html.escape(str(model['adapter']))}"
    label = html.escape(label) if label is not None else None
    if label is None:
        return f"<sub>free text · {version}</sub>"
    colour = "green" if (confidence or 0) >= 0.8 else "orange" if (confidence or 0) >= 0.5 else "red"
    return (
        f"<sub><b>{label}</b> · <span style='color:{colour}'>confidence {100 * (confidence or 0):.0f}%</span>"
        f" · {version}</sub>"
    )


def build(station: Station, *, sensor_registry: SensorRegistry | None = None) -> gr.Blocks:
    """The app's Blocks for a station (launch it with :func:`launch`)."""
    viewer = _viewer()
    sensors = sensor_registry or SensorRegistry()

    # Uploads are stored as blobs when used; the copies Gradio keeps in data/cache go after a day.
    with gr.Blocks(title="VitaTouch Workstation", delete_cache=(3600, 86400)) as demo:
        state = gr.State(None)
        gr.Markdown("# VitaTouch Workstation")
        if station.access.open:
            gr.Markdown("*Open access: no `--auth-file`, listening on 127.0.0.1 only.*")
        if station.adapter_problem:
            gr.Markdown(
                f"**Running without the active adapter:** {html.escape(station.adapter_problem)}",
                elem_id="adapter-problem",
            )

        # ------------------------------------------------------------------------------ Inspect
        with gr.Tab("Inspect"):
            with gr.Row():
                with gr.Column(scale=1):
                    rgb = gr.Image(
                        elem_id="rgb-input",
                        label="RGB image",
                        type="filepath",
                        format="png",
                        sources=["upload", "clipboard", "webcam"],
                    )
                    tactile = gr.Image(
                        elem_id="tactile-input",
                        label="Tactile image",
                        type="filepath",
                        format="png",  # captured frames are stored losslessly (not webp)
                        sources=["upload", "clipboard"],
                    )
                    background = gr.Image(
                        elem_id="background-input",
                        label="Tactile background (optional: the sensor with nothing pressed)",
                        type="filepath",
                        format="png",
                        sources=["upload", "clipboard"],
                        height=120,
                    )
                    with gr.Accordion("Tactile sensor", open=False, elem_id="sensor-panel"):
                        with gr.Row():
                            s_device = gr.Dropdown(
                                elem_id="sensor-device",
                                label="Sensor, or a recording to play (video file or image folder)",
                                choices=_device_choices(),
                                allow_custom_value=True,
                            )
                            s_kind = gr.Dropdown(
                                sensor_names(), value="gelsight_mini", label="Model", scale=0
                            )
                        with gr.Row():
                            s_refresh = gr.Button("Refresh list", size="sm")
                            s_connect = gr.Button("Connect", size="sm", elem_id="sensor-connect")
                            s_bg = gr.Button("Capture background", size="sm", elem_id="sensor-bg")
                            s_press = gr.Button("Capture press", size="sm", elem_id="sensor-press")
                        s_live = gr.Checkbox(label="Live depth preview", elem_id="sensor-live")
                        s_status = gr.Markdown(elem_id="sensor-status")
                        s_preview = gr.Image(
                            label="Live depth", interactive=False, height=220, elem_id="sensor-preview"
                        )
                        s_timer = gr.Timer(0.5, active=False)
                    part = gr.Textbox(label="Part", placeholder="part number or name (optional)")
                    inspect_btn = gr.Button("Inspect this pair", elem_id="inspect-btn", variant="primary")
                    status = gr.Markdown(elem_id="inspect-status")
                    verdict = gr.HTML(label="Verdict", elem_id="verdict")
                with gr.Column(scale=2):
                    chat = gr.Chatbot(
                        elem_id="chat",
                        label="VitaTouch",
                        height=420,
                        editable="all",
                        feedback_options=("Like", "Dislike"),
                    )
                    with gr.Row():
                        quick = {
                            t: gr.Button(t.capitalize(), size="sm", elem_id=f"quick-{t}")
                            for t in QUICK_QUESTIONS
                        }
                    question = gr.Textbox(
                        elem_id="question", label="Ask about the part", placeholder="Is it hard or soft?"
                    )
                    with gr.Accordion("Correct the last answer", open=False):
                        correct_label = gr.Dropdown(label="Right label", choices=[], allow_custom_value=False)
                        correct_text = gr.Textbox(label="Or the right answer, in words")
                        correct_reason = gr.Textbox(label="Reason (optional)")
                        correct_btn = gr.Button("Save correction", elem_id="correct-btn")
                        correct_status = gr.Markdown(elem_id="correct-status")
            with gr.Row():
                depth_img = gr.Image(label="Depth (mm)", interactive=False)
                viewer_html = gr.HTML(label="3D touch", elem_id="viewer")

        # -- the tactile sensor: one connection per browser session (app.capture)
        def _key(request: gr.Request | None) -> str:
            return getattr(request, "session_hash", None) or "default"

        def on_refresh():
            return gr.update(choices=_device_choices())

        def on_connect(source, kind, request: gr.Request):
            try:
                station.may_open_sensor(_user(request), source)
                sess = sensors.connect(_key(request), source, kind or "gelsight_mini")
            except USER_ERRORS as exc:
                _fail(exc)
            return f"Connected: {html.escape(sess.describe)}. Capture the background with nothing pressed."

        def _sensor(request):
            station.access.require(_user(request), "inspect")
            return sensors.get(_key(request))

        def on_background(request: gr.Request):
            try:
                bg = _sensor(request).capture_background()
            except USER_ERRORS as exc:
                _fail(exc)
            return bg, f"Background captured ({BACKGROUND_FRAMES} frames averaged)."

        def on_press(request: gr.Request):
            try:
                sess = _sensor(request)
                frame = sess.read()
            except USER_ERRORS as exc:
                _fail(exc)
            bg = sess.background if sess.background is not None else gr.update()
            note = "" if sess.background is not None else " No background yet: depth is estimated."
            return frame, bg, f"Press captured from {html.escape(sess.describe)}.{note}"

        def on_live(on):
            return gr.Timer(active=bool(on))

        def on_sensor_tick(request: gr.Request):
            try:
                sess = _sensor(request)
                frame = sess.read()
                from app.heightmap import depth_figure_png, depth_map

                img = depth_figure_png(depth_map(frame, sess.background))
            except USER_ERRORS as exc:
                # Said on the panel, not as a pop-up every half second; the timer keeps running,
                # so the preview comes back by itself when the sensor does.
                return gr.update(), f"⚠ {html.escape(one_line(exc))}"
            except Exception as exc:  # a bug: logged once per tick, said on the panel
                import logging

                logging.getLogger("vitatouch.app").exception("live depth")
                return gr.update(), f"⚠ live depth failed: {type(exc).__name__}"
            back = " (reconnected)" if sess.reconnects else ""
            return img, f"Live: {html.escape(sess.describe)}, frame {sess.frames}{back}."

        s_refresh.click(on_refresh, None, s_device, api_name=False)
        s_connect.click(on_connect, [s_device, s_kind], s_status, api_name=False)
        s_bg.click(on_background, None, [background, s_status], api_name=False, show_progress_on=s_status)
        s_press.click(
            on_press, None, [tactile, background, s_status], api_name=False, show_progress_on=s_status
        )
        s_live.change(on_live, s_live, s_timer, api_name=False)
        s_timer.tick(on_sensor_tick, None, [s_preview, s_status], api_name=False)

        def on_unload(request: gr.Request):
            sensors.disconnect(_key(request))

        demo.unload(on_unload)

        def on_inspect(rgb_path, tac_path, bg_path, part_name, request: gr.Request):
            try:
                ins = station.start(
                    _user(request),
                    rgb_path,
                    tac_path,
                    part=part_name,
                    background_path=bg_path,
                    session_key=getattr(request, "session_hash", None) or uuid.uuid4().hex,
                )
                v = station.verdict(_user(request), ins)
            except USER_ERRORS as exc:
                _fail(exc)
            depth, html3d = _touch_views(viewer, ins, _views_dir(station))
            msg = f"Sample {ins.sample_id} stored; encoded in {ins.ctx.encode_ms:.0f} ms."
            return ins, [], msg, _verdict_html(v), depth, html3d, gr.update(choices=[], value=None)

        inspect_btn.click(
            on_inspect,
            [rgb, tactile, background, part],
            [state, chat, status, verdict, depth_img, viewer_html, correct_label],
            api_name=False,
            show_progress_on=status,  # a refusal is said there and in a toast; the panels stay
            # One after the other with the new-images reset below: an image changed while Inspect
            # runs retires that inspection when it lands, instead of being overtaken by it.
            concurrency_id="inspection",
            concurrency_limit=1,
        )

        # A file that is not an image is refused as it arrives, with its reason; Gradio would
        # otherwise fail on it later, at Inspect, with a bare "Error" on every panel.
        for component, what in ((rgb, "RGB image"), (tactile, "tactile image"), (background, "background")):
            component.upload(_checked_upload(what), component, component, preprocess=False, api_name=False)

        def on_new_images(ins: Inspection | None):
            # New images (uploaded, captured or cleared) are not the inspected part: the chat,
            # verdict and views about the old one go, and questions wait for Inspect.
            if ins is None:
                return (gr.update(),) * 7
            note = f"New images: press *Inspect this pair* (sample {ins.sample_id} was the last one)."
            return None, [], note, "", None, "", gr.update(choices=[], value=None)

        for component in (rgb, tactile, background):
            component.change(
                on_new_images,
                state,
                [state, chat, status, verdict, depth_img, viewer_html, correct_label],
                api_name=False,
                concurrency_id="inspection",
            )

        # While an answer streams, the question box and the quick buttons are off: a second
        # question sent meanwhile would carry the chat as it was, half-streamed, and its answer
        # would overwrite the rest of the first one on the page.
        busy = (gr.update(interactive=False),) * len(quick)
        ready = (gr.update(interactive=True),) * len(quick)

        def on_ask(q, messages, ins: Inspection | None, request: gr.Request):
            q = (q or "").strip()
            if not q:  # the chat as it was, and the buttons back on
                gr.Warning("type a question first")
                yield messages, ins, gr.update(value="", interactive=True), gr.update(), *ready
                return
            if ins is None:  # said, and the question stays in its box for after Inspect
                gr.Warning("upload a pair and press Inspect first")
                yield messages, ins, gr.update(value=q, interactive=True), gr.update(), *ready
                return
            messages = [
                *(messages or []),
                {"role": "user", "content": q},
                {"role": "assistant", "content": ""},
            ]
            try:
                for item in station.stream(_user(request), ins, q):
                    if isinstance(item, str):
                        messages[-1]["content"] = item
                        yield messages, ins, gr.update(value="", interactive=False), gr.update(), *busy
                    else:
                        ans, _turn = item
                        messages[-1]["content"] = (
                            f"{ans.answer}\n\n{_badge(ans.label, ans.confidence, ans.model)}"
                        )
                        ins.turn_at[len(messages) - 1] = len(ins.turns) - 1
                        ins.turns[-1]["shown"] = messages[-1]["content"]  # for a correction made by editing
                        classes = station._classes(ans.task) or []
                        yield (
                            messages,
                            ins,
                            gr.update(value="", interactive=True),
                            gr.update(choices=classes, value=ans.label),
                            *ready,
                        )
            except USER_ERRORS as exc:
                # Take the unanswered question back out, so the chat and the turns stay in step.
                gr.Warning(one_line(exc))
                yield messages[:-2], ins, gr.update(value=q, interactive=True), gr.update(), *ready
            except Exception as exc:  # a bug: said, logged, and the chat stays usable
                import logging

                logging.getLogger("vitatouch.app").exception("answer failed")
                gr.Warning(f"internal error: {type(exc).__name__}; the question was not answered")
                yield messages[:-2], ins, gr.update(value=q, interactive=True), gr.update(), *ready

        ask_outputs = [chat, state, question, correct_label, *quick.values()]
        question.submit(on_ask, [question, chat, state], ask_outputs, api_name=False)
        for task, btn in quick.items():
            btn.click(
                _quick_handler(on_ask, QUICK_QUESTIONS[task]),
                [chat, state],
                ask_outputs,
                api_name=False,
            )

        def on_correct(label, text, reason, messages, ins: Inspection | None, request: gr.Request):
            if ins is None or not ins.turns:
                _fail(VitaTouchError("nothing to correct yet: ask a question first"))
            turn = ins.turns[-1]
            text = (text or "").strip()
            answer = text or (label or "")
            # The dropdown starts at the model's own answer: with a written answer it labels the
            # sample only when the operator changed it (or wrote a class), so a text-only
            # correction never confirms the label it corrects.
            if text:
                label = text if text in (turn["classes"] or ()) else label if label != turn["label"] else None
            try:
                cid = station.correct(
                    _user(request),
                    turn["id"],
                    answer,
                    new_label=label if label and turn["classes"] else None,
                    reason=(reason or "").strip() or None,
                )
            except USER_ERRORS as exc:
                _fail(exc)
            # The answer on the page says it was corrected (the model's own answer stays).
            at = [i for i, n in ins.turn_at.items() if n == len(ins.turns) - 1]
            messages = list(messages or [])
            if at and at[0] < len(messages):
                _show_correction(messages, at[0], turn, answer, cid, _text_of(messages[at[0]].get("content")))
            return f"Correction {cid} saved for turn {turn['id']}.", messages

        correct_btn.click(
            on_correct,
            [correct_label, correct_text, correct_reason, chat, state],
            [correct_status, chat],
            api_name=False,
            show_progress_on=correct_status,
        )

        def on_edit(messages, ins: Inspection | None, data: gr.EditData, request: gr.Request):
            if ins is None or not isinstance(data.index, int):
                return gr.update()
            n = ins.turn_at.get(data.index)
            if n is None:
                gr.Warning("Only the model's answers can be corrected; ask the question again instead.")
                messages = list(messages or [])
                previous = getattr(data, "previous_value", None)
                if previous is not None and data.index < len(messages):  # the question as it was asked
                    messages[data.index] = {**messages[data.index], "content": previous}
                    return messages
                return gr.update()
            text = _text_of(data.value).split("\n\n<sub>")[0].strip()
            turn = ins.turns[n]
            label = text if turn["classes"] and text in turn["classes"] else None
            try:
                cid = station.correct(_user(request), turn["id"], text, new_label=label)
            except USER_ERRORS as exc:
                _fail(exc)
            gr.Info(f"Correction saved for turn {turn['id']}.")
            # The model's answer and badge come back, with the correction under them: the edited
            # text alone would read as if the model had said it.
            messages = list(messages or [])
            if data.index < len(messages):
                _show_correction(messages, data.index, turn, text, cid, text)
            return messages

        chat.edit(on_edit, [chat, state], chat, api_name=False, show_progress_on=correct_status)

        def on_like(ins: Inspection | None, data: gr.LikeData, request: gr.Request):
            if ins is None or not isinstance(data.index, int):
                return
            n = ins.turn_at.get(data.index)
            if n is not None:
                liked = data.liked if isinstance(data.liked, bool) else None
                try:
                    station.feedback(_user(request), ins.turns[n]["id"], liked)
                except USER_ERRORS as exc:
                    _fail(exc)

        chat.like(on_like, [state], None, api_name=False)

        def on_clear(ins: Inspection | None, request: gr.Request):
            if ins is not None:  # a cleared chat is a new conversation about the same pair
                try:
                    station.new_conversation(_user(request), ins)
                except USER_ERRORS as exc:
                    _fail(exc)
            return ins

        chat.clear(on_clear, [state], [state], api_name=False)

        # ------------------------------------------------------------------------------- Review
        with gr.Tab("Review") as review_tab:
            with gr.Row():
                f_part = gr.Textbox(label="Part")
                f_set = gr.Textbox(label="Label set")
                f_operator = gr.Textbox(label="Operator")
                f_since = gr.Textbox(label="Since (YYYY-MM-DD)")
                browse_btn = gr.Button("Show samples")
            gallery = gr.Gallery(label="Samples (RGB | touch)", columns=8, height=260)
            samples_table = gr.Dataframe(
                pd.DataFrame(columns=["id", "part", "operator", "created", "labels"]),
                label="Samples",
                interactive=False,
            )
            gr.Markdown(
                "### Review queue: disliked first, then lowest confidence"
                " (keys: j next, k back, l like, d dislike)"
            )
            with gr.Row():
                prev_btn = gr.Button("Previous", elem_id="review-prev", size="sm")
                next_btn = gr.Button("Next", elem_id="review-next", size="sm")
                like_btn = gr.Button("Like (l)", elem_id="review-like", size="sm")
                dislike_btn = gr.Button("Dislike (d)", elem_id="review-dislike", size="sm")
            queue_pos = gr.State(-1)  # the first "Next" shows the first item
            queue_item = gr.Markdown()
            queue_table = gr.Dataframe(pd.DataFrame(columns=QUEUE_COLUMNS), label="Queue", interactive=False)

        def on_browse(part_name, set_name, operator, since, request: gr.Request):
            when = _date(since)
            f = SampleFilter(
                part=part_name or None, operator=operator or None, label_set=set_name or None, since=when
            )
            try:
                page = station.samples(_user(request), f)
            except USER_ERRORS as exc:
                _fail(exc)
            pics, rows = [], []
            for s in page.items:
                for sha, what in ((s.rgb_sha, "RGB"), (s.tactile_sha, "touch")):
                    img = station.thumbnail(sha)
                    if img is not None:
                        pics.append((img, f"#{s.id} {what}"))
                rows.append(
                    {
                        "id": s.id,
                        "part": s.part,
                        "operator": s.operator,
                        "created": s.created_at.strftime("%Y-%m-%d %H:%M"),
                        "labels": ", ".join(f"{k}={v}" for k, v in s.labels.items()),
                    }
                )
            return pics, pd.DataFrame(rows)

        browse_btn.click(
            on_browse, [f_part, f_set, f_operator, f_since], [gallery, samples_table], api_name=False
        )

        def on_queue(pos, step, request: gr.Request):
            try:
                items = station.review_queue(_user(request), limit=50)
            except USER_ERRORS as exc:
                _fail(exc)
            if not items:
                return 0, "The queue is empty.", pd.DataFrame(columns=QUEUE_COLUMNS)
            pos = max(0, min(len(items) - 1, pos + step))
            t = items[pos]
            md = (
                f"**{pos + 1}/{len(items)}** · sample {t.sample_id} · turn {t.id} · *{t.question}* → "
                f"**{t.answer}** (confidence {_pct(t.confidence) or '-'}, "
                f"feedback {_FEEDBACK.get(t.feedback, '-')})"
            )
            df = pd.DataFrame(
                [
                    {
                        "turn": x.id,
                        "sample": x.sample_id,
                        "task": x.task,
                        "answer": x.answer,
                        "confidence": None if x.confidence is None else round(x.confidence, 3),
                        "feedback": _FEEDBACK.get(x.feedback),
                    }
                    for x in items
                ]
            )
            return pos, md, df

        def on_next(p, request: gr.Request):
            return on_queue(p, 1, request)

        def on_prev(p, request: gr.Request):
            return on_queue(p, -1, request)

        def _rate(pos, liked: bool, request):
            try:
                items = station.review_queue(_user(request), limit=50)
                if not items or pos < 0:
                    _fail(VitaTouchError("step to a queue item first (Next)"))
                turn = items[min(pos, len(items) - 1)]
                station.feedback(_user(request), turn.id, liked)
            except USER_ERRORS as exc:
                _fail(exc)
            gr.Info(f"Turn {turn.id}: {'liked' if liked else 'disliked'}.")
            return on_queue(pos, 0, request)  # a liked answer leaves the queue: show what is next

        def on_review_tab(p, request: gr.Request):
            # Opening the tab shows the queue where the operator left it (its first item at first).
            return on_queue(max(p, 0), 0, request)

        def on_like_item(p, request: gr.Request):
            return _rate(p, True, request)

        def on_dislike_item(p, request: gr.Request):
            return _rate(p, False, request)

        review_tab.select(on_review_tab, [queue_pos], [queue_pos, queue_item, queue_table], api_name=False)
        like_btn.click(on_like_item, [queue_pos], [queue_pos, queue_item, queue_table], api_name=False)
        dislike_btn.click(on_dislike_item, [queue_pos], [queue_pos, queue_item, queue_table], api_name=False)
        next_btn.click(on_next, [queue_pos], [queue_pos, queue_item, queue_table], api_name=False)
        prev_btn.click(on_prev, [queue_pos], [queue_pos, queue_item, queue_table], api_name=False)

        # ------------------------------------------------------------------------------- Labels
        with gr.Tab("Labels"):
            with gr.Row():
                l_sample = gr.Number(elem_id="label-sample", label="Sample id", precision=0)
                l_set = gr.Dropdown(
                    elem_id="label-set", label="Label set", choices=[], allow_custom_value=True
                )
                l_value = gr.Dropdown(
                    elem_id="label-value", label="Class", choices=[], allow_custom_value=False
                )
                l_reason = gr.Textbox(label="Reason")
                l_btn = gr.Button("Set label", elem_id="label-btn", variant="primary")
            gr.Markdown("### New class")
            with gr.Row():
                c_set = gr.Textbox(label="Label set", value="defect")
                c_name = gr.Textbox(label="Class name", placeholder="e.g. Crack, edge")
                c_desc = gr.Textbox(label="Description")
                c_btn = gr.Button("Create class", elem_id="class-btn")
            label_status = gr.Markdown(elem_id="label-status")
            history = gr.Dataframe(
                pd.DataFrame(columns=["value", "source", "operator", "reason", "when"]),
                label="History of this sample's label",
                interactive=False,
            )
            gr.Markdown("### Audit history: every change, newest first")
            with gr.Row():
                au_operator = gr.Textbox(label="Operator (optional)")
                au_since = gr.Textbox(label="Since (YYYY-MM-DD, optional)")
                au_actions = gr.Dropdown(
                    list(AUDIT_ACTIONS),
                    multiselect=True,
                    label="Changes (all when empty)",
                    elem_id="audit-actions",
                )
                au_btn = gr.Button("Show history", elem_id="audit-btn")
            audit_note = gr.Markdown(elem_id="audit-note")
            audit_table = gr.Dataframe(elem_id="audit-table", interactive=False, wrap=True)

        def label_sets(request: gr.Request):
            try:
                return gr.update(choices=station.label_sets(_user(request)))
            except USER_ERRORS as exc:
                _fail(exc)

        def on_set_choice(name, request: gr.Request):
            try:
                classes = station.classes(_user(request), name) if name else []
            except USER_ERRORS:
                classes = []
            return gr.update(choices=classes, value=None)

        l_set.focus(label_sets, None, l_set, api_name=False)
        l_set.change(on_set_choice, l_set, l_value, api_name=False)

        def _history(sample_id, name, user):
            rows = station.label_history(user, int(sample_id), name)
            return pd.DataFrame(
                [
                    {
                        "value": e.value,
                        "source": e.source,
                        "operator": e.operator,
                        "reason": e.reason,
                        "when": e.created_at.strftime("%Y-%m-%d %H:%M:%S"),
                    }
                    for e in rows
                ]
            )

        def on_pick_sample(sample_id, name, request: gr.Request):
            # A sample and a label set chosen: their history, before anything is changed.
            if sample_id is None or not name:
                return gr.update()
            try:
                return _history(sample_id, name, _user(request))
            except USER_ERRORS:
                return gr.update()  # not a sample (yet): Set label says why

        for component in (l_sample, l_set):
            component.change(
                on_pick_sample, [l_sample, l_set], history, api_name=False, show_progress="hidden"
            )

        def on_label(sample_id, name, value, reason, request: gr.Request):
            if sample_id is None or not name or not value:
                _fail(VitaTouchError("give a sample id, a label set and a class"))
            try:
                station.set_label(_user(request), int(sample_id), name, value, reason or None)
                return f"Sample {int(sample_id)}: {name} = {value}.", _history(
                    sample_id, name, _user(request)
                )
            except USER_ERRORS as exc:
                _fail(exc)

        l_btn.click(
            on_label,
            [l_sample, l_set, l_value, l_reason],
            [label_status, history],
            api_name=False,
            show_progress_on=label_status,
        )

        def on_class(name, cls, desc, request: gr.Request):
            try:
                station.add_class(_user(request), (name or "").strip(), (cls or "").strip(), desc or None)
            except USER_ERRORS as exc:
                _fail(exc)
            return f"Class {cls!r} added to {name!r}.", label_sets(request)

        c_btn.click(
            on_class,
            [c_set, c_name, c_desc],
            [label_status, l_set],
            api_name=False,
            show_progress_on=label_status,
        )

        def on_audit(operator, since, actions, request: gr.Request):
            try:
                events = station.audit(
                    _user(request),
                    operator=(operator or "").strip(),
                    since=_date(since),
                    actions=list(actions or []),
                    limit=AUDIT_SHOWN,
                )
            except USER_ERRORS as exc:
                _fail(exc)
            # A full page says so: older changes are there, past the newest AUDIT_SHOWN.
            note = (
                f"The newest {AUDIT_SHOWN} changes; older ones: narrow by operator, date or kind of change."
                if len(events) >= AUDIT_SHOWN
                else f"{len(events)} change(s)."
            )
            return note, pd.DataFrame(
                [
                    {
                        "when": e.when.strftime("%Y-%m-%d %H:%M:%S"),
                        "who": e.operator,
                        "action": e.action,
                        "what": e.target,
                        "change": e.detail,
                        "reason": e.reason,
                    }
                    for e in events
                ],
                columns=["when", "who", "action", "what", "change", "reason"],
            )

        au_btn.click(
            on_audit,
            [au_operator, au_since, au_actions],
            [audit_note, audit_table],
            api_name=False,
            show_progress_on=audit_note,
        )

        # -------------------------------------------------------------------------------- Adapt
        with gr.Tab("Adapt") as adapt_tab:
            with gr.Row():
                a_set = gr.Dropdown(
                    elem_id="adapt-set", label="Label set", choices=[], allow_custom_value=True
                )
                # Custom values pass to the planner, which names any class the set has not.
                a_classes = gr.Dropdown(
                    elem_id="adapt-classes",
                    label="Classes",
                    choices=[],
                    multiselect=True,
                    allow_custom_value=True,
                )
                a_k = gr.Slider(1, 50, value=5, step=1, label="K (examples per class)", elem_id="adapt-k")
                a_btn = gr.Button("Adapt", variant="primary", elem_id="adapt-btn")
                a_cancel = gr.Button("Cancel run")
            a_counts = gr.Dataframe(
                pd.DataFrame(columns=["class", "examples"]), label="Examples per class", interactive=False
            )
            a_run = gr.State(None)
            a_points = gr.State([])  # the loss curve's points so far
            a_progress = gr.HTML()
            a_curve = gr.LinePlot(x="step", y="loss", title="Training loss", height=220)
            a_result = gr.Markdown(elem_id="adapt-result")
            a_confusion = gr.Image(label="Confusion (held-out test)", interactive=False)
            gr.Markdown("### Runs and adapters")
            runs_table = gr.Dataframe(pd.DataFrame(columns=RUN_COLUMNS), interactive=False)
            with gr.Row():
                act_id = gr.Number(label="Adapter id (from the table)", precision=0, value=None)
                act_btn = gr.Button("Activate")
                none_btn = gr.Button("Run without adapter")
                back_btn = gr.Button("Roll back")
            act_status = gr.Markdown()
            timer = gr.Timer(1.0, active=False)

        a_set.focus(label_sets, None, a_set, api_name=False)

        def on_counts(name, request: gr.Request):
            empty = pd.DataFrame(columns=["class", "examples"])
            if not name:
                return empty, gr.update(choices=[], value=[])
            try:
                user = _user(request)
                classes = station.classes(user, name)
                counts = station.class_counts(user, name)
            except USER_ERRORS:
                return empty, gr.update(choices=[], value=[])
            # Every class of the set, those nobody labelled yet at 0 (a free-text set has no
            # classes: its values as they were labelled).
            shown = classes or list(counts)
            df = pd.DataFrame([{"class": c, "examples": counts.get(c, 0)} for c in shown])
            return df, gr.update(choices=classes, value=classes)

        a_set.change(on_counts, a_set, [a_counts, a_classes], api_name=False)

        def runs_df(user):
            runs, all_adapters, active = station.runs(user)
            adapters = {a.run_id: a for a in all_adapters}
            rows = []
            for r in runs:
                a = adapters.get(r.id)
                rows.append(
                    {
                        "run": r.id,
                        "label set": r.label_set,
                        "status": r.status,
                        "before": _pct((r.metrics_before or {}).get("accuracy")),
                        "after": _pct((r.metrics_after or {}).get("accuracy")),
                        "adapter id": a.id if a else None,
                        "adapter": a.name if a else None,
                        "active": bool(a and active and a.id == active.id),
                        "error": r.error,
                    }
                )
            for a in all_adapters:
                if a.run_id is None:
                    rows.append(
                        {
                            "run": None,
                            "label set": "(shipped)",
                            "status": "",
                            "before": _pct((a.metrics or {}).get("accuracy_before")),
                            "after": _pct((a.metrics or {}).get("accuracy")),
                            "adapter id": a.id,
                            "adapter": a.name,
                            "active": bool(active and a.id == active.id),
                            "error": None,
                        }
                    )
            return pd.DataFrame(rows, columns=RUN_COLUMNS)

        def on_adapt_tab(request: gr.Request):
            try:
                return runs_df(_user(request))
            except USER_ERRORS as exc:
                _fail(exc)

        adapt_tab.select(on_adapt_tab, None, runs_table, api_name=False)

        def on_adapt(name, classes, k, request: gr.Request):
            try:
                # An emptied Classes box is a choice of none (refused), not "all of them".
                run_id = station.adapt(_user(request), name, int(k), classes=list(classes or []))
            except AccessDenied as exc:  # a role refusal is the call's failure
                _fail(exc)
            except USER_ERRORS as exc:  # a plan refused: said where the run's progress goes, and kept there
                gr.Warning(one_line(exc))
                keep = gr.update()
                return keep, f"**Not queued:** {html.escape(one_line(exc), quote=False)}", keep, keep, keep
            return run_id, f"Run {run_id} queued.", gr.Timer(active=True), runs_df(_user(request)), []

        a_btn.click(
            on_adapt,
            [a_set, a_classes, a_k],
            [a_run, a_progress, timer, runs_table, a_points],
            api_name=False,
            show_progress_on=a_progress,  # a refusal leaves the runs table in view
        )

        def on_cancel(run_id, request: gr.Request):
            try:
                # This page's run, else (reloaded since) the station's running or newest queued one.
                run_id = station.cancel(_user(request), int(run_id) if run_id is not None else None)
            except USER_ERRORS as exc:
                _fail(exc)
            return f"Run {run_id}: cancelled.", runs_df(_user(request))

        a_cancel.click(
            on_cancel, [a_run], [a_progress, runs_table], api_name=False, show_progress_on=a_progress
        )

        def on_tick(run_id, points, request: gr.Request):
            idle = (gr.update(),) * 4 + (gr.Timer(active=False), gr.update(), points)
            if run_id is None:
                return idle
            try:
                return _tick(int(run_id), points or [], _user(request))
            except Exception as exc:  # never leave a timer firing an error every second
                import logging

                logging.getLogger("vitatouch.app").exception("adaptation progress")
                gr.Warning(f"progress unavailable: {one_line(exc)}")
                return idle

        def _tick(run_id: int, points: list, user):
            r = station.run(user, run_id)
            p = r.progress or {}
            if p.get("phase") == "training" and p.get("loss") is not None:
                if not points or points[-1]["step"] != p["step"]:
                    points = [*points, {"step": p["step"], "loss": p["loss"]}]
            pts = pd.DataFrame(points, columns=["step", "loss"])
            frac = (p.get("step", 0) / p["total"]) if p.get("total") else 0
            bar = (
                f"<div>run {r.id}: <b>{r.status}</b> · {p.get('phase', '')} {p.get('step', '')}/"
                f"{p.get('total', '')} · loss {p.get('loss', '-')} · eta {p.get('eta_s', '-')} s</div>"
                f"<progress value='{frac:.3f}' max='1' style='width:100%'></progress>"
            )
            done = r.status in ("succeeded", "failed", "cancelled")
            result, confusion = gr.update(), gr.update()
            if done:
                b, a = r.metrics_before or {}, r.metrics_after or {}
                if a.get("history") and pts.empty:  # a run faster than the timer: its epochs
                    pts = pd.DataFrame(
                        [
                            {"step": h["epoch"], "loss": h["loss"]}
                            for h in a["history"]
                            if h.get("loss") is not None
                        ]
                    )
                result = (
                    f"**{r.status}**"
                    + (f": {r.error}" if r.error else "")
                    + (
                        f" · {a.get('held_out', 'validation')} accuracy {_pct(b.get('accuracy'))} before"
                        f" → {_pct(a.get('accuracy'))} after ({a.get('n')} examples)"
                        if a
                        else ""
                    )
                )
                if r.adapter_id is not None:
                    confusion = station.confusion_image(user, r.adapter_id)
            runs = runs_df(user) if done else gr.update()
            if isinstance(result, str):
                result = html.escape(result)
            return bar, pts, result, confusion, gr.Timer(active=not done), runs, points

        timer.tick(
            on_tick,
            [a_run, a_points],
            [a_progress, a_curve, a_result, a_confusion, timer, runs_table, a_points],
            api_name=False,
        )

        def on_activate(adapter_id, request: gr.Request, none: bool = False, back: bool = False):
            try:
                if back:
                    name = station.roll_back(_user(request))
                else:
                    if not none and not adapter_id:  # empty (shown as 0): ids start at 1
                        raise ValueError("no adapter id")
                    name = station.activate(_user(request), None if none else int(adapter_id))
            except (TypeError, ValueError):
                _fail(VitaTouchError("give the adapter id from the table"))
            except USER_ERRORS as exc:
                _fail(exc)
            notes = [f"Active adapter: {name}"]
            if not back and not none:
                notes.append(_worse_note(station, int(adapter_id)))
            if name != "none" and station.engine.adapter_task == "defect":  # what the sorter uses
                why = station.hold_reason(station.adapter_measured(name), name)
                if why:
                    notes.append(f"The sorter holds every part with it: {why}.")
            said = [n.rstrip(".") for n in notes if n]
            return ". ".join(said) + ("." if len(said) > 1 else ""), runs_df(_user(request))

        def on_none(adapter_id, request: gr.Request):
            return on_activate(adapter_id, request, none=True)

        def on_back(adapter_id, request: gr.Request):
            return on_activate(adapter_id, request, back=True)

        act_btn.click(
            on_activate, [act_id], [act_status, runs_table], api_name=False, show_progress_on=act_status
        )
        none_btn.click(
            on_none, [act_id], [act_status, runs_table], api_name=False, show_progress_on=act_status
        )
        back_btn.click(
            on_back, [act_id], [act_status, runs_table], api_name=False, show_progress_on=act_status
        )

        # --------------------------------------------------------------------------------- Data
        with gr.Tab("Data"):
            with gr.Row():
                d_fmt = gr.Dropdown(["folder", "vitaset", "tvl"], value="vitaset", label="Import format")
                d_src = gr.Textbox(label="Path on the station (manifest.csv or dataset folder)")
                d_add = gr.Checkbox(
                    label="Add new classes (label values the store does not know; off: such a row is refused)"
                )
                d_btn = gr.Button("Import")
            d_status = gr.Markdown(elem_id="import-status")
            with gr.Row():
                e_fmt = gr.Dropdown(["jsonl", "parquet"], value="jsonl", label="Export format")
                e_btn = gr.Button("Export")
                b_btn = gr.Button("Backup")
            e_file = gr.File(label="Export", interactive=False)

        def on_import(fmt, src, add_classes, request: gr.Request, progress=gr.Progress()):  # noqa: B008 (gradio's way)
            from storage.importers import import_dataset

            try:
                user = station.access.require(_user(request), "import")
                report = import_dataset(
                    station.store,
                    fmt,
                    (src or "").strip(),
                    operator=user.name,
                    add_classes=bool(add_classes),
                    progress=lambda r: progress(None, desc=f"{r.rows} rows"),
                )
            except USER_ERRORS as exc:
                _fail(exc)
            except OSError as exc:
                _fail(VitaTouchError(f"cannot read {src}: {exc.strerror or exc}"))
            return _import_summary(report.as_dict())

        d_btn.click(on_import, [d_fmt, d_src, d_add], d_status, api_name=False)

        def on_export(fmt, request: gr.Request, progress=gr.Progress()):  # noqa: B008 (gradio's way)
            import datetime as dt

            from storage.exporters import export

            try:
                station.access.require(_user(request), "export")
                out = station.data_dir / "exports" / dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S-%f")
                out.mkdir(parents=True)
                target = out / ("samples.parquet" if fmt == "parquet" else "export")
                export(
                    station.store,
                    fmt,
                    target,
                    progress=lambda done, total: progress(
                        (done, total), desc=f"{done} of {total} samples", unit="samples"
                    ),
                )
            except USER_ERRORS as exc:
                _fail(exc)
            except OSError as exc:  # a full disk: say so; a half-written export is not offered
                _fail(VitaTouchError(f"export failed: {exc.strerror or exc}"))
            if target.is_dir():
                import shutil

                return shutil.make_archive(str(out / "vitatouch-export"), "zip", target)
            return str(target)

        e_btn.click(on_export, [e_fmt], e_file, api_name=False)

        def on_backup(request: gr.Request):
            import datetime as dt

            from storage.backup import backup

            try:
                station.access.require(_user(request), "export")
                dest = station.data_dir / "backups" / dt.datetime.now(dt.UTC).strftime("%Y%m%d-%H%M%S")
                info = backup(station.store, dest)
            except USER_ERRORS as exc:
                _fail(exc)
            except OSError as exc:
                _fail(VitaTouchError(f"backup failed: {exc.strerror or exc}"))
            return f"Backup in {dest}: {json.dumps(info, default=str)[:300]}"

        b_btn.click(on_backup, None, d_status, api_name=False)

        # ---------------------------------------------------------------------- robot-cell API
        def api_inspect(
            rgb_file: str | None,
            tactile_file: str | None,
            part_name: str = "",
            background_file: str | None = None,
            request: gr.Request = None,
        ) -> dict:
            """Inspect a pair: store it, answer the closed-set questions, return the verdict.
            ``background_file``: the tactile sensor's frame with nothing pressed (optional)."""
            try:
                ins = station.start(
                    _user(request), rgb_file, tactile_file, part=part_name, background_path=background_file
                )
                answers = {}
                for task in ("hardness", "roughness"):
                    if task in station.engine.tasks:
                        ans, turn = station.ask(_user(request), ins, QUICK_QUESTIONS[task], task)
                        answers[task] = {"label": ans.label, "confidence": ans.confidence, "turn": turn}
                v = station.verdict(_user(request), ins)
            except USER_ERRORS as exc:  # the same shape as a verdict: a robot reads "sort"
                return {"verdict": None, "sort": HOLD, "adapter_measured": None, "error": one_line(exc)}
            except Exception as exc:  # the robot gets JSON whatever happens; the log keeps the trace
                import logging

                logging.getLogger("vitatouch.app").exception("inspect failed")
                return {
                    "verdict": None,
                    "sort": HOLD,
                    "adapter_measured": None,
                    "error": f"internal error: {type(exc).__name__}",
                }
            return {"sample_id": ins.sample_id, "answers": answers, **v}

        def api_ask(sample_id: float, question: str, request: gr.Request = None) -> dict:
            """Ask one question about a sample that /inspect stored; JSON like ``vitatouch ask``."""
            try:
                ans, turn = station.ask_sample(_user(request), int(sample_id), question or "")
            except (TypeError, ValueError):
                return {"error": "give the sample_id that /inspect returned"}
            except USER_ERRORS as exc:
                return {"error": one_line(exc)}
            except Exception as exc:
                import logging

                logging.getLogger("vitatouch.app").exception("ask failed")
                return {"error": f"internal error: {type(exc).__name__}"}
            return {**ans.to_dict(), "sample_id": int(sample_id), "turn": turn}

        with gr.Row(visible=False):
            ask_sid = gr.Number(label="sample_id", precision=0)
            ask_q = gr.Textbox(label="question")
            ask_out = gr.JSON()
            ask_btn = gr.Button("ask")
        ask_btn.click(api_ask, [ask_sid, ask_q], ask_out, api_name="ask")

        with gr.Row(visible=False):
            api_rgb = gr.File(label="rgb")
            api_tac = gr.File(label="tactile")
            api_part = gr.Textbox(label="part")
            api_bg = gr.File(label="background")
            api_out = gr.JSON()
            api_btn = gr.Button("inspect")
        api_btn.click(api_inspect, [api_rgb, api_tac, api_part, api_bg], api_out, api_name="inspect")

    return demo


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


def _device_choices() -> list[tuple[str, str]]:
    return [(d.label, d.value) for d in device_choices()]


#: How a corrected answer is marked on the page (after the model's answer and its badge).
CORRECTED_MARK = "\n\n<sub>corrected to "


def _show_correction(messages: list, i: int, turn: dict, answer: str, cid: int, fallback: str) -> None:
    """Message ``i`` as the model gave it (the turn's ``shown`` content, else ``fallback``) with
    the correction under it; the turn keeps what is now shown, for the next correction."""
    body = str(turn.get("shown") or fallback).split(CORRECTED_MARK)[0].rstrip()
    messages[i] = {
        **messages[i],
        "content": f"{body}{CORRECTED_MARK}**{html.escape(answer)}** (correction {cid})</sub>",
    }
    turn["shown"] = messages[i]["content"]


def _text_of(content) -> str:
    """A chat message's text: Gradio 6 gives it back as a string or as a list of blocks."""
    if isinstance(content, str):
        return content
    if isinstance(content, list):
        return "".join(b.get("text", "") if isinstance(b, dict) else str(b) for b in content)
    if isinstance(content, dict):
        return str(content.get("text", ""))
    return ""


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


def _worse_note(station: Station, adapter_id: int) -> str:
    """A warning for an adapter whose own run measured it below the model without it."""
    a = station.store.get_adapter(adapter_id)
    if a.run_id is None:
        return ""
    run = station.store.get_run(a.run_id)
    before = (run.metrics_before or {}).get("accuracy")
    after = (run.metrics_after or {}).get("accuracy")
    if before is None or after is None or after >= before:
        return ""
    return (
        f"Careful: on its held-out test it scored {100 * after:.1f}%, below the "
        f"{100 * before:.1f}% without it; *Roll back* returns to the previous one."
    )


def _import_summary(d: dict, shown: int = 8) -> str:
    """An import's counts and, when rows failed, why (the first few, in the page's words)."""
    counts = {k: d[k] for k in ("rows", "added", "existing", "failed")}
    text = f"Imported: {json.dumps(counts)}"
    errors = d.get("errors") or []
    if errors:
        lines = [
            "- " + html.escape(e.replace("import with --add-classes", "tick *Add new classes*"), quote=False)
            for e in errors[:shown]
        ]
        more = d["failed"] - len(lines)
        if more > 0:
            lines.append(f"- ... and {more} more")
        text += "\n\nRows not imported:\n" + "\n".join(lines)
    return text


def _quick_handler(on_ask, question: str):
    def handler(messages, ins, request: gr.Request):
        yield from on_ask(question, messages, ins, request)

    return handler


def _pct(x) -> str:
    return f"{100 * x:.1f}%" if isinstance(x, int | float) else ""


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
        f"<br>Sorter: {sorter}{_measured_line(v)}</div>"
    )


def _measured_line(v: dict) -> str:
    """How far the verdict's adapter can be trusted: what it measured on its held-out pairs."""
    m, name = v.get("adapter_measured"), (v.get("model") or {}).get("adapter")
    if not name:
        return ""
    line = "<br><small style='color:inherit'>Adapter {}: {}</small>"
    if not m:
        return line.format(html.escape(str(name)), "not measured on held-out pairs")
    without = f" ({_pct(m['accuracy_before'])} without it)" if m.get("accuracy_before") is not None else ""
    return line.format(html.escape(str(name)), html.escape(measured_words(m) + without))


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
            f"<iframe src='{html.escape(url)}' style='width:100%;height:420px;border:0'></iframe>"
            f"<div><sub>{html.escape(result.note or '')}</sub></div>"
        )
        return img, frame
    except USER_ERRORS as exc:
        return None, f"<i>No depth: {html.escape(one_line(exc))}</i>"


def launch(station: Station, *, host: str = "127.0.0.1", port: int = 7860, block: bool = True):
    """Start the app and return its Blocks (with ``block=False``, once it serves). Without an auth
    file it listens on 127.0.0.1 only."""
    if station.access.open and host not in ("127.0.0.1", "localhost", "::1"):
        raise VitaTouchError(f"--host {host}: without --auth-file the station listens on 127.0.0.1 only")
    # Gradio keeps uploads and the files it serves in GRADIO_TEMP_DIR: inside the data dir, so
    # the app serves nothing from outside it (and a station's uploads stay with its data).
    os.environ["GRADIO_TEMP_DIR"] = str((station.data_dir / "cache").resolve())
    demo = build(station)
    auth = None if station.access.open else station.access.login
    app_kwargs = {}
    if auth is not None:  # every route behind the login, not only those Gradio checks itself
        from starlette.middleware import Middleware

        from app.security import LoginWall

        app_kwargs["middleware"] = [Middleware(LoginWall)]
    demo.queue(default_concurrency_limit=4)
    demo.launch(
        server_name=host,
        server_port=port,
        auth=auth,
        prevent_thread_lock=not block,
        max_file_size=f"{25}mb",
        # Pages are served inline only from here (3D views); everything else a user might name
        # is refused or sent as a download by Gradio's file route, behind the same login.
        allowed_paths=[str(_views_dir(station))],
        js=SHORTCUTS_JS,
        footer_links=["api"],
        ssr_mode=False,
        auth_message="VitaTouch Workstation: log in with your station account.",
        app_kwargs=app_kwargs,
    )
    return demo
