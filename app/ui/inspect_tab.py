"""The Inspect tab: the image pair with the tactile sensor panel, the chat and its corrections,
the verdict and the depth/3D views."""

from __future__ import annotations

import html
import threading
import uuid
from dataclasses import dataclass

import gradio as gr

from app.capture import BACKGROUND_FRAMES, SensorRegistry, device_choices, sensor_names
from app.services import QUICK_QUESTIONS, Inspection, Station, clip_words
from app.ui.common import (
    CLIP_TYPES,
    USER_ERRORS,
    _answer_text,
    _checked_clip_upload,
    _checked_upload,
    _clip_view,
    _fail,
    _touch_views,
    _user,
    _verdict_html,
    _views_dir,
    clip_path,
    image_path,
    md_text,
    save_press,
    toast,
)
from vitatouch.errors import VitaTouchError, one_line


@dataclass
class SensorPanel:
    """The tactile sensor's controls (one connection per browser session, :mod:`app.capture`)."""

    device: gr.Dropdown
    kind: gr.Dropdown
    refresh: gr.Button
    connect: gr.Button
    background: gr.Button
    press: gr.Button
    live: gr.Checkbox
    status: gr.Markdown
    preview: gr.Image
    timer: gr.Timer


@dataclass
class InspectTab:
    """The Inspect tab's components."""

    rgb: gr.Image
    tactile: gr.Image
    clip: gr.File
    background: gr.Image
    sensor: SensorPanel
    part: gr.Textbox
    inspect_btn: gr.Button
    status: gr.Markdown
    verdict: gr.HTML
    chat: gr.Chatbot
    quick: dict[str, gr.Button]
    question: gr.Textbox
    correct_label: gr.Dropdown
    correct_text: gr.Textbox
    correct_reason: gr.Textbox
    correct_task: gr.Dropdown
    correct_btn: gr.Button
    correct_status: gr.Markdown
    depth_img: gr.Image
    clip_player: gr.Video
    viewer_html: gr.HTML


#: The Inspect status after a refusal (its reason is in the toast): nothing was stored.
NOT_INSPECTED = (
    "Not inspected, nothing stored: fix what the message said and press *Inspect this pair* again."
)
#: What an empty Inspect tab tells a new operator to do first (issue 54, 9).
FIRST_STEPS = (
    "**First steps:** 1. give the part's *RGB image* and its *Tactile image* (upload, paste, or "
    "open *Tactile sensor* below to capture a press); 2. type the part's number in *Part*; "
    "3. press *Inspect this pair*, then ask about it in the chat or with the quick buttons."
)
#: How often the live view shows the press while *Capture press* records it.
PRESS_PREVIEW_S = 0.4
DEPTH_LABEL = "Depth (mm)"


def build_inspect_tab(
    demo: gr.Blocks, station: Station, state: gr.State, viewer, sensors: SensorRegistry
) -> InspectTab:
    """The Inspect tab and its events. ``state`` holds the page's :class:`Inspection` (None until
    Inspect); ``viewer`` draws the 3D touch (None without viser)."""
    with gr.Tab("Inspect"):
        tab = _layout()
    _wire_sensor(demo, station, sensors, tab)
    _wire_inspection(station, viewer, state, tab)
    _wire_questions(station, state, tab)
    _wire_corrections(station, state, tab)
    return tab


