"""One whole operator shift in headless Chromium (Debian's, through playwright), the store
checked after every step: two parts inspected in a row and each answer corrected, a new defect
class labelled on both parts, an adaptation on the ``test`` preset, its adapter activated and
rolled back, and the store exported as parquet."""

from __future__ import annotations

import io
import re
import shutil
import zipfile
from pathlib import Path

import pandas as pd
import pytest

from app.services import Station
from app.ui import launch
from storage.repository import SampleFilter
from tests.app.helpers import add_defect_examples, free_port, open_station_page, tinted_png, tiny_adapter

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed"),
]
#: Long waits: the machine may be busy with other work while the page and the worker run.
WAIT = 120_000


def _count(station: Station) -> int:
    return station.store.page_samples(SampleFilter(), per_page=1).total


def _pick(page, box, option: str) -> None:
    """Choose ``option`` in a dropdown (its input ``box``)."""
    box.click()
    page.get_by_role("option", name=option, exact=True).click()


def _before_the_shift(station: Station, tmp_path: Path) -> tuple[int, int]:
    """Normal and Scratch examples on three parts each, a sample of part A from an earlier
    shift, and the station's defect adapter active (as the shipped starter is on a real
    station: roll back returns to it). Returns (the earlier sample of A, the adapter's id)."""
    add_defect_examples(station, tmp_path)
    earlier_a, _, _ = station.store.add_labelled_sample(
        rgb=Path(tinted_png(tmp_path / "a0.png", 40, 2)).read_bytes(), part="A", operator="ana"
    )
    starter = tiny_adapter(station, "starter", metrics={"accuracy": 0.9, "n": 50})
    station.activate(None, starter, reason="the station's adapter before the shift")
    return earlier_a, starter


class InspectPage:
    """The Inspect tab of one page: upload, inspect, ask and correct, each checked in the store."""

    def __init__(self, page, station: Station) -> None:
        self.page, self.station = page, station
        self.status = page.locator("#inspect-status")
        self.correct_status = page.locator("#correct-status")
        self.right_label = page.get_by_label("Right label")
        self.in_words = page.get_by_label("Or the right answer, in words")
        self.reason = page.get_by_label("Reason (optional)")

    def upload(self, rgb: str, tactile: str) -> None:
        from playwright.sync_api import expect

        self.page.locator("#rgb-input input[type=file]").set_input_files(rgb)
        self.page.locator("#tactile-input input[type=file]").set_input_files(tactile)
        expect(self.page.locator("#rgb-input img")).to_be_visible(timeout=WAIT)
        expect(self.page.locator("#tactile-input img")).to_be_visible(timeout=WAIT)

    def inspect(self, part: str) -> int:
        """Inspect the pair as ``part``; the stored sample's id."""
        from playwright.sync_api import expect

        self.page.get_by_placeholder("part number or name (optional)").fill(part)
        self.page.click("#inspect-btn")
        expect(self.status).to_contain_text("stored", timeout=WAIT)
        sid = int(re.search(r"Sample (\d+) stored", self.status.inner_text()).group(1))
        s = self.station.store.get_sample(sid)
        assert (s.part, s.rgb_sha is not None, s.tactile_sha is not None) == (part, True, True)
        return sid

    def ask(self, task: str, answers: int) -> None:
        from playwright.sync_api import expect

        self.page.click(f"#quick-{task}")
        expect(self.page.locator("#chat .bot")).to_have_count(answers, timeout=WAIT)
        expect(self.right_label).not_to_have_value("", timeout=WAIT)  # the form has the answer

    def save(self) -> tuple[int, int]:
        """Save the correction; (its id, the turn it corrected), as the page says them."""
        from playwright.sync_api import expect

        self.page.click("#correct-btn")
        expect(self.correct_status).to_contain_text("saved", timeout=WAIT)
        found = re.search(r"Correction (\d+) saved for turn (\d+)", self.correct_status.inner_text())
        return int(found.group(1)), int(found.group(2))


