"""The Adapt tab: plan and run an adaptation on a label set (progress, loss curve, result), and
the runs and adapters with activate / run without / roll back."""

from __future__ import annotations

import html
from dataclasses import dataclass

import gradio as gr
import pandas as pd

from app.security import AccessDenied
from app.services import Station
from app.ui.common import USER_ERRORS, _fail, _pct, _user, toast
from finetune.jobs import MIN_K
from vitatouch.errors import VitaTouchError, one_line

COUNT_COLUMNS = ["class", "examples", "parts", "K up to"]
RUN_COLUMNS = ["run", "label set", "status", "before", "after", "adapter id", "adapter", "active", "error"]


@dataclass
class AdaptTab:
    """The Adapt tab's components."""

    tab: gr.Tab
    label_set: gr.Dropdown
    classes: gr.Dropdown
    k: gr.Slider
    adapt_btn: gr.Button
    cancel_btn: gr.Button
    counts: gr.Dataframe
    plan: gr.Markdown
    run: gr.State
    points: gr.State
    progress: gr.HTML
    curve: gr.LinePlot
    result: gr.Markdown
    confusion: gr.Image
    runs_table: gr.Dataframe
    act_id: gr.Textbox
    act_btn: gr.Button
    act_override: gr.Checkbox
    none_btn: gr.Button
    back_btn: gr.Button
    act_status: gr.Markdown
    timer: gr.Timer


def build_adapt_tab(station: Station, label_sets) -> AdaptTab:
    """The Adapt tab and its events; ``label_sets`` fills a label-set dropdown (the page's one
    handler, shared with the Labels tab)."""
    t = _layout()
    _wire_plan(station, t, label_sets)
    _wire_runs(station, t)
    _wire_adapters(station, t)
    return t


def _layout() -> AdaptTab:
    with gr.Tab("Adapt") as adapt_tab:
        with gr.Row():
            a_set = gr.Dropdown(elem_id="adapt-set", label="Label set", choices=[], allow_custom_value=True)
            # Custom values pass to the planner, which names any class the set has not.
            a_classes = gr.Dropdown(
                elem_id="adapt-classes",
                label="Classes",
                choices=[],
                multiselect=True,
                allow_custom_value=True,
            )
            a_k = gr.Slider(
                MIN_K,
                50,
                value=5,
                step=1,
                label="K (examples per class, all of which train)",
                elem_id="adapt-k",
            )
            a_btn = gr.Button("Adapt", variant="primary", elem_id="adapt-btn")
            a_cancel = gr.Button("Cancel run", elem_id="adapt-cancel")
        a_counts = gr.Dataframe(
            pd.DataFrame(columns=COUNT_COLUMNS), label="Examples per class", interactive=False
        )
        # What the chosen K trains and measures, or what to label first, before Adapt is pressed.
        a_plan = gr.Markdown(elem_id="adapt-plan")
        a_run = gr.State(None)
        a_points = gr.State([])  # the loss curve's points so far
        a_progress = gr.HTML()
        a_curve = gr.LinePlot(x="step", y="loss", title="Training loss", height=220)
        a_result = gr.Markdown(elem_id="adapt-result")
        a_confusion = gr.Image(
            label="Confusion (out of fold: each example by models that never saw its part)", interactive=False
        )
        gr.Markdown("### Runs and adapters")
        runs_table = gr.Dataframe(pd.DataFrame(columns=RUN_COLUMNS), interactive=False, elem_id="adapt-runs")
        with gr.Row():
            # A text box, not a number box: that showed 0, an id no adapter has (issue 54, 8).
            # Clicking a row of the table fills it in.
            act_id = gr.Textbox(
                label="Adapter id (click its row in the table)",
                placeholder="e.g. 3",
                elem_id="adapter-id",
            )
            act_btn = gr.Button("Activate", elem_id="adapter-activate")
            act_override = gr.Checkbox(
                label="even one that changes nothing",
                value=False,
                elem_id="adapter-override",
                info="an adapter whose run found no gain is refused without this",
            )
            none_btn = gr.Button("Run without adapter", elem_id="adapter-none")
            back_btn = gr.Button("Roll back", elem_id="adapter-rollback")
        act_status = gr.Markdown(elem_id="adapter-status")
        timer = gr.Timer(1.0, active=False)
    return AdaptTab(
        tab=adapt_tab,
        label_set=a_set,
        classes=a_classes,
        k=a_k,
        adapt_btn=a_btn,
        cancel_btn=a_cancel,
        counts=a_counts,
        plan=a_plan,
        run=a_run,
        points=a_points,
        progress=a_progress,
        curve=a_curve,
        result=a_result,
        confusion=a_confusion,
        runs_table=runs_table,
        act_id=act_id,
        act_btn=act_btn,
        act_override=act_override,
        none_btn=none_btn,
        back_btn=back_btn,
        act_status=act_status,
        timer=timer,
    )