def _layout() -> InspectTab:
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
            clip = gr.File(
                elem_id="clip-input",
                label="Press clip (optional: a video or the station's .zip)",
                file_types=CLIP_TYPES,
                type="filepath",
                height=90,
            )
            background = gr.Image(
                elem_id="background-input",
                label="Tactile background (optional: the sensor with nothing pressed)",
                type="filepath",
                format="png",
                sources=["upload", "clipboard"],
                height=120,
            )
            sensor = _sensor_panel()
            part = gr.Textbox(label="Part", placeholder="part number or name (optional)")
            inspect_btn = gr.Button("Inspect this pair", elem_id="inspect-btn", variant="primary")
            status = gr.Markdown(FIRST_STEPS, elem_id="inspect-status")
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
                    t: gr.Button(t.capitalize(), size="sm", elem_id=f"quick-{t}") for t in QUICK_QUESTIONS
                }
            question = gr.Textbox(
                elem_id="question", label="Ask about the part", placeholder="Is it hard or soft?"
            )
            with gr.Accordion("Correct the last answer", open=False):
                # The page keeps a dropdown's old value when its choices are emptied, and Gradio
                # then refused the next Save with "Value: Scratch is not in the list of choices:
                # []" (issue 54, 8): the value is checked against the answer's classes here.
                correct_label = gr.Dropdown(label="Right label", choices=[], allow_custom_value=True)
                correct_text = gr.Textbox(label="Or the right answer, in words")
                correct_reason = gr.Textbox(label="Reason (optional)")
                # A question read as the wrong task: a correction too, said in the audit.
                correct_task = gr.Dropdown(
                    label="The question was about (if it was misread)",
                    choices=list(MEANT_TASKS),
                    value=None,
                    elem_id="correct-task",
                )
                correct_btn = gr.Button("Save correction", elem_id="correct-btn")
                correct_status = gr.Markdown(elem_id="correct-status")
    with gr.Row():
        depth_img = gr.Image(label=DEPTH_LABEL, interactive=False, elem_id="depth-view")
        # The press the touch came with, beside the depth of its deepest frame (shown with a clip).
        clip_player = gr.Video(
            label="Press clip",
            interactive=False,
            autoplay=True,
            loop=True,
            visible=False,
            elem_id="clip-player",
        )
        viewer_html = gr.HTML(label="3D touch", elem_id="viewer")
    return InspectTab(
        rgb=rgb,
        tactile=tactile,
        clip=clip,
        background=background,
        sensor=sensor,
        part=part,
        inspect_btn=inspect_btn,
        status=status,
        verdict=verdict,
        chat=chat,
        quick=quick,
        question=question,
        correct_label=correct_label,
        correct_text=correct_text,
        correct_reason=correct_reason,
        correct_task=correct_task,
        correct_btn=correct_btn,
        correct_status=correct_status,
        depth_img=depth_img,
        clip_player=clip_player,
        viewer_html=viewer_html,
    )


#: What the sensor panel says when the station sees no video device (issue 54, 8: an empty list
#: with no hint).
NO_SENSOR = (
    "No sensor found on this station: plug the GelSight Mini or DIGIT in and press *Refresh list*, "
    "or type the path of a recording on the station (a video, or a folder of frames) and *Connect*."
)


def _sensor_hint(choices: list) -> str:
    return "" if choices else NO_SENSOR


def _sensor_panel() -> SensorPanel:
    choices = _device_choices()
    with gr.Accordion("Tactile sensor", open=False, elem_id="sensor-panel"):
        with gr.Row():
            s_device = gr.Dropdown(
                elem_id="sensor-device",
                label="Sensor, or a recording to play (video file or image folder)",
                choices=choices,
                allow_custom_value=True,
            )
            s_kind = gr.Dropdown(sensor_names(), value="gelsight_mini", label="Model", scale=0)
        with gr.Row():
            s_refresh = gr.Button("Refresh list", size="sm")
            s_connect = gr.Button("Connect", size="sm", elem_id="sensor-connect")
            s_bg = gr.Button("Capture background", size="sm", elem_id="sensor-bg")
            s_press = gr.Button("Capture press", size="sm", elem_id="sensor-press")
        s_live = gr.Checkbox(label="Live depth preview", elem_id="sensor-live")
        s_status = gr.Markdown(_sensor_hint(choices), elem_id="sensor-status")
        s_preview = gr.Image(label="Live depth", interactive=False, height=220, elem_id="sensor-preview")
        s_timer = gr.Timer(0.5, active=False)
    return SensorPanel(
        device=s_device,
        kind=s_kind,
        refresh=s_refresh,
        connect=s_connect,
        background=s_bg,
        press=s_press,
        live=s_live,
        status=s_status,
        preview=s_preview,
        timer=s_timer,
    )


def _key(request: gr.Request | None) -> str:
    """The page's sensor connection: its session hash, bound to the logged-in user (another
    user sending the same hash gets a connection of their own)."""
    return f"{_user(request) or ''}:{getattr(request, 'session_hash', None) or 'default'}"


