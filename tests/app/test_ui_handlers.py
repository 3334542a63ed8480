"""Handlers of the Review tab and the audit history, called as the page calls them."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from app.ui import build
from tests.app.helpers import handler, png, run_adapter, tiny_adapter
from vitatouch.errors import VitaTouchError


@pytest.fixture
def demo_station(station):
    """The page built on the app tests' station (tests/app/conftest.py)."""
    return build(station), station


def test_review_queue_steps_likes_and_dislikes(demo_station, tmp_path):
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    turns = [station.ask("ana", ins, q)[1] for q in ("Is it hard or soft?", "Is it smooth or rough?")]
    req = SimpleNamespace(username="ana", session_hash="s")
    pos, item, pics, table = handler(demo, "on_review_tab")(-1, req)  # opening the tab shows the first
    assert pos == 0 and item.startswith("**1/2**") and len(table) == 2
    # Issue 54, 8: the item's pair beside it, the item marked in the table, and the short
    # columns before the answer (they were off-screen behind long answers).
    assert [caption for _, caption in pics] == [f"#{ins.sample_id} RGB", f"#{ins.sample_id} touch"]
    assert list(table[""]) == ["▶", ""] and list(table.columns)[-1] == "answer"
    assert all(len(a) <= 60 for a in table["answer"]) and table["confidence"].iloc[0].endswith("%")
    assert handler(demo, "on_review_tab")(pos, req)[0] == pos  # and does not step on
    pos, _, _, table = handler(demo, "on_next")(-1, req)
    assert pos == 0 and len(table) == 2
    first = int(table.iloc[0]["turn"])
    assert list(handler(demo, "on_next")(pos, req)[3][""]) == ["", "▶"]  # the mark follows
    pos, _, _, table = handler(demo, "on_like_item")(pos, req)
    assert first not in set(table["turn"])  # a liked answer leaves the queue
    pos, _, _, table = handler(demo, "on_dislike_item")(pos, req)
    other = next(t for t in turns if t != first)
    assert station.store.get_turn(other).feedback == -1
    with pytest.raises(Exception, match="please log in"):
        handler(demo, "on_like_item")(0, SimpleNamespace(username=None, session_hash="s"))


def test_a_dislike_moves_the_review_cursor_on_not_back(demo_station, tmp_path):
    """Disliking the second item moves it to the front; the cursor goes on to the item that
    followed it, not back to the first one, already seen (issue: the operator's shift, 8)."""
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    for q in ("Is it hard or soft?", "Is it smooth or rough?", "Is it hard?"):
        station.ask("ana", ins, q)
    req = SimpleNamespace(username="ana", session_hash="s")
    pos, _, _, table = handler(demo, "on_review_tab")(-1, req)
    order = [int(t) for t in table["turn"]]
    pos, _, _, _ = handler(demo, "on_next")(pos, req)  # the second item
    pos, item, _, table = handler(demo, "on_dislike_item")(pos, req)
    assert f"turn {order[2]}" in item  # the third, next in line
    assert int(table.iloc[0]["turn"]) == order[1]  # the disliked one went first


def test_audit_table_shows_changes_and_filters(demo_station, tmp_path, monkeypatch):
    demo, station = demo_station
    station.add_class("eve", "defect", "Burr", "raised metal at an edge")
    ins = station.start("ana", png(tmp_path / "r.png", 3), None)
    station.set_label("ana", ins.sample_id, "defect", "Burr")
    req = SimpleNamespace(username="ana", session_hash="s")
    note, table = handler(demo, "on_audit")("", "", [], req)
    assert list(table.columns) == ["when", "who", "action", "what", "change", "reason"]
    assert {"new class", "label"} <= set(table["action"]) and note == f"{len(table)} change(s)."
    assert set(handler(demo, "on_audit")("eve", "", [], req)[1]["who"]) == {"eve"}
    assert set(handler(demo, "on_audit")("", "", ["new class"], req)[1]["action"]) == {"new class"}
    assert handler(demo, "on_audit")("", "2999-01-01", [], req)[1].empty
    with pytest.raises(Exception, match="is not a date"):
        handler(demo, "on_audit")("", "yesterday", [], req)
    # A full page says that older changes are past it.
    import app.ui

    monkeypatch.setattr(app.ui.labels_tab, "AUDIT_SHOWN", 1)
    note, table = handler(demo, "on_audit")("", "", [], req)
    assert len(table) == 1 and "newest 1 changes" in note


def test_a_recording_on_the_stations_disk_is_an_engineers_to_play(demo_station):
    from tests.realdata import TAXIM as real

    demo, _ = demo_station
    connect = handler(demo, "on_connect")
    with pytest.raises(Exception, match="may not import"):
        connect(str(real), "gelsight_mini", SimpleNamespace(username="ana", session_hash="a"))
    eve = SimpleNamespace(username="eve", session_hash="e")
    assert "Connected" in connect(str(real), "gelsight_mini", eve)


