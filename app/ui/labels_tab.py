"""The Labels tab: set a sample's label, add a class, and the audit history of every change."""

from __future__ import annotations

import gradio as gr
import pandas as pd

from app.security import AccessDenied
from app.services import Station
from app.ui.common import USER_ERRORS, _date, _fail, _user, md_text, toast
from storage.repository import AUDIT_ACTIONS, SampleFilter
from vitatouch.errors import VitaTouchError, one_line

#: Samples the picker shows (the newest first).
PICK_SHOWN = 16
#: Changes the audit history shows at a time (newest first).
AUDIT_SHOWN = 200
AUDIT_COLUMNS = ["when", "who", "action", "what", "change", "reason"]
HISTORY_COLUMNS = ["value", "source", "operator", "reason", "when"]


def _refused(exc: Exception) -> str:
    """A refusal on the tab's status line, and as a toast: the next action clears it (an error
    raised to the page would leave an "Error" badge on the line until then)."""
    gr.Warning(toast(one_line(exc)))
    return f"Not saved: {md_text(one_line(exc))}"


def build_labels_tab(station: Station, label_sets) -> None:
    """The Labels tab and its events; ``label_sets`` fills a label-set dropdown (the page's one
    handler, shared with the Adapt tab)."""
    with gr.Tab("Labels") as labels_tab:
        picker = _picker_ui()
        with gr.Row():
            l_sample = gr.Number(
                elem_id="label-sample",
                label="Sample id",
                precision=0,
                value=None,
                placeholder="pick one above",
            )
            l_set = gr.Dropdown(elem_id="label-set", label="Label set", choices=[], allow_custom_value=True)
            l_value = gr.Dropdown(elem_id="label-value", label="Class", choices=[], allow_custom_value=False)
            l_reason = gr.Textbox(label="Reason")
            l_btn = gr.Button("Set label", elem_id="label-btn", variant="primary")
        gr.Markdown("### New class")
        with gr.Row():
            c_set = gr.Textbox(label="Label set", value="defect")
            c_name = gr.Textbox(label="Class name", placeholder="e.g. Crack, edge")
            c_desc = gr.Textbox(label="Description")
            c_new = gr.Checkbox(label="New label set (create it if it does not exist)", value=False)
            c_btn = gr.Button("Create class", elem_id="class-btn")
        label_status = gr.Markdown(elem_id="label-status")
        history = gr.Dataframe(
            pd.DataFrame(columns=HISTORY_COLUMNS),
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
        audit_table = gr.Dataframe(
            pd.DataFrame(columns=AUDIT_COLUMNS), elem_id="audit-table", interactive=False, wrap=True
        )

    _wire_picker(station, picker, labels_tab, l_sample)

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
            ],
            columns=HISTORY_COLUMNS,  # an empty history keeps its headers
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
        component.change(on_pick_sample, [l_sample, l_set], history, api_name=False, show_progress="hidden")

    def on_label(sample_id, name, value, reason, request: gr.Request):
        if sample_id is None or not name or not value:
            return _refused(VitaTouchError("give a sample id, a label set and a class")), gr.update()
        try:
            station.set_label(_user(request), int(sample_id), name, value, reason or None)
            return f"Sample {int(sample_id)}: {md_text(name)} = {md_text(value)}.", _history(
                sample_id, name, _user(request)
            )
        except AccessDenied as exc:  # a role refusal is the call's failure
            _fail(exc)
        except USER_ERRORS as exc:  # said on the status line (and a toast), not left as an error badge
            return _refused(exc), gr.update()

    l_btn.click(
        on_label,
        [l_sample, l_set, l_value, l_reason],
        [label_status, history],
        api_name=False,
        show_progress_on=label_status,
    )

    def on_class(name, cls, desc, new_set, request: gr.Request):
        try:
            station.add_class(
                _user(request), (name or "").strip(), (cls or "").strip(), desc or None, new_set=bool(new_set)
            )
        except AccessDenied as exc:
            _fail(exc)
        except USER_ERRORS as exc:
            return _refused(exc), gr.update()
        return f"Class {md_text(repr(cls))} added to {md_text(repr(name))}.", label_sets(request)

    c_btn.click(
        on_class,
        [c_set, c_name, c_desc, c_new],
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
            columns=AUDIT_COLUMNS,
        )

    au_btn.click(
        on_audit,
        [au_operator, au_since, au_actions],
        [audit_note, audit_table],
        api_name=False,
        show_progress_on=audit_note,
    )


def _picker_ui() -> tuple:
    """The sample picker's components: (part box, button, gallery, the ids it shows)."""
    # Samples are picked from the newest (of a part, where one is given) instead of typed by
    # id (issue 54, 9); the id box stays for an id known from elsewhere.
    with gr.Row():
        p_part = gr.Textbox(label="Part (optional)", elem_id="label-pick-part", scale=2)
        p_btn = gr.Button("Show the newest samples", elem_id="label-pick-btn", scale=1)
    p_gallery = gr.Gallery(
        label="Click a sample to label it",
        columns=8,
        height=200,
        allow_preview=False,
        elem_id="label-pick",
    )
    return p_part, p_btn, p_gallery, gr.State([])


def _wire_picker(station: Station, picker: tuple, labels_tab, l_sample) -> None:
    """The picker's events: the newest samples shown when the tab opens or a part is given; a
    click puts the sample's id in ``l_sample``."""
    p_part, p_btn, p_gallery, p_ids = picker

    def on_recent(part_name, request: gr.Request):
        part_name = (part_name or "").strip()
        try:
            page = station.samples(_user(request), SampleFilter(part=part_name or None), per_page=PICK_SHOWN)
        except USER_ERRORS as exc:
            _fail(exc)
        pics, ids = [], []
        for smp in page.items:
            img = station.thumbnail(smp.rgb_sha) if smp.rgb_sha else None
            if img is None:
                img = station.thumbnail(smp.tactile_sha)
            if img is None:
                continue
            labels = ", ".join(f"{k}={v}" for k, v in smp.labels.items())
            pics.append((img, f"#{smp.id} {smp.part or '(no part)'}" + (f" · {labels}" if labels else "")))
            ids.append(smp.id)
        if not ids:
            gr.Info(
                f"No samples of part {part_name} yet."
                if part_name
                else "No samples yet: inspect a part first."
            )
        return pics, ids

    def on_pick(ids, evt: gr.SelectData):
        i = evt.index if isinstance(evt.index, int) else (evt.index or [None])[0]
        return ids[i] if isinstance(i, int) and 0 <= i < len(ids) else gr.update()

    p_btn.click(on_recent, [p_part], [p_gallery, p_ids], api_name=False)
    p_part.submit(on_recent, [p_part], [p_gallery, p_ids], api_name=False)
    labels_tab.select(on_recent, [p_part], [p_gallery, p_ids], api_name=False)
    p_gallery.select(on_pick, [p_ids], l_sample, api_name=False, queue=False)
