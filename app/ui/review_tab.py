"""The Review tab: stored samples by filter, and the review queue (answers about unfamiliar
pairs first, then disliked ones, then the least confident) with its keyboard shortcuts."""

from __future__ import annotations

import gradio as gr
import pandas as pd

from app.services import Station, clip_words
from app.ui.common import USER_ERRORS, _date, _fail, _pct, _user, md_text
from storage.repository import SampleFilter
from vitatouch.errors import VitaTouchError

_FEEDBACK = {1: "like", -1: "dislike"}
#: The queue's columns: the short ones first, the answer (cut to :data:`ANSWER_CHARS`) last, so
#: confidence, input and feedback are on screen however long the answers (issue 54, 8); the
#: first column marks the item shown above the table.
QUEUE_COLUMNS = ["", "turn", "sample", "task", "confidence", "input", "feedback", "answer"]
ANSWER_CHARS = 60
CURRENT = "▶"
#: How the queue names a turn's pair: unlike what the model learnt, like it, or not judged.
_INPUT = {False: "unfamiliar", True: "familiar", None: "-"}

#: The queue's keys (j next, k back, l like, d dislike), for the page's ``js``: they click its buttons.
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


def _cut(text: str, n: int = ANSWER_CHARS) -> str:
    """An answer as the queue's table shows it: one line, at most ``n`` characters."""
    words = " ".join(str(text).split())
    return words if len(words) <= n else words[: n - 1].rstrip() + "…"


def build_review_tab(station: Station) -> None:
    """The Review tab and its events."""
    with gr.Tab("Review") as review_tab:
        with gr.Row():
            f_part = gr.Textbox(label="Part")
            f_set = gr.Textbox(label="Label set")
            f_operator = gr.Textbox(label="Operator")
            f_since = gr.Textbox(label="Since (YYYY-MM-DD)")
            browse_btn = gr.Button("Show samples")
        gallery = gr.Gallery(label="Samples (RGB | touch)", columns=8, height=260)
        samples_table = gr.Dataframe(
            pd.DataFrame(columns=["id", "part", "operator", "created", "labels", "touch"]),
            label="Samples",
            interactive=False,
        )
        gr.Markdown(
            "### Review queue: unfamiliar inputs first, then disliked, then lowest confidence"
            " (keys: j next, k back, l like, d dislike)"
        )
        with gr.Row():
            prev_btn = gr.Button("Previous", elem_id="review-prev", size="sm")
            next_btn = gr.Button("Next", elem_id="review-next", size="sm")
            like_btn = gr.Button("Like (l)", elem_id="review-like", size="sm")
            dislike_btn = gr.Button("Dislike (d)", elem_id="review-dislike", size="sm")
        queue_pos = gr.State(-1)  # the first "Next" shows the first item
        with gr.Row():
            queue_item = gr.Markdown(elem_id="review-item")
            # The pair the answer is about, beside it: an answer is judged with its images.
            queue_pics = gr.Gallery(
                label="The item's pair (RGB | touch)", columns=2, height=140, scale=0, min_width=240,
                elem_id="review-pics",
            )  # fmt: skip
        queue_table = gr.Dataframe(
            pd.DataFrame(columns=QUEUE_COLUMNS),
            label="Queue",
            interactive=False,
            wrap=True,
            elem_id="review-queue",
        )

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
                    # A press: its clip (the thumbnail is its contact frame); else one frame.
                    "touch": clip_words(s.clip) or ("one frame" if s.tactile_sha else "-"),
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
            return 0, "The queue is empty.", [], pd.DataFrame(columns=QUEUE_COLUMNS)
        pos = max(0, min(len(items) - 1, pos + step))
        t = items[pos]
        try:
            sample = station.store.get_sample(t.sample_id)
            pics = [
                (img, f"#{t.sample_id} {what}")
                for sha, what in ((sample.rgb_sha, "RGB"), (sample.tactile_sha, "touch"))
                if (img := station.thumbnail(sha, size=160)) is not None
            ]
        except USER_ERRORS:  # a sample gone since: the answer is still shown
            pics = []
        md = (
            f"**{pos + 1}/{len(items)}** · sample {t.sample_id} · turn {t.id} · *{md_text(t.question)}* → "
            f"**{md_text(t.answer)}** (confidence {_pct(t.confidence) or '-'}, "
            f"{'**unfamiliar input**, ' if t.familiar is False else ''}"
            f"feedback {_FEEDBACK.get(t.feedback, '-')})"
        )
        df = pd.DataFrame(
            [
                {
                    "": CURRENT if i == pos else "",
                    "turn": x.id,
                    "sample": x.sample_id,
                    "task": x.task,
                    "confidence": _pct(x.confidence) or "-",
                    "input": _INPUT[x.familiar],
                    "feedback": _FEEDBACK.get(x.feedback, "-"),
                    "answer": _cut(x.answer),
                }
                for i, x in enumerate(items)
            ],
            columns=QUEUE_COLUMNS,
        )
        return pos, md, pics, df

    def on_next(p, request: gr.Request):
        return on_queue(p, 1, request)

    def on_prev(p, request: gr.Request):
        return on_queue(p, -1, request)

    def _rate(pos, liked: bool, request):
        try:
            items = station.review_queue(_user(request), limit=50)
            if not items or pos < 0:
                _fail(VitaTouchError("step to a queue item first (Next)"))
            at = min(pos, len(items) - 1)
            turn = items[at]
            following = items[at + 1].id if at + 1 < len(items) else None
            station.feedback(_user(request), turn.id, liked)
            # The rated answer moves (disliked: forward; liked: out of the queue): go on to the
            # answer that followed it, never back to one already seen.
            ids = [t.id for t in station.review_queue(_user(request), limit=50)]
        except USER_ERRORS as exc:
            _fail(exc)
        gr.Info(f"Turn {turn.id}: {'liked' if liked else 'disliked'}.")
        pos = ids.index(following) if following in ids else max(0, min(at, len(ids) - 1))
        return on_queue(pos, 0, request)

    def on_review_tab(p, request: gr.Request):
        # Opening the tab shows the queue where the operator left it (its first item at first).
        return on_queue(max(p, 0), 0, request)

    def on_like_item(p, request: gr.Request):
        return _rate(p, True, request)

    def on_dislike_item(p, request: gr.Request):
        return _rate(p, False, request)

    queue_outputs = [queue_pos, queue_item, queue_pics, queue_table]
    review_tab.select(on_review_tab, [queue_pos], queue_outputs, api_name=False)
    like_btn.click(on_like_item, [queue_pos], queue_outputs, api_name=False)
    dislike_btn.click(on_dislike_item, [queue_pos], queue_outputs, api_name=False)
    next_btn.click(on_next, [queue_pos], queue_outputs, api_name=False)
    prev_btn.click(on_prev, [queue_pos], queue_outputs, api_name=False)