def test_new_images_retire_the_inspected_part_and_questions_wait_for_inspect(
    demo_station, tmp_path, monkeypatch
):
    import gradio as gr

    demo, station = demo_station
    warned = []
    monkeypatch.setattr(gr, "Warning", warned.append)
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    state, chat, note, verdict, depth, view, label, text, reason, meant, status, part, player = handler(
        demo, "on_new_images"
    )(ins, "", None, None, None, None, "", SimpleNamespace(username="ana", session_hash="s"))
    assert player["visible"] is False  # the old part's press clip goes too
    assert isinstance(part, dict)  # no part was named: the field is left as it is
    assert state is None and chat == [] and verdict == "" and depth is None and view == ""
    assert "Inspect" in note and str(ins.sample_id) in note
    # The correction form goes with the part: the old part's words, reason and "Correction 1
    # saved" must not be saved against the next part's answer (issue: the operator's shift, 1).
    assert label["choices"] == [] and label["value"] == "" and text == reason == status == ""
    assert meant is None
    # Gradio takes "value" out of an update as it sends it: the next part's clearing must not be
    # that same dict, emptied (the label of the part before stayed on the page, issue 54, 8).
    label.pop("value")
    again = station.start("ana", png(tmp_path / "r2.png", 3), png(tmp_path / "t2.png", 4))
    cleared = handler(demo, "on_new_images")(
        again, "", None, None, None, None, "", SimpleNamespace(username="ana", session_hash="s")
    )
    assert cleared[6]["value"] == ""
    out = list(
        handler(demo, "on_ask")(
            "Is it hard or soft?", [], state, SimpleNamespace(username="ana", session_hash="s")
        )
    )
    assert warned == ["upload a pair and press Inspect first"]
    assert (
        len(out) == 1 and out[0][0] == [] and out[0][2]["value"] == "Is it hard or soft?"
    )  # kept to ask again
    # Nothing inspected yet: nothing changes but the status, which says what to do next
    # (issue 54, 9: a first-step hint on an empty Inspect tab).
    from app.ui.inspect_tab import FIRST_STEPS

    empty = handler(demo, "on_new_images")(None, "", None, None, None, None, "", None)
    assert empty[2] == FIRST_STEPS and all(isinstance(v, dict) for i, v in enumerate(empty[:-1]) if i != 2)
    one = handler(demo, "on_new_images")(None, "", "rgb.png", None, None, None, FIRST_STEPS, None)
    assert one[2].startswith("Ready to inspect by sight alone")
    both = handler(demo, "on_new_images")(None, "", "rgb.png", "touch.png", None, None, one[2], None)
    assert both[2] == "Ready: press *Inspect this pair*."
    # What the retirement of a part said (its Part field's name among it) is not written over.
    kept = handler(demo, "on_new_images")(None, "", "rgb.png", "touch.png", None, None, note, None)
    assert isinstance(kept[2], dict)


def test_new_images_clear_the_part_field_still_naming_the_inspected_part(demo_station, tmp_path):
    """Issue 54, 3: obj0011's image was stored as part obj0006, the Part field kept from the part
    before; adaptation folds by part, so that puts one part's name on two parts."""
    demo, station = demo_station
    req = SimpleNamespace(username="ana", session_hash="s")
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2), part=" obj0006 ")
    assert ins.part == "obj0006" and station.store.get_sample(ins.sample_id).part == "obj0006"
    out = handler(demo, "on_new_images")(ins, "obj0006", None, None, None, None, "", req)
    assert out[-2] == "" and "held obj0006's name" in out[2]  # the field, the status line
    # A name typed since, for the new images, stays.
    out = handler(demo, "on_new_images")(ins, "obj0011", None, None, None, None, "", req)
    assert isinstance(out[-2], dict) and "held" not in out[2]


def test_the_change_of_the_files_an_inspection_was_made_from_does_not_retire_it(demo_station, tmp_path):
    """Issue 54, 4: Inspect pressed as a captured press's images arrived stored the pair, then
    those images' change events, landing after it, retired the inspection at once."""
    demo, station = demo_station
    req = SimpleNamespace(username="ana", session_hash="s")
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    ins.sources = ("/cache/r.png", "/cache/t.png", None, "/cache/press.zip")
    same = handler(demo, "on_new_images")(
        ins, "", {"path": "/cache/r.png"}, {"path": "/cache/t.png"}, None, {"path": "/cache/press.zip"}, "",
        req,
    )
    assert all(v == {"__type__": "update"} for v in same)  # nothing changes: not even the clip player
    new = handler(demo, "on_new_images")(
        ins, "", {"path": "/cache/other.png"}, {"path": "/cache/t.png"}, None, None, "", req
    )
    assert new[0] is None and "New images" in new[2]


def test_a_new_answer_clears_the_correction_forms_words_and_reason(demo_station, tmp_path):
    """Issue 54, 2: a defect answer corrected by typing, then a roughness answer picked and
    saved, stored the typed words and the old reason on the roughness turn."""
    demo, station = demo_station
    req = SimpleNamespace(username="ana", session_hash="s")
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    handler(demo, "on_correct")("", "It is soft, like rubber", "checked by hand", last[0], ins, req)
    steps = list(handler(demo, "on_ask")("How rough is the surface?", last[0], ins, req))
    *streaming, done = steps
    text, reason, meant, status = done[4:8]
    assert (text, reason, meant, status) == ("", "", None, "")
    assert all(isinstance(v, dict) for step in streaming for v in step[4:8])  # kept while it streams
    # A typed answer naming another task's class is refused, not stored as this one's.
    rough = ins.turns[-1]
    hardness = station.engine.tasks["hardness"][0]
    with pytest.raises(VitaTouchError, match=rf"'{hardness}' is a hardness class and this answer is about"):
        station.correct("ana", rough["id"], hardness)
    assert station.store.corrections(rough["id"]) == []
    # Unless the question is marked as one about that task.
    assert station.correct("ana", rough["id"], hardness, meant_task="hardness")