def _wire_plan(station: Station, t: AdaptTab, label_sets) -> None:
    """The label set's classes and counts, and the runs table when the tab opens."""
    a_set, a_classes, a_counts, runs_table = t.label_set, t.classes, t.counts, t.runs_table

    a_set.focus(label_sets, None, a_set, api_name=False)

    def on_counts(name, request: gr.Request):
        empty = pd.DataFrame(columns=COUNT_COLUMNS)
        if not name:
            return empty, gr.update(choices=[], value=[])
        try:
            user = _user(request)
            classes = station.classes(user, name)
            counts = station.class_parts(user, name)
        except USER_ERRORS:
            return empty, gr.update(choices=[], value=[])
        # Every class of the set, those nobody labelled yet at 0 (a free-text set has no
        # classes: its values as they were labelled), with the parts their examples are on
        # (cross-validation holds out whole parts) and the largest K they allow: every example
        # can train (issue 48), and K=1 leaves nothing to hold out.
        shown = classes or list(counts)
        df = pd.DataFrame(
            [
                {
                    "class": c,
                    "examples": counts.get(c, (0, 0))[0],
                    "parts": counts.get(c, (0, 0))[1],
                    "K up to": _k_up_to(counts.get(c, (0, 0))[0]),
                }
                for c in shown
            ],
            columns=COUNT_COLUMNS,
        )
        return df, gr.update(choices=classes, value=classes)

    a_set.change(on_counts, a_set, [a_counts, a_classes], api_name=False)

    def on_plan(name, classes, k, request: gr.Request):
        if not name:
            return ""
        try:
            words = station.plan_words(_user(request), name, int(k), classes=list(classes or []))
        except USER_ERRORS as exc:
            words = one_line(exc)
        return html.escape(words, quote=False)

    # The classes follow the set (on_counts), so their change covers a new set as well.
    # The plan follows K however it is set: dragged, or typed in the slider's box (issue 54, 8:
    # a typed K left the plan of the K before).
    for trigger in (a_classes.change, t.k.change):
        trigger(on_plan, [a_set, a_classes, t.k], t.plan, api_name=False)

    def on_adapt_tab(request: gr.Request):
        try:
            return _runs_df(station, _user(request))
        except USER_ERRORS as exc:
            _fail(exc)

    t.tab.select(on_adapt_tab, None, runs_table, api_name=False)