def _wire_sensor(demo: gr.Blocks, station: Station, sensors: SensorRegistry, tab: InspectTab) -> None:
    """The sensor panel's events: connect, capture the background and a press, live depth."""
    p, background, tactile, clip = tab.sensor, tab.background, tab.tactile, tab.clip

    def on_refresh():
        choices = _device_choices()
        found = f"{len(choices)} sensor{'' if len(choices) == 1 else 's'} found." if choices else NO_SENSOR
        return gr.update(choices=choices), found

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
        # The press is recorded on a thread at the sensor's rate; the live view shows it growing
        # meanwhile. The clip goes to the clip input, its deepest frame to the tactile image.
        try:
            sess = _sensor(request)
        except USER_ERRORS as exc:
            _fail(exc)
        seen: dict = {}
        result: dict = {}
        done = threading.Event()

        def watch(frame, rec):
            seen["frame"], seen["rec"] = frame, rec

        def record():
            try:
                result["clip"] = sess.record_press(watch)
            except Exception as exc:  # said below, by the handler
                result["error"] = exc
            finally:
                done.set()

        threading.Thread(target=record, name="vitatouch-press", daemon=True).start()
        shown = None
        while not done.wait(PRESS_PREVIEW_S):
            frame, rec = seen.get("frame"), seen.get("rec")
            if frame is None or frame is shown:
                continue
            shown = frame
            if rec.started:
                status = f"Recording the press: {len(rec.frames)} frames since first contact."
            else:
                status = "Waiting for the press: put the part on the gel."
            yield gr.update(), gr.update(), gr.update(), _preview(frame, sess.background), status
        if "error" in result:
            exc = result["error"]
            if isinstance(exc, USER_ERRORS):
                _fail(exc)
            raise exc
        press = result["clip"]
        try:
            saved = save_press(press)
        except OSError as exc:
            _fail(VitaTouchError(f"the press could not be saved: {exc.strerror or exc}"))
        bg = sess.background if sess.background is not None else gr.update()
        note = "" if sess.background is not None else " No background yet: depth is estimated."
        words = clip_words(press.info())
        yield (
            press.contact,
            bg,
            saved,
            _preview(press.contact, sess.background),
            f"Press captured from {html.escape(sess.describe)} ({words}, first contact to the "
            f"deepest; the deepest is the tactile image).{note}",
        )

    def on_live(on):
        return gr.Timer(active=bool(on))

    def on_sensor_tick(request: gr.Request):
        try:
            sess = _sensor(request)
            if sess.pressing:  # Capture press shows the press; the timer takes none of its frames
                return gr.update(), gr.update()
            frame = sess.read()
            img = _live_depth(frame, sess.background)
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

    p.refresh.click(on_refresh, None, [p.device, p.status], api_name=False)
    p.connect.click(on_connect, [p.device, p.kind], p.status, api_name=False)
    p.background.click(on_background, None, [background, p.status], api_name=False, show_progress_on=p.status)
    # Inspect waits for the capture (issue 54, 4: pressed at once it stored the pair before
    # the press arrived, and the press's new images then retired it): off while a press is
    # recorded, on again when it has arrived or failed.
    p.press.click(
        lambda: gr.update(interactive=False), None, tab.inspect_btn, api_name=False, queue=False
    ).then(
        on_press,
        None,
        [tactile, background, clip, p.preview, p.status],
        api_name=False,
        show_progress_on=p.status,
    ).then(lambda: gr.update(interactive=True), None, tab.inspect_btn, api_name=False, queue=False)
    p.live.change(on_live, p.live, p.timer, api_name=False)
    p.timer.tick(on_sensor_tick, None, [p.preview, p.status], api_name=False)

    def on_unload(request: gr.Request):
        sensors.disconnect(_key(request))

    demo.unload(on_unload)


def _sources(*values) -> tuple:
    """The upload paths of the page's image and clip slots as Gradio sends them unprocessed
    (a file's dict, a path, or None), to tell the same files from new ones."""
    return tuple(v.get("path") if isinstance(v, dict) else v for v in values)