def test_an_empty_question_keeps_the_chat(demo_station, tmp_path, monkeypatch):
    import gradio as gr

    monkeypatch.setattr(gr, "Warning", lambda msg: None)
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    chat = [{"role": "user", "content": "Is it hard?"}, {"role": "assistant", "content": "Hard"}]
    out = list(handler(demo, "on_ask")("  ", chat, ins, SimpleNamespace(username="ana", session_hash="s")))
    assert len(out) == 1 and out[0][0] == chat and out[0][1] is ins
    assert not ins.turns


def test_a_file_that_is_not_an_image_is_refused_as_it_arrives(tmp_path, monkeypatch):
    import gradio as gr

    from app.ui import _checked_upload

    monkeypatch.setenv("GRADIO_TEMP_DIR", str(tmp_path))
    warned = []
    monkeypatch.setattr(gr, "Warning", warned.append)
    check = _checked_upload("RGB image")
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "empty.jpg").write_bytes(b"")
    assert check({"path": str(tmp_path / "text.png")}) is None
    assert check({"path": str(tmp_path / "empty.jpg")}) is None
    assert warned == ["RGB image is not an image", "RGB image is an empty file"]
    good = png(tmp_path / "ok.png", 1)
    assert check({"path": good}) == gr.update() and len(warned) == 2
    # Only files Gradio received: a path elsewhere on the station is not read.
    elsewhere = tmp_path.parent / "elsewhere.png"
    png(elsewhere, 2)
    assert check({"path": str(elsewhere)}) is None and "not an uploaded file" in warned[-1]


def test_a_correction_shows_on_the_answer_and_a_double_click_saves_it_once(demo_station, tmp_path):
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    req = SimpleNamespace(username="ana", session_hash="s")
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    chat = last[0]
    correct = handler(demo, "on_correct")
    msg, chat = correct("Soft", "", "", chat, ins, req)
    again, chat = correct("Soft", "", "", chat, ins, req)
    assert msg == again  # the same correction, not a second one
    assert len(station.store.corrections(ins.turns[-1]["id"])) == 1
    assert chat[-1]["content"].count("corrected to") == 1 and "**Soft**" in chat[-1]["content"]
    _, chat = correct("Hard", "", "on a second look", chat, ins, req)
    assert len(station.store.corrections(ins.turns[-1]["id"])) == 2
    assert chat[-1]["content"].count("corrected to") == 1 and "**Hard**" in chat[-1]["content"]


def test_an_import_says_why_rows_failed_and_can_add_new_classes(demo_station, tmp_path):
    demo, station = demo_station
    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    src = tmp_path / "in"
    src.mkdir()
    rows = ["rgb,tactile,tactile_background,part_id,defect"]
    for i, cls in enumerate(["Normal", "Crack", "Crack"]):
        png(src / f"r{i}.png", 10 + i)
        rows.append(f"r{i}.png,,,P-{i},{cls}")
    rows.append("missing.png,,,P-9,Normal")
    (src / "manifest.csv").write_text("\n".join(rows) + "\n")
    eve = SimpleNamespace(username="eve", session_hash="e")
    out = handler(demo, "on_import")("folder", str(src / "manifest.csv"), False, eve)
    # In words, not raw JSON (issue 54, 8).
    assert out.startswith("Imported 4 rows: 1 new sample, 0 already in the store, 3 not imported.")
    assert "Rows not imported:" in out and "unknown class 'Crack'" in out and "tick *Add new classes*" in out
    # The rows' words are escaped as Markdown (a name from a CSV is text): as the page shows them.
    shown = out.replace("\\", "")
    assert "missing.png" in shown and "--add-classes" not in shown
    out = handler(demo, "on_import")("folder", str(src / "manifest.csv"), True, eve)
    assert "2 new samples, 1 already in the store, 1 not imported." in out
    assert "Crack" in station.store.label_set("defect").classes


def test_activating_an_adapter_its_run_measured_worse_says_so():
    from app.ui import _worse_note

    runs = {
        1: SimpleNamespace(metrics_before={"accuracy": 0.444}, metrics_after={"accuracy": 0.222}),
        2: SimpleNamespace(metrics_before={"accuracy": 0.4}, metrics_after={"accuracy": 0.6}),
    }
    adapters = {
        10: SimpleNamespace(run_id=1),
        11: SimpleNamespace(run_id=2),
        12: SimpleNamespace(run_id=None),
    }
    station = SimpleNamespace(store=SimpleNamespace(get_adapter=adapters.get, get_run=runs.get))
    assert "22.2%, below the 44.4% without it" in _worse_note(station, 10)
    assert _worse_note(station, 11) == _worse_note(station, 12) == ""