def _wire_runs(station: Station, t: AdaptTab) -> None:
    """Start a run, cancel it, and follow it on the timer."""
    a_run, a_points, a_progress, timer, runs_table = t.run, t.points, t.progress, t.timer, t.runs_table

    def on_adapt(name, classes, k, request: gr.Request):
        try:
            # An emptied Classes box is a choice of none (refused), not "all of them".
            run_id = station.adapt(_user(request), name, int(k), classes=list(classes or []))
        except AccessDenied as exc:  # a role refusal is the call's failure
            _fail(exc)
        except USER_ERRORS as exc:  # a plan refused: said where the run's progress goes, and kept there
            gr.Warning(toast(one_line(exc)))
            keep = gr.update()
            # The progress box is HTML: markdown's asterisks would show as they are.
            return keep, f"<b>Not queued:</b> {html.escape(one_line(exc), quote=False)}", keep, keep, keep
        return run_id, f"Run {run_id} queued.", gr.Timer(active=True), _runs_df(station, _user(request)), []

    t.adapt_btn.click(
        on_adapt,
        [t.label_set, t.classes, t.k],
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
        return f"Run {run_id}: cancelled.", _runs_df(station, _user(request))

    t.cancel_btn.click(
        on_cancel, [a_run], [a_progress, runs_table], api_name=False, show_progress_on=a_progress
    )

    def on_tick(run_id, points, request: gr.Request):
        idle = (gr.update(),) * 4 + (gr.Timer(active=False), gr.update(), points)
        if run_id is None:
            return idle
        try:
            return _tick(station, int(run_id), points or [], _user(request))
        except Exception as exc:  # never leave a timer firing an error every second
            import logging

            logging.getLogger("vitatouch.app").exception("adaptation progress")
            gr.Warning(toast(f"progress unavailable: {one_line(exc)}"))
            return idle

    timer.tick(
        on_tick,
        [a_run, a_points],
        [a_progress, t.curve, t.result, t.confusion, timer, runs_table, a_points],
        api_name=False,
    )


def _wire_adapters(station: Station, t: AdaptTab) -> None:
    """Activate an adapter from the table, run without one, or roll back."""
    act_id, act_status, runs_table = t.act_id, t.act_status, t.runs_table

    def on_activate(adapter_id, override, request: gr.Request, none: bool = False, back: bool = False):
        try:
            if back:
                name = station.roll_back(_user(request))
            else:
                if not none:
                    adapter_id = int(str(adapter_id or "").strip().lstrip("#"))
                    if adapter_id < 1:  # ids start at 1
                        raise ValueError("no adapter id")
                name = station.activate(
                    _user(request), None if none else adapter_id, override=bool(override) and not none
                )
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
        return ". ".join(said) + ("." if len(said) > 1 else ""), _runs_df(station, _user(request))

    def on_none(adapter_id, request: gr.Request):
        return on_activate(adapter_id, False, request, none=True)

    def on_back(adapter_id, request: gr.Request):
        return on_activate(adapter_id, False, request, back=True)

    t.act_btn.click(
        on_activate,
        [act_id, t.act_override],
        [act_status, runs_table],
        api_name=False,
        show_progress_on=act_status,
    )
    t.none_btn.click(on_none, [act_id], [act_status, runs_table], api_name=False, show_progress_on=act_status)

    def on_pick_row(evt: gr.SelectData):
        row = getattr(evt, "row_value", None) or []
        at = RUN_COLUMNS.index("adapter id")
        value = row[at] if len(row) > at else None
        try:
            return str(int(float(value)))
        except (TypeError, ValueError):  # a run that made no adapter
            return gr.update()

    runs_table.select(on_pick_row, None, act_id, api_name=False, queue=False)
    t.back_btn.click(on_back, [act_id], [act_status, runs_table], api_name=False, show_progress_on=act_status)


def _runs_df(station: Station, user) -> pd.DataFrame:
    """The runs and the adapters (shipped ones too), which one is active, as the table shows them."""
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


def _loss_frame(points: list[dict]) -> pd.DataFrame:
    """The loss curve's points as numbers: an empty or mixed frame is of objects, which the plot
    draws as categories (each loss a tick, a falling loss drawn rising)."""
    return pd.DataFrame(points, columns=["step", "loss"]).astype({"step": float, "loss": float})


def _progress_html(run_id: int, status: str, p: dict) -> str:
    """A run's progress line and bar. The bar fills with the training steps only: the phases
    before (encoding, evaluating, preparing) count their own items, and a bar full at
    "preparing 24/24" would say the run is done when it has just begun; the bar is indeterminate
    then, and empty while the run waits in the queue."""
    phase = p.get("phase") if status == "running" else None
    words = [f"run {run_id}: <b>{html.escape(status)}</b>"]
    if phase:
        words.append(f"{html.escape(str(phase))} {p.get('step', '')}/{p.get('total', '')}")
    if phase and isinstance(p.get("fold"), int) and isinstance(p.get("folds"), int):
        # The cross-validation's LoRAs, then the one the station loads (issue 48).
        last = p["fold"] >= p["folds"]
        words.append(
            "the adapter itself" if last else f"cross-validation fold {p['fold']} of {p['folds'] - 1}"
        )
    if p.get("loss") is not None and phase in ("training", "validating"):
        words.append(f"loss {p['loss']}")
    if p.get("eta_s") is not None and phase == "training":
        words.append(f"about {p['eta_s']:.0f} s left")
    if phase in ("training", "validating") and p.get("total"):
        bar = f"<progress value='{p.get('step', 0) / p['total']:.3f}' max='1' style='width:100%'></progress>"
    elif phase:
        bar = "<progress max='1' style='width:100%'></progress>"  # indeterminate: under way
    else:
        done = 1.0 if status == "succeeded" else 0.0
        bar = f"<progress value='{done}' max='1' style='width:100%'></progress>"
    return f"<div>{' · '.join(words)}</div>{bar}"


def _tick(station: Station, run_id: int, points: list, user):
    """One timer tick of a run: its progress bar, loss curve and, once done, result and confusion."""
    r = station.run(user, run_id)
    p = r.progress or {}
    if p.get("phase") == "training" and p.get("loss") is not None:
        if not points or points[-1]["step"] != p["step"]:
            points = [*points, {"step": p["step"], "loss": p["loss"]}]
    pts = _loss_frame(points)
    bar = _progress_html(r.id, str(r.status), p)
    done = r.status in ("succeeded", "failed", "cancelled")
    result, confusion = gr.update(), gr.update()
    if done:
        b, a = r.metrics_before or {}, r.metrics_after or {}
        if a.get("history") and pts.empty:  # a run faster than the timer: its epochs
            pts = _loss_frame(
                [{"step": h["epoch"], "loss": h["loss"]} for h in a["history"] if h.get("loss") is not None]
            )
        result = (
            f"**{r.status}**"
            + (f": {r.error}" if r.error else "")
            + (f" · {_before_after(b, a)}" if a else "")
            + (f" · {fusion_words(a)}" if a.get("components") else "")
            + (
                f" · **Changes nothing:** {a['no_gain']['why']}. What would help: "
                f"{'; '.join(a['no_gain']['advice'])}. Not activated without the override."
                if isinstance(a.get("no_gain"), dict)
                else ""
            )
        )
        if r.adapter_id is not None:
            confusion = station.confusion_image(user, r.adapter_id)
    runs = _runs_df(station, user) if done else gr.update()
    if isinstance(result, str):
        result = html.escape(result)
    return bar, pts, result, confusion, gr.Timer(active=not done), runs, points


COMPONENT_NAMES = {
    "vision": "RGB features",
    "tactile": "touch encoder",
    "tactile_raw": "touch (ImageNet features)",
    "tactile_frame": "touch difference (ImageNet, full frame)",
    "shared": "shared space",
    "shared_vision": "RGB in the shared space",
    "shared_tactile": "touch in the shared space",
    "imprint": "imprint (depth, sharpness, area)",
    "imprint_growth": "imprint growth over the press",
    "llm": "LLM with LoRA",
}


def _k_up_to(n: int) -> int:
    """The largest K ``n`` labelled examples of a class allow (0 where none does)."""
    return n if n >= MIN_K else 0


def _before_after(before: dict, after: dict) -> str:
    """A run's before and after, and on what: out of fold for a cross-validated run (issue 48:
    every example trained the adapter, each scored by models that never saw its part)."""
    figures = f"accuracy {_pct(before.get('accuracy'))} before → {_pct(after.get('accuracy'))} after"
    if after.get("held_out") == "cross-validated":
        over = "its examples" if after.get("cv_by") == "example" else "their parts"
        few = [str(c) for c in after.get("same_parts") or []]
        if few and over == "their parts":  # those classes were folded over their examples
            over += f"; {', '.join(few)} over {'its' if len(few) == 1 else 'their'} examples"
        return (
            f"{figures}, out of fold ({after.get('n')} examples, all of which train the adapter; "
            f"{after.get('cv_folds')}-fold cross-validation over {over})"
        )
    return f"{after.get('held_out', 'validation')} {figures} ({after.get('n')} examples)"


def fusion_words(after: dict) -> str:
    """What an adaptation chose and why, in words: the components it weighs (with their
    weights) and each one's accuracy where it was measured: out of fold for a cross-validated
    run, on the validation split for a run of the older kind."""
    comps = after.get("components") or {}
    weights = after.get("fusion") or {}
    used = [c for c in COMPONENT_NAMES if weights.get(c, 0) > 0]
    chose = ", ".join(f"{COMPONENT_NAMES[c]} x{weights[c]:.2f}" for c in used) or "the LLM alone"
    folded = after.get("held_out") == "cross-validated"
    key, where = ("cv_accuracy", "out of fold") if folded else ("val_accuracy", "on validation")
    measured = ", ".join(
        f"{COMPONENT_NAMES[c]} {_pct(comps[c].get(key))}"
        for c in COMPONENT_NAMES
        if c in comps and comps[c].get(key) is not None
    )
    return f"answers with {chose}; {where}: {measured}" if measured else f"answers with {chose}"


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