def test_one_whole_shift_in_the_browser(tmp_path, test_checkpoint):
    from playwright.sync_api import expect, sync_playwright

    station = Station(tmp_path / "data", checkpoint=test_checkpoint, worker_idle_exit_s=2)
    base = station.base_model
    earlier_a, starter = _before_the_shift(station, tmp_path)
    before = _count(station)
    port = free_port()
    launch(station, port=port, block=False)
    try:
        with sync_playwright() as p:
            browser, page = open_station_page(p, port, CHROMIUM)
            page.get_by_text("Correct the last answer").click()  # open for the whole shift
            tab = InspectPage(page, station)

            # Part A: inspect, ask its hardness, correct the label the model gave.
            tab.upload(tinted_png(tmp_path / "rgb-a.png", 50, 2), tinted_png(tmp_path / "tac-a.png", 51, 2))
            sample_a = tab.inspect("A")
            assert _count(station) == before + 1
            tab.ask("hardness", 1)
            said = tab.right_label.input_value()
            assert said in ("Hard", "Soft")
            right = "Soft" if said == "Hard" else "Hard"
            _pick(page, tab.right_label, right)
            tab.reason.fill("checked with the durometer")
            corr_a, turn_a = tab.save()
            turn = station.store.get_turn(turn_a)
            assert (turn.sample_id, turn.task, turn.label) == (sample_a, "hardness", right)
            [c] = station.store.corrections(turn_a)
            assert (c.id, c.old_answer, c.new_answer, c.new_label) == (
                corr_a,
                turn.model_answer,
                right,
                right,
            )
            assert c.reason == "checked with the durometer"
            assert station.store.get_sample(sample_a).labels["hardness"] == right

            # Part B: its images retire part A on the page, the correction form with it.
            tab.upload(tinted_png(tmp_path / "rgb-b.png", 60, 1), tinted_png(tmp_path / "tac-b.png", 61, 1))
            expect(tab.status).to_contain_text(f"sample {sample_a} was the last one", timeout=WAIT)
            # New images clear the Part field that still named A (issue 54, 3).
            expect(page.get_by_placeholder("part number or name (optional)")).to_have_value("")
            expect(tab.correct_status).to_have_text("", timeout=WAIT)
            for box in (tab.right_label, tab.reason, tab.in_words):
                expect(box).to_have_value("")
            expect(page.locator("#chat .bot")).to_have_count(0)
            assert _count(station) == before + 1  # nothing stored until Inspect
            sample_b = tab.inspect("B")
            assert _count(station) == before + 2 and sample_b != sample_a
            tab.ask("roughness", 1)
            tab.in_words.fill("Textured: a fine knurl under the lamp")
            tab.reason.fill("seen under the lamp")
            corr_b, turn_b = tab.save()
            turn = station.store.get_turn(turn_b)
            assert (turn.sample_id, turn.task, turn_b != turn_a) == (sample_b, "roughness", True)
            [c] = station.store.corrections(turn_b)
            assert (c.id, c.new_answer, c.new_label) == (
                corr_b,
                "Textured: a fine knurl under the lamp",
                None,
            )
            assert [c.id for c in station.store.corrections(turn_a)] == [corr_a]  # A's as it was
            assert "roughness" not in station.store.get_sample(sample_b).labels  # words: no label
            # The next answer clears the typed words and the reason (issue 54, 2): a label
            # picked for it is stored with its own text alone.
            tab.ask("hardness", 2)
            expect(tab.in_words).to_have_value("", timeout=WAIT)
            expect(tab.reason).to_have_value("")
            expect(tab.correct_status).to_have_text("")
            said_b = tab.right_label.input_value()
            _pick(page, tab.right_label, "Soft" if said_b == "Hard" else "Hard")
            corr_c, turn_c = tab.save()
            [c] = station.store.corrections(turn_c)
            assert (c.id, c.new_answer, c.reason) == (corr_c, c.new_label, None) and turn_c != turn_b
            # A sorting question typed in the chat gets the sorter's decision, as the robot API
            # and the verdict box give it (issue 54, 1).
            page.locator("#question textarea").fill("Pass or fail?")
            page.locator("#question textarea").press("Enter")
            expect(page.locator("#chat .bot")).to_have_count(3, timeout=WAIT)
            sorter_words = re.compile("Hold for manual inspection|Reject bin|Pass to the next station")
            expect(page.locator("#chat .bot").last).to_contain_text(sorter_words, timeout=WAIT)  # answered
            from sqlalchemy import select

            from storage.models import Turn

            with station.store.session() as s:
                asked = s.scalars(select(Turn.id).where(Turn.question == "Pass or fail?")).all()
            assert len(asked) == 1, page.locator("#chat .bot").last.inner_text()
            sorted_turn = station.store.get_turn(asked[0])
            assert sorted_turn.task == "defect"
            decision = sorted_turn.answer
            assert decision.split(":")[0] in (
                "Hold for manual inspection",
                "Reject bin",
            ) or decision.startswith("Pass to the next station"), decision
            expect(page.locator("#chat .bot").last).to_contain_text(decision.split(":")[0])
            named = {e.target for e in station.store.audit(actions=["correction"])}
            assert named == {
                f"turn {turn_a} of sample {sample_a} (part A)",
                f"turn {turn_b} of sample {sample_b} (part B)",
                f"turn {turn_c} of sample {sample_b} (part B)",
            }

            # Labels: the history names each correction's sample and part; a new defect class,
            # labelled on both parts (the earlier sample of A too: K=3 needs three examples).
            page.get_by_role("tab", name="Labels").click()
            page.click("#audit-btn")
            for target in named:
                expect(page.locator("#audit-table")).to_contain_text(target, timeout=WAIT)
            page.get_by_label("Class name").fill("Dent")
            page.get_by_label("Description").fill("a dent in the face, seen under the lamp")
            page.click("#class-btn")
            expect(page.locator("#label-status")).to_contain_text("Class 'Dent' added", timeout=WAIT)
            assert station.store.label_set("defect").classes == ("Normal", "Scratch", "Dent")
            page.locator("#label-set input").fill("defect")
            page.locator("#label-set input").press("Enter")
            page.wait_for_timeout(800)
            _pick(page, page.locator("#label-value input"), "Dent")
            for sid in (earlier_a, sample_a, sample_b):
                page.locator("#label-sample input").fill(str(sid))
                page.click("#label-btn")
                done = f"Sample {sid}: defect = Dent"
                expect(page.locator("#label-status")).to_contain_text(done, timeout=WAIT)
                assert station.store.get_sample(sid).labels["defect"] == "Dent"
            # The correction's label is still there beside the new one.
            assert station.store.get_sample(sample_a).labels == {"hardness": right, "defect": "Dent"}

            # Adapt at K=3: every example trains the adapter; Dent is on two parts, too few to
            # hold one out, so its examples are held out one by one (said before Adapt is pressed).
            page.get_by_role("tab", name="Adapt").click()
            page.locator("#adapt-k input[type=number]").fill("3")
            page.locator("#adapt-k input[type=number]").press("Enter")
            page.locator("#adapt-set input").fill("defect")
            page.locator("#adapt-set input").press("Enter")
            plan = page.locator("#adapt-plan")
            expect(plan).to_contain_text("K=3: all 9 examples train the adapter", timeout=WAIT)
            expect(plan).to_contain_text("Dent is on fewer than 3 parts")
            page.click("#adapt-btn")
            expect(page.locator("#adapt-result")).to_contain_text("succeeded", timeout=240_000)
            expect(page.locator("#adapt-result")).to_contain_text("out of fold")
            [run] = station.store.runs()
            assert run.status == "succeeded" and run.adapter_id is not None
            assert run.hyperparameters["k"] == 3 and run.hyperparameters["same_parts"] == ["Dent"]
            assert set(run.hyperparameters["classes"]) == {"Normal", "Scratch", "Dent"}
            used = {sid: label for sid, _, label in station.store.get_run(run.id, with_samples=True).samples}
            assert used[earlier_a] == used[sample_a] == used[sample_b] == "Dent"
            adapter = station.store.get_adapter(run.adapter_id)
            assert adapter.run_id == run.id and station.store.active_adapter(base).id == starter

            # Activate it, then roll back to the station's adapter before it.
            page.locator("#adapter-id").locator("input, textarea").first.fill(str(adapter.id))
            page.click("#adapter-activate")
            expect(page.locator("#adapter-status")).to_contain_text(
                f"Active adapter: {adapter.name}", timeout=WAIT
            )
            assert station.store.active_adapter(base).id == adapter.id
            assert station.engine.adapter_id == adapter.name
            page.click("#adapter-rollback")
            expect(page.locator("#adapter-status")).to_contain_text("Active adapter: starter", timeout=WAIT)
            assert station.store.active_adapter(base).id == starter and station.engine.adapter_id == "starter"
            assert [a for a, _ in station.store.activations(base)][-3:] == [starter, adapter.id, starter]

            # Export as parquet: one zip of its three tables, served to the page.
            page.get_by_role("tab", name="Data").click()
            _pick(page, page.get_by_label("Export format"), "parquet")
            page.click("#export-btn")
            link = page.locator("a[href*='/vitatouch-export-parquet-']")
            expect(link).to_be_visible(timeout=WAIT)
            with page.expect_download(timeout=WAIT) as got:
                link.click()
            served = Path(got.value.path()).read_bytes()
            browser.close()
        [written] = (station.data_dir / "exports").glob("*/vitatouch-export-parquet-*.zip")
        assert written.read_bytes() == served
        with zipfile.ZipFile(io.BytesIO(served)) as z:
            tables = {name: pd.read_parquet(io.BytesIO(z.read(name))) for name in z.namelist()}
        assert sorted(tables) == ["samples.corrections.parquet", "samples.labels.parquet", "samples.parquet"]
        samples = tables["samples.parquet"].set_index("sample_id")
        assert len(samples) == _count(station) == before + 2
        assert set(samples.index[samples["label_defect"] == "Dent"]) == {earlier_a, sample_a, sample_b}
        assert samples.loc[sample_a, "label_hardness"] == right
        corrections = tables["samples.corrections.parquet"]
        assert sorted(zip(corrections["turn_id"], corrections["sample_id"], strict=True)) == [
            (turn_a, sample_a),
            (turn_b, sample_b),
            (turn_c, sample_b),
        ]
    finally:
        import gradio as gr

        gr.close_all()
        station.close()