def test_activating_an_adapter_too_weak_to_sort_says_the_sorter_will_hold(demo_station):
    demo, station = demo_station
    weak = tiny_adapter(station, "weak", metrics={"accuracy": 0.6, "n": 15})
    few = tiny_adapter(station, "few", metrics={"accuracy": 0.9, "n": 15})
    good = tiny_adapter(station, "good", metrics={"accuracy": 0.9, "n": 100})
    eve = SimpleNamespace(username="eve", session_hash="s")
    msg, _ = handler(demo, "on_activate")(weak, False, eve)
    assert msg == (
        "Active adapter: weak. The sorter holds every part with it: the defect adapter weak was right "
        "on 60.0% of 15 held-out pairs, under the 80% this station needs to sort on its own."
    )
    # 90% of 15 pairs is known to be at least 66% only: too few pairs to sort on.
    msg, _ = handler(demo, "on_activate")(few, False, eve)
    assert msg == (
        "Active adapter: few. The sorter holds every part with it: the defect adapter few was right "
        "on 90.0% of 15 held-out pairs: on so few pairs that is at least 66% (95% confidence), under "
        "the 80% this station needs to sort on its own; measure it on more held-out pairs."
    )
    msg, _ = handler(demo, "on_activate")(good, False, eve)
    assert msg == "Active adapter: good"
    # An adapter of another task is not what the sorter uses: nothing said about sorting.
    hard = tiny_adapter(station, "hard", metrics={"accuracy": 0.6}, task="hardness", classes=("Hard", "Soft"))
    msg, _ = handler(demo, "on_activate")(hard, False, eve)
    assert msg == "Active adapter: hard"
    # Measured worse than without it and too weak to sort: both said, in one sentence each.
    after = {"accuracy": 0.6, "n": 10, "held_out": "test"}
    worse = run_adapter(station, "worse", weak, before={"accuracy": 0.7}, after=after)
    msg, _ = handler(demo, "on_activate")(worse, False, eve)
    assert msg == (
        "Active adapter: worse. Careful: on its held-out test it scored 60.0%, below the 70.0% without "
        "it; *Roll back* returns to the previous one. The sorter holds every part with it: the defect "
        "adapter worse was right on 60.0% of 10 test pairs, under the 80% this station needs to sort "
        "on its own."
    )


def test_choosing_a_sample_and_label_set_shows_its_history(demo_station, tmp_path):
    demo, station = demo_station
    station.add_class("eve", "defect", "Burr", "raised metal at an edge")
    ins = station.start("ana", png(tmp_path / "r.png", 3), None)
    station.set_label("ana", ins.sample_id, "defect", "Burr", reason="seen at the edge")
    req = SimpleNamespace(username="ana", session_hash="s")
    table = handler(demo, "on_pick_sample")(ins.sample_id, "defect", req)
    assert list(table["value"]) == ["Burr"] and list(table["reason"]) == ["seen at the edge"]
    import gradio as gr

    assert handler(demo, "on_pick_sample")(None, "defect", req) == gr.update()
    unknown = handler(demo, "on_pick_sample")(99999, "defect", req)
    assert not isinstance(unknown, dict) and unknown.empty  # nothing yet: an empty history


def test_a_correction_by_editing_the_answer_keeps_the_models_answer_and_badge(demo_station, tmp_path):
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    req = SimpleNamespace(username="ana", session_hash="s")
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    chat = last[0]
    model_said = chat[1]["content"]
    edited = [chat[0], {**chat[1], "content": "Soft"}]  # what the page sends after the edit
    chat = handler(demo, "on_edit")(edited, ins, SimpleNamespace(index=1, value="Soft"), req)
    assert chat[1]["content"].startswith(model_said) and "corrected to **Soft**" in chat[1]["content"]
    assert station.store.corrections(ins.turns[-1]["id"])[-1].new_answer == "Soft"
    # The question itself is not the model's to correct: nothing changes.
    assert handler(demo, "on_edit")(edited, ins, SimpleNamespace(index=0, value="Hard?"), req) == {
        "__type__": "update"
    }


def test_a_written_correction_does_not_confirm_the_label_it_corrects(demo_station, tmp_path):
    """The Right-label box starts at the model's answer: a correction written in words leaves
    the label alone unless the box was changed (or the words are a class)."""
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    req = SimpleNamespace(username="ana", session_hash="s")
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    said = ins.turns[-1]["label"]
    other = next(c for c in ins.turns[-1]["classes"] if c != said)
    correct = handler(demo, "on_correct")
    correct(said, "squashes under a finger", "", last[0], ins, req)
    c = station.store.corrections(ins.turns[-1]["id"])[-1]
    assert c.new_answer == "squashes under a finger" and c.new_label is None
    correct(said, other, "", last[0], ins, req)  # the words are a class: that is the label
    assert station.store.corrections(ins.turns[-1]["id"])[-1].new_label == other
    correct(other, "it gives", "", last[0], ins, req)  # the box changed: its class
    assert station.store.corrections(ins.turns[-1]["id"])[-1].new_label == other


def test_a_label_the_page_kept_from_another_answer_is_no_label_and_no_raw_gradio_error(
    demo_station, tmp_path
):
    """Issue 54, 8: the page kept the Right-label box's value when its choices were emptied, and
    Gradio refused the next Save with "Value: Scratch is not in the list of choices: []". The
    box takes any value now, and the handler judges it against the answer's own classes."""
    demo, station = demo_station
    page_box = next(b for b in demo.blocks.values() if getattr(b, "label", None) == "Right label")
    assert page_box.allow_custom_value  # Gradio no longer refuses a value before the handler
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    req = SimpleNamespace(username="ana", session_hash="s")
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    correct = handler(demo, "on_correct")
    with pytest.raises(Exception, match="'Scratch' is not a class of this hardness answer: pick one"):
        correct("Scratch", "", "", last[0], ins, req)
    assert not station.store.corrections(ins.turns[-1]["id"])
    correct("Scratch", "squashes under a finger", "", last[0], ins, req)  # words: the box is ignored
    c = station.store.corrections(ins.turns[-1]["id"])[-1]
    assert c.new_answer == "squashes under a finger" and c.new_label is None


def test_an_edited_question_is_put_back(demo_station, tmp_path):
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    req = SimpleNamespace(username="ana", session_hash="s")
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    edited = [{**last[0][0], "content": "Is it squishy?"}, last[0][1]]
    data = SimpleNamespace(index=0, value="Is it squishy?", previous_value="Is it hard or soft?")
    chat = handler(demo, "on_edit")(edited, ins, data, req)
    assert chat[0]["content"] == "Is it hard or soft?" and not station.store.corrections(ins.turns[-1]["id"])