def _wire_inspection(station: Station, viewer, state: gr.State, tab: InspectTab) -> None:
    """Inspect this pair, and new images retiring the inspected part."""
    rgb, tactile, background, clip = tab.rgb, tab.tactile, tab.background, tab.clip
    # Everything about the inspected part, the correction form whole among it: a correction
    # typed for one part must never be saved against the next one's answer.
    panels = [
        state,
        tab.chat,
        tab.status,
        tab.verdict,
        tab.depth_img,
        tab.viewer_html,
        tab.correct_label,
        tab.correct_text,
        tab.correct_reason,
        tab.correct_task,
        tab.correct_status,
    ]

    def cleared_form() -> tuple:
        # Made fresh for every reply: Gradio takes "value" out of an update dict as it sends it,
        # so a dict shared between replies clears the label once and never again (the stale
        # "Value: Normal is not in the list of choices" of issue 54, 8).
        return (gr.update(choices=[], value=""), "", "", None, "")

    status_at = next(i for i, c in enumerate(panels) if c is tab.status)

    def on_inspect(rgb, tac, bg, press, part_name, request: gr.Request):
        # The images arrive as Gradio sent them (preprocess=False): checked from their headers
        # here, before anything decodes them, then read by the station itself.
        try:
            ins = station.start(
                _user(request),
                image_path(rgb, "RGB image"),
                image_path(tac, "tactile image"),
                part=part_name,
                background_path=image_path(bg, "tactile background"),
                session_key=getattr(request, "session_hash", None) or uuid.uuid4().hex,
                clip_path=clip_path(press, "press clip"),
            )
            v = station.verdict(_user(request), ins)
        except USER_ERRORS as exc:
            _fail(exc)
        depth, html3d = _touch_views(viewer, ins, _views_dir(station))
        # With a clip, the depth is its deepest frame's (the tactile image given, else its last).
        label = f"{DEPTH_LABEL}: the press's deepest frame" if ins.clip is not None else DEPTH_LABEL
        with_clip = f" with its {clip_words(ins.clip_info)}" if ins.clip_info else ""
        msg = f"Sample {ins.sample_id} stored{with_clip}; encoded in {ins.ctx.encode_ms:.0f} ms."
        depth = gr.update(value=depth, label=label)
        ins.sources = _sources(rgb, tac, bg, press)
        return ins, [], msg, _verdict_html(v), depth, html3d, *cleared_form(), _clip_view(ins)

    tab.inspect_btn.click(
        on_inspect,
        [rgb, tactile, background, clip, tab.part],
        [*panels, tab.clip_player],
        api_name=False,
        preprocess=False,  # image_path checks each image's header first
        show_progress_on=tab.status,  # a refusal is said there and in a toast; the panels stay
        # One after the other with the new-images reset below: an image changed while Inspect
        # runs retires that inspection when it lands, instead of being overtaken by it.
        concurrency_id="inspection",
        concurrency_limit=1,
    ).failure(  # the refusal was said in a toast; the status says where that leaves the operator
        # (a red "Error" stayed over it until the next upload: issue 54, 8)
        lambda: NOT_INSPECTED,
        None,
        tab.status,
        api_name=False,
        queue=False,
    )

    # A file that is not an image is refused as it arrives, with its reason; Gradio would
    # otherwise fail on it later, at Inspect, with a bare "Error" on every panel.
    for component, what in ((rgb, "RGB image"), (tactile, "tactile image"), (background, "background")):
        component.upload(_checked_upload(what), component, component, preprocess=False, api_name=False)
    clip.upload(_checked_clip_upload("press clip"), clip, clip, preprocess=False, api_name=False)

    def on_new_images(ins: Inspection | None, part_name, rgb, tac, bg, press, shown, request: gr.Request):
        # New images (uploaded, captured or cleared) are not the inspected part: the chat,
        # verdict and views about the old one go, and questions wait for Inspect. The
        # inspected part's press goes with it (a new clip, image or capture is another part).
        no_player = gr.update(value=None, visible=False)
        if ins is None:  # nothing inspected yet: the status says what the images allow
            out = [gr.update()] * (len(panels) + 1)
            if _is_ready_words(shown):  # what an earlier retirement said stays
                out[status_at] = _ready_words(rgb, tac)
            return (*out, no_player)
        if ins.sources and _sources(rgb, tac, bg, press) == ins.sources:
            # The change of the very files it was made from, landing after Inspect (a captured
            # press's images, Inspect pressed as they arrived: issue 54, 4): nothing is new.
            return (gr.update(),) * (len(panels) + 2)
        try:  # another user's session hash must not clear their inspection or learn its sample
            station.check_owner(_user(request), ins)
        except USER_ERRORS as exc:
            _fail(exc)
        # The Part field still naming the inspected part is cleared (issue 54, 3): new images
        # are most often another part, and stored under the last one's name two parts become
        # one in the store, its part history and export, and in the folds adaptation keeps a
        # part's examples in. A name typed since, for the new images, stays; another touch of
        # the same part takes its name again (the status line says so).
        stale = ins.part is not None and (part_name or "").strip() == ins.part
        note = f"New images: press *Inspect this pair* (sample {ins.sample_id} was the last one)."
        if stale:
            note += f" The Part field held {ins.part}'s name: type this part's (again, for {ins.part})."
        return None, [], note, "", None, "", *cleared_form(), ("" if stale else gr.update()), no_player

    for component in (rgb, tactile, background, clip):
        component.change(
            on_new_images,
            [state, tab.part, rgb, tactile, background, clip, tab.status],
            [*panels, tab.part, tab.clip_player],
            api_name=False,
            preprocess=False,  # the files as the page holds them, to compare with Inspect's
            concurrency_id="inspection",
        )