def test_an_adaptation_refusal_stays_on_the_status_line(demo_station, monkeypatch):
    import gradio as gr

    monkeypatch.setattr(gr, "Warning", lambda msg: None)
    demo, _ = demo_station
    eve = SimpleNamespace(username="eve", session_hash="e")
    run, status, *_ = handler(demo, "on_adapt")("defect", ["Normal", "Scratch"], 50, eve)
    assert run == gr.update() and status == "<b>Not queued:</b> no label set 'defect' (known: none yet)"


def test_the_verdict_box_says_what_its_adapter_measured_and_why_the_sorter_holds():
    from app.ui import _verdict_html

    v = {
        "verdict": "defect",
        "label": "Dent",
        "p_defect": 0.83,
        "sort": "hold for manual inspection",
        "model": {"checkpoint": "c", "adapter": "defect-starter"},
        "adapter_measured": {"accuracy": 0.5714, "n": 21, "accuracy_before": 0.5238},
        "why": "the defect adapter defect-starter was right on 57.1% of 21 held-out pairs, under the 80% "
        "this station needs to sort on its own",
    }
    page = _verdict_html(v)
    assert "DEFECT" in page and "P(defect) 83%" in page
    held = "<b style='color:inherit'>hold for manual inspection</b> (the defect adapter defect-starter"
    assert f"{held} was right on 57.1%" in page
    assert "Adapter defect-starter: right on 57.1% of 21 held-out pairs (52.4% without it)" in page
    assert "background:#e67e22" in page  # held: orange, whatever the verdict says
    sorted_part = _verdict_html({**v, "sort": "reject bin", "why": None, "adapter_measured": None})
    assert "Sorter: reject bin<br>" in sorted_part and "not measured on held-out pairs" in sorted_part
    assert "background:#c0392b" in sorted_part
    assert "Adapter" not in _verdict_html({**v, "model": {"checkpoint": "c", "adapter": None}})
    # An adapter adapted to one product line says which: its verdicts hold there.
    knows = _verdict_html({**v, "adapter_measured": {**v["adapter_measured"], "product": "machined blocks"}})
    assert "Adapter defect-starter (knows machined blocks): right on 57.1%" in knows
    # An unfamiliar pair leads with the hold, and shows no large probability (issue 54, 7).
    odd = _verdict_html(
        {**v, "familiar": False, "why": "the touch image is unlike anything the model learnt"}
    )
    assert "UNFAMILIAR: HELD" in odd and "P(defect)" not in odd and "DEFECT<" not in odd
    assert "The model's guess, not a finding: defect, most likely Dent" in odd and "unlike anything" in odd


def test_the_adapt_tab_says_what_an_adaptation_chose_and_why():
    from app.ui.adapt_tab import fusion_words

    after = {
        "fusion": {"vision": 0.0, "tactile_raw": 2.5, "llm": 0.4, "shared": 0.0},
        "components": {
            "vision": {"val_accuracy": 0.5, "weight": 0.0},
            "tactile_raw": {"val_accuracy": 1.0, "weight": 2.5},
            "llm": {"val_accuracy": 0.6667, "weight": 0.4},
        },
    }
    words = fusion_words(after)
    assert words.startswith("answers with touch (ImageNet features) x2.50, LLM with LoRA x0.40;")
    assert "RGB features 50" in words and "touch (ImageNet features) 100" in words
    assert "RGB features x" not in words  # a component with no weight is not said to answer
    assert fusion_words({"fusion": {"llm": 1.0}}) == "answers with LLM with LoRA x1.00"
    # Every component an adapter can weigh has its words, so none is left out of the sentence.
    from app.ui.adapt_tab import COMPONENT_NAMES
    from vitatouch.heads import COMPONENTS

    assert list(COMPONENT_NAMES) == list(COMPONENTS)
    frame = fusion_words({"fusion": {"tactile_frame": 1.5}})
    assert frame == "answers with touch difference (ImageNet, full frame) x1.50"
    # A cross-validated run (issue 48) says its figures are out of fold, and over what.
    from app.ui.adapt_tab import _before_after

    folded = {
        "fusion": {"tactile_raw": 1.0, "llm": 0.5},
        "components": {"tactile_raw": {"cv_accuracy": 0.75}, "llm": {"cv_accuracy": 0.5}},
        "held_out": "cross-validated",
    }
    assert fusion_words(folded).endswith(
        "; out of fold: touch (ImageNet features) 75.0%, LLM with LoRA 50.0%"
    )
    said = _before_after(
        {"accuracy": 0.5}, {**folded, "accuracy": 0.75, "n": 12, "cv_folds": 3, "cv_by": "part"}
    )
    assert "before → 75.0% after, out of fold (12 examples, all of which train the adapter" in said
    assert "3-fold cross-validation over their parts" in said
    few = _before_after({}, {**folded, "n": 12, "cv_folds": 3, "cv_by": "part", "same_parts": ["Dent"]})
    assert "over their parts; Dent over its examples" in few