def _ready_words(rgb, tactile) -> str:
    """The Inspect status before anything is inspected: the first steps, or what Inspect will
    read from the images given."""
    if rgb and tactile:
        return "Ready: press *Inspect this pair*."
    if rgb:
        return "Ready to inspect by sight alone: a *Tactile image* adds touch (hardness reads it)."
    if tactile:
        return "Ready to inspect by touch alone: an *RGB image* adds sight (material reads it)."
    return FIRST_STEPS


def _is_ready_words(shown) -> bool:
    """Whether the status shows :func:`_ready_words`' own line (a note about the last part, a
    refusal or a stored sample is left to be read)."""
    text = str(shown or "").strip()
    return not text or text == FIRST_STEPS or text.startswith("Ready")


def _wire_questions(station: Station, state: gr.State, tab: InspectTab) -> None:
    """Questions, typed or from the quick buttons, answered as they stream."""
    chat, question, quick, correct_label = tab.chat, tab.question, tab.quick, tab.correct_label

    # While an answer streams, the question box and the quick buttons are off: a second
    # question sent meanwhile would carry the chat as it was, half-streamed, and its answer
    # would overwrite the rest of the first one on the page.
    # The correction form's written answer, reason, meant task and status: kept as they are
    # until a new answer arrives, which clears them (issue 54, 2: a typed answer and its reason
    # were saved against the next answer).
    keep = (gr.update(),) * 4
    busy = (*keep, *(gr.update(interactive=False),) * len(quick))
    ready = (*keep, *(gr.update(interactive=True),) * len(quick))
    fresh = ("", "", None, "", *(gr.update(interactive=True),) * len(quick))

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
            {"role": "user", "content": md_text(q)},
            {"role": "assistant", "content": ""},
        ]
        try:
            for item in station.stream(_user(request), ins, q):
                if isinstance(item, str):
                    messages[-1]["content"] = item
                    yield messages, ins, gr.update(value="", interactive=False), gr.update(), *busy
                else:
                    ans, _turn = item
                    messages[-1]["content"] = _answer_text(ans)
                    ins.turn_at[len(messages) - 1] = len(ins.turns) - 1
                    ins.turns[-1]["shown"] = messages[-1]["content"]  # for a correction made by editing
                    classes = station._classes(ans.task) or []
                    # An answer outside a closed set (the sorter's, a description) has no right
                    # label to pick: Gradio said "Value: Normal is not in the list of choices:
                    # []" when the dropdown was given one anyway (issue 54, 8).
                    yield (
                        messages,
                        ins,
                        gr.update(value="", interactive=True),
                        gr.update(choices=classes, value=ans.label if ans.label in classes else ""),
                        *fresh,
                    )
        except USER_ERRORS as exc:
            # Take the unanswered question back out, so the chat and the turns stay in step.
            gr.Warning(toast(one_line(exc)))
            yield messages[:-2], ins, gr.update(value=q, interactive=True), gr.update(), *ready
        except Exception as exc:  # a bug: said, logged, and the chat stays usable
            import logging

            logging.getLogger("vitatouch.app").exception("answer failed")
            gr.Warning(f"internal error: {type(exc).__name__}; the question was not answered")
            yield messages[:-2], ins, gr.update(value=q, interactive=True), gr.update(), *ready

    form = [tab.correct_text, tab.correct_reason, tab.correct_task, tab.correct_status]
    ask_outputs = [chat, state, question, correct_label, *form, *quick.values()]
    question.submit(on_ask, [question, chat, state], ask_outputs, api_name=False)
    for task, btn in quick.items():
        btn.click(
            _quick_handler(on_ask, QUICK_QUESTIONS[task]),
            [chat, state],
            ask_outputs,
            api_name=False,
        )