def test_the_loss_curve_is_numeric_and_the_bar_fills_only_with_training():
    """The loss plot once drew each loss as a category tick (5.60 at the bottom, 3.34 at the
    top), and the bar was full at "preparing 24/24" while the run had just begun."""
    from app.ui.adapt_tab import _loss_frame, _progress_html

    frame = _loss_frame([{"step": 1, "loss": 5.5964}, {"step": 2, "loss": 3.3436}])
    assert all(str(t).startswith("float") for t in frame.dtypes)
    assert all(str(t).startswith("float") for t in _loss_frame([]).dtypes)  # empty too
    preparing = _progress_html(3, "running", {"phase": "preparing", "step": 24, "total": 24})
    assert "value=" not in preparing and "loss" not in preparing  # under way, not full
    training = _progress_html(
        3, "running", {"phase": "training", "step": 6, "total": 24, "loss": 2.5, "eta_s": 12.0}
    )
    assert "value='0.250'" in training and "loss 2.5" in training and "about 12 s left" in training
    # A run's cross-validation LoRAs, then the adapter itself (issue 48), run on one bar.
    fold = {"phase": "training", "step": 6, "total": 24, "fold": 2, "folds": 4}
    assert "cross-validation fold 2 of 3" in _progress_html(3, "running", fold)
    assert "the adapter itself" in _progress_html(3, "running", {**fold, "fold": 4})
    queued = _progress_html(3, "queued", {"phase": "preparing", "step": 24, "total": 24})
    assert "value='0.0'" in queued and "preparing" not in queued
    assert "<b>**" not in _progress_html(3, "failed", {})


def test_the_chats_defect_answer_and_the_verdict_show_the_same_two_figures():
    """ "P(defect) 68%, most likely Scratch" beside the chat's "Scratch, confidence 36%" read as
    a disagreement: both now name the class's share and the chance of any defect."""
    from app.services import defect_probability
    from app.ui.common import _answer_text, _verdict_html
    from vitatouch.inference import Answer

    scores = {"Normal": 0.32, "Scratch": 0.36, "Dent": 0.32}
    assert defect_probability(scores) == pytest.approx(0.68)
    ans = Answer("Scratch", "defect", "Scratch", 0.36, 10.0, {"checkpoint": "c", "adapter": "a"}, scores)
    text = _answer_text(ans)
    assert "confidence 36%" in text and "any defect 68%" in text
    v = {"verdict": "defect", "p_defect": 0.68, "label": "Scratch", "scores": scores, "sort": "reject bin"}
    html = _verdict_html(v)
    assert "P(defect) 68%" in html and "most likely Scratch (36%)" in html
    hard = Answer("Hard", "hardness", "Hard", 0.9, 10.0, {"checkpoint": "c", "adapter": None}, {"Hard": 0.9})
    assert "any defect" not in _answer_text(hard) and "press's force" not in _answer_text(hard)
    # A hardness answer read with the force its press recorded says so on its badge.
    pressed = Answer("Soft", "hardness", "Soft", 0.9, 10.0, {"checkpoint": "c", "press": True}, {"Soft": 0.9})
    assert "read with the press's force" in _answer_text(pressed)


@pytest.mark.parametrize("fmt", ["parquet", "jsonl"])
def test_an_export_hands_the_browser_every_file_it_wrote_in_one_zip(demo_station, tmp_path, fmt):
    """A parquet export writes three tables; the browser got only samples.parquet (issue: the
    operator's shift, 8). Either format now comes as one zip of everything written."""
    import zipfile

    demo, station = demo_station
    station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    zipped = handler(demo, "on_export")(fmt, SimpleNamespace(username="eve", session_hash="e"))
    # Named by format and time: two exports are told apart in a Downloads folder (issue 54, 8).
    from app.security import engineer_file

    assert re.fullmatch(rf"vitatouch-export-{fmt}-\d{{8}}-\d{{6}}\.zip", Path(zipped).name), zipped
    assert engineer_file(Path(zipped).name) == "export" and engineer_file("samples.jsonl") is None
    names = set(zipfile.ZipFile(zipped).namelist())
    if fmt == "parquet":
        assert {"samples.parquet", "samples.labels.parquet", "samples.corrections.parquet"} <= names
    else:
        assert any(n.endswith(".jsonl") for n in names)


def test_a_depth_views_warning_is_shown_as_one_with_its_command_in_code():
    """The uncalibrated-sensor note sat in small text under the 3D view with its backticks."""
    from app.ui.common import _note_html

    html = _note_html(
        "this sensor is not one the shipped calibration knows; calibrate it with `vitatouch calibrate`"
    )
    assert "<code>vitatouch calibrate</code>" in html and "`" not in html and "<sub>" not in html
    assert html.startswith("<div") and "Depth view:" in html
    assert _note_html("") == _note_html(None) == ""


def test_the_adapt_tab_shows_parts_and_what_the_chosen_k_measures(demo_station, tmp_path):
    """Before Adapt is pressed: each class's examples, the parts they are on and the largest K;
    then, for the K chosen, what the run would train and hold out, or what to label first
    (issue: the operator's shift, 3)."""
    demo, station = demo_station
    station.add_class("eve", "defect", "Crack, edge", "a crack reaching the edge")
    if "Normal" not in station.classes("ana", "defect"):
        station.add_class("eve", "defect", "Normal", "no defect")
    for j in range(6):
        ins = station.start("ana", png(tmp_path / f"c{j}.png", 10 + j), None, part=f"crack-{j % 2}")
        station.set_label("ana", ins.sample_id, "defect", "Crack, edge")
    for j in range(8):
        ins = station.start("ana", png(tmp_path / f"n{j}.png", 30 + j), None, part=f"normal-{j}")
        station.set_label("ana", ins.sample_id, "defect", "Normal")
    req = SimpleNamespace(username="ana", session_hash="s")
    table, _ = handler(demo, "on_counts")("defect", req)
    rows = {r["class"]: r for r in table.to_dict("records")}
    assert list(table.columns) == ["class", "examples", "parts", "K up to"]
    assert (
        rows["Crack, edge"]["examples"],
        rows["Crack, edge"]["parts"],
        rows["Crack, edge"]["K up to"],
    ) == (6, 2, 6)  # every example can train (issue 48)
    assert (rows["Normal"]["examples"], rows["Normal"]["parts"]) == (8, 8)
    on_plan = handler(demo, "on_plan")
    words = on_plan("defect", ["Normal", "Crack, edge"], 4, req)
    assert words.startswith("K=4: all 8 examples train the adapter")
    assert "Crack, edge is on fewer than 3 parts" in words
    refused = on_plan("defect", ["Normal", "Crack, edge"], 7, req)
    assert (
        refused.startswith("K=7 cannot run:")
        and "Crack, edge (6 examples on 2 parts: label 1 more)" in refused
    )


def test_an_unsure_reading_of_the_question_is_said_in_the_chat():
    from app.ui.common import _answer_text
    from vitatouch.inference import Answer
    from vitatouch.routing import Routing

    unsure = Routing("hardness", 0.5, 0.02, False, runner_up="roughness").to_dict()
    ans = Answer("Hard", "hardness", "Hard", 0.91, 5.0, {"checkpoint": "c"}, {"Hard": 0.91}, None, unsure)
    assert _answer_text(ans).startswith("*Reading this as a hardness question:* Hard")
    sure = Answer("Hard", "hardness", "Hard", 0.91, 5.0, {"checkpoint": "c"}, {"Hard": 0.91}, None, None)
    assert _answer_text(sure).startswith("Hard")


def test_a_labels_refusal_is_a_status_line_and_every_table_has_its_headers(demo_station, tmp_path):
    """A refused label or class is said on the status line (and a toast), not raised: a raised
    error leaves an "Error" badge on the tab until the next action. An empty table shows its
    column names, not "1 2 3" (issue: the operator's shift, 8)."""
    demo, station = demo_station
    req = SimpleNamespace(username="ana", session_hash="s")
    status, _ = handler(demo, "on_label")(None, "defect", "Scratch", "", req)
    assert status == "Not saved: give a sample id, a label set and a class"
    ins = station.start("ana", png(tmp_path / "r.png", 1), None)
    station.add_class("eve", "defect", "Scratch", "a groove")
    status, history = handler(demo, "on_label")(ins.sample_id, "defect", "No such class", "", req)
    assert status.startswith("Not saved: ") and "No such class" in status
    history = handler(demo, "on_pick_sample")(ins.sample_id, "defect", req)
    assert list(history.columns) == ["value", "source", "operator", "reason", "when"] and history.empty
    eve = SimpleNamespace(username="eve", session_hash="e")
    status, _ = handler(demo, "on_class")("defect", "", "", False, eve)
    assert status.startswith("Not saved: ")
    with pytest.raises(Exception, match="log in"):  # no user: still the call's failure
        handler(demo, "on_class")(
            "defect", "Crack", "", False, SimpleNamespace(username=None, session_hash="s")
        )
    for comp in demo.blocks.values():
        if type(comp).__name__ == "Dataframe":
            assert comp.value["headers"] and comp.value["headers"] != ["1", "2", "3"], comp.elem_id


def test_the_correction_form_can_say_the_question_was_misread(demo_station, tmp_path):
    """The form's "The question was about" box: the correction names the task the question
    asked about (issue: routing by meaning), and new images clear the box with the form."""
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    req = SimpleNamespace(username="ana", session_hash="s")
    *_, last = handler(demo, "on_ask")("Is it hard or soft?", [], ins, req)
    handler(demo, "on_correct")("", "It is smooth", "", last[0], ins, req, "roughness")
    c = station.store.corrections(ins.turns[-1]["id"])[-1]
    assert c.reason == f"read as a {ins.turns[-1]['task']} question; it asked about roughness"
    cleared = handler(demo, "on_new_images")(ins, "", None, None, None, None, "", req)
    assert cleared[-4] is None and cleared[-3] == ""  # the task box and the status line


def test_an_adapter_that_changes_nothing_is_not_activated_without_the_override(demo_station):
    """Issue 48: a run whose every component scored chance on real presses reported success and
    its adapter was offered like any other; activated, it changed nothing and nobody was told."""
    import gradio as gr

    demo, station = demo_station
    like = tiny_adapter(station, "like-noop", metrics={"accuracy": 0.5, "n": 20})
    nothing = {"why": "no component reads the classes better than chance on parts it did not see",
               "advice": ["label more parts of each class", "press with a force record"]}  # fmt: skip
    after = {"accuracy": 0.5, "n": 20, "held_out": "test", "no_gain": nothing}
    noop = run_adapter(station, "noop", like, before={"accuracy": 0.5}, after=after)
    eve = SimpleNamespace(username="eve", session_hash="s")
    active = station.engine.adapter_id
    with pytest.raises(VitaTouchError, match="changes nothing: no component reads"):
        station.activate("eve", noop)
    with pytest.raises(gr.Error, match="label more parts"):  # the Adapt tab says why, and what helps
        handler(demo, "on_activate")(noop, False, eve)
    assert station.engine.adapter_id == active  # nothing changed
    msg, _ = handler(demo, "on_activate")(noop, True, eve)  # the override
    assert msg.startswith("Active adapter: noop")
    reason = station.store.activations(station.base_model)[-1][1]
    assert "override" in reason