def _wire_corrections(station: Station, state: gr.State, tab: InspectTab) -> None:
    """Corrections (the form or an edited answer), likes, and a cleared chat."""
    chat, correct_status = tab.chat, tab.correct_status
    correct_label, correct_text, correct_reason = tab.correct_label, tab.correct_text, tab.correct_reason

    def on_correct(label, text, reason, messages, ins: Inspection | None, request: gr.Request, meant=None):
        if ins is None or not ins.turns:
            _fail(VitaTouchError("nothing to correct yet: ask a question first"))
        try:
            station.check_owner(_user(request), ins)
        except USER_ERRORS as exc:
            _fail(exc)
        turn = ins.turns[-1]
        text = (text or "").strip()
        if label and label not in (turn["classes"] or ()):
            # A value the page kept from an earlier answer, or typed: not this answer's class.
            # Beside written words, or for an answer with no classes, it is no label at all.
            if turn["classes"] and not text:
                _fail(
                    VitaTouchError(
                        f"{label!r} is not a class of this {turn['task']} answer: pick one from the list"
                    )
                )
            label = None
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
                meant_task=meant or None,
            )
        except USER_ERRORS as exc:
            _fail(exc)
        # The answer on the page says it was corrected (the model's own answer stays).
        at = [i for i, n in ins.turn_at.items() if n == len(ins.turns) - 1]
        messages = list(messages or [])
        if at and at[0] < len(messages):
            _show_correction(messages, at[0], turn, answer, cid, _text_of(messages[at[0]].get("content")))
        return f"Correction {cid} saved for turn {turn['id']}.", messages

    tab.correct_btn.click(
        on_correct,
        [correct_label, correct_text, correct_reason, chat, state, tab.correct_task],
        [correct_status, chat],
        api_name=False,
        show_progress_on=correct_status,
    )

    def on_edit(messages, ins: Inspection | None, data: gr.EditData, request: gr.Request):
        if ins is None or not isinstance(data.index, int):
            return gr.update()
        try:
            station.check_owner(_user(request), ins)
        except USER_ERRORS as exc:
            _fail(exc)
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
                station.check_owner(_user(request), ins)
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


def _live_depth(frame, background):
    """The live view's depth plot of one sensor frame."""
    from app.heightmap import depth_figure_png, depth_map

    return depth_figure_png(depth_map(frame, background))


def _preview(frame, background):
    """The press's live depth plot, or no change where a frame cannot be drawn (a grey or dark
    frame from a failing sensor): the capture goes on, and ends with its frames as recorded."""
    try:
        return _live_depth(frame, background)
    except USER_ERRORS:
        return gr.update()


def _device_choices() -> list[tuple[str, str]]:
    return [(d.label, d.value) for d in device_choices()]


#: How a corrected answer is marked on the page (after the model's answer and its badge).
#: What a misread question may have asked about (the correction form's last box).
MEANT_TASKS = ("hardness", "roughness", "material", "defect", "other")
CORRECTED_MARK = "\n\n<sub>corrected to "


def _show_correction(messages: list, i: int, turn: dict, answer: str, cid: int, fallback: str) -> None:
    """Message ``i`` as the model gave it (the turn's ``shown`` content, else ``fallback``) with
    the correction under it; the turn keeps what is now shown, for the next correction."""
    body = str(turn.get("shown") or fallback).split(CORRECTED_MARK)[0].rstrip()
    messages[i] = {
        **messages[i],
        "content": f"{body}{CORRECTED_MARK}**{md_text(answer)}** (correction {cid})</sub>",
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


def _quick_handler(on_ask, question: str):
    def handler(messages, ins, request: gr.Request):
        yield from on_ask(question, messages, ins, request)

    return handler