def test_a_press_of_one_frame_is_not_said_to_play_slowed(tmp_path, monkeypatch):
    """Issue 54, 8: a one-frame press was labelled "played at 0.04x"."""
    import numpy as np

    from app.services import Inspection
    from app.ui.common import _clip_view
    from vitatouch.tactile.clip import Clip

    monkeypatch.setenv("GRADIO_TEMP_DIR", str(tmp_path))
    frames = np.random.default_rng(0).integers(0, 255, (1, 48, 64, 3), dtype=np.uint8)
    still = _clip_view(Inspection(clip=Clip(frames, fps=25.0)))
    assert still["visible"] is True and "played at" not in still["label"]
    press = _clip_view(Inspection(clip=Clip(np.repeat(frames, 8, axis=0), fps=25.0)))
    assert "played at 0.16x" in press["label"]


def test_the_adapter_id_is_typed_or_picked_from_the_table_and_never_shows_zero(demo_station):
    """Issue 54, 8: the id box was a number box showing 0 (no adapter has id 0). It takes the
    id as typed ("3", "#3"), refuses an empty or zero one in one line, and a click on a row of
    the runs table fills it in."""
    demo, station = demo_station
    good = tiny_adapter(station, "good", metrics={"accuracy": 0.9, "n": 100})
    eve = SimpleNamespace(username="eve", session_hash="s")
    for typed in (f" {good} ", f"#{good}"):
        msg, _ = handler(demo, "on_activate")(typed, False, eve)
        assert msg == "Active adapter: good"
    for empty in ("", None, "0", "three"):
        with pytest.raises(Exception, match="give the adapter id from the table"):
            handler(demo, "on_activate")(empty, False, eve)
    from app.ui.adapt_tab import RUN_COLUMNS

    row = [None] * len(RUN_COLUMNS)
    row[RUN_COLUMNS.index("adapter id")] = float(good)  # as the table sends a number back
    assert handler(demo, "on_pick_row")(SimpleNamespace(row_value=row)) == str(good)
    row[RUN_COLUMNS.index("adapter id")] = None  # a run that made no adapter: the box stays
    assert handler(demo, "on_pick_row")(SimpleNamespace(row_value=row)) != str(good)


def test_the_labels_tab_picks_a_sample_from_the_newest_of_a_part(demo_station, tmp_path):
    """Issue 54, 9: Labels took a typed sample id only. The newest samples (of a part where one
    is given) are shown with their part and labels; a click gives the id to label."""
    demo, station = demo_station
    a1 = station.start("ana", png(tmp_path / "a1.png", 1), None, part="A-1").sample_id
    b1 = station.start("ana", png(tmp_path / "b1.png", 2), None, part="B-7").sample_id
    a2 = station.start("ana", None, png(tmp_path / "a2.png", 3), part="A-1").sample_id
    ana = SimpleNamespace(username="ana", session_hash="s")
    pics, ids = handler(demo, "on_recent")("", ana)
    assert ids[:3] == [a2, b1, a1] and pics[0][1].startswith(f"#{a2} A-1")  # newest first
    pics, ids = handler(demo, "on_recent")(" A-1 ", ana)
    assert ids == [a2, a1] and all("A-1" in caption for _, caption in pics)
    assert pics[0][0] is not None  # a touch alone still has a picture
    assert handler(demo, "on_pick")(ids, SimpleNamespace(index=1)) == a1
    assert handler(demo, "on_recent")("no such part", ana) == ([], [])


def test_backup_cancel_run_without_adapter_and_prev_do_what_they_say(demo_station, tmp_path):
    """Four controls no test pressed (issue 50): Backup writes a copy of the store an engineer
    can restore, Cancel stops the station's queued run, Run without adapter takes the adapter
    off, and Prev steps back through the review queue."""
    demo, station = demo_station
    eve = SimpleNamespace(username="eve", session_hash="e")
    ana = SimpleNamespace(username="ana", session_hash="a")
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    for q in ("Is it hard or soft?", "Is it smooth or rough?"):
        station.ask("ana", ins, q)

    said = handler(demo, "on_backup")(eve)
    folder = Path(re.search(r"Backup in (\S+):", said).group(1))
    assert folder.is_dir() and any(folder.iterdir()), said
    with pytest.raises(Exception, match="may not export"):  # an operator may not take the store away
        handler(demo, "on_backup")(ana)

    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    station.set_label("ana", ins.sample_id, "defect", "Normal")
    run = station.store.create_run(
        "defect", base_model=station.base_model, samples=[(ins.sample_id, "train")], hyperparameters={}
    )
    text, _ = handler(demo, "on_cancel")(None, eve)
    assert text == f"Run {run}: cancelled." and station.store.get_run(run).status == "cancelled"
    with pytest.raises(Exception, match="no queued or running run to cancel"):
        handler(demo, "on_cancel")(None, eve)

    adapter = tiny_adapter(station, "starter-like")
    station.activate("eve", adapter, override=True)
    assert station.engine.adapter_id is not None
    text, _ = handler(demo, "on_none")(None, eve)
    assert text.startswith("Active adapter: none") and station.engine.adapter_id is None

    pos, _, _, _ = handler(demo, "on_next")(-1, ana)
    pos, _, _, _ = handler(demo, "on_next")(pos, ana)
    assert pos == 1
    back, item, _, table = handler(demo, "on_prev")(pos, ana)
    assert back == 0 and item.startswith("**1/2**") and list(table[""]) == ["▶", ""]
