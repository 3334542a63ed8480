"""The robot cell's named endpoints (``/inspect``, ``/ask``) on hidden components, for
gradio_client: JSON in every case, a refusal included."""

from __future__ import annotations

import gradio as gr

from app.security import HOLD
from app.services import Station
from app.ui.common import USER_ERRORS, _user
from vitatouch.errors import one_line


def build_robot_api(station: Station) -> None:
    """The hidden rows behind ``/inspect`` and ``/ask``."""

    def api_inspect(
        rgb_file: str | None,
        tactile_file: str | None,
        part_name: str = "",
        background_file: str | None = None,
        client_key: str | None = None,
        tactile_clip_file: str | None = None,
        request: gr.Request = None,
    ) -> dict:
        """Inspect a pair: store it, answer the closed-set questions, return the verdict.
        ``background_file``: the tactile sensor's frame with nothing pressed (optional).
        ``client_key``: the robot's part and attempt id (optional): a retry under the same key,
        with the same images and part id, gets the first reply and stores nothing new; other
        images or another part under a key already used is a conflict: ``sort`` holds the part,
        ``conflict`` says which sample had the key and what differs, nothing is stored.
        ``tactile_clip_file``: the press as a clip (optional; a video, mp4/mov/avi/mkv, or the
        station's .zip of frames), beside the tactile image or instead of it (then its deepest
        frame is the tactile image)."""
        try:
            return station.robot_inspect(
                _user(request),
                rgb_file,
                tactile_file,
                part=part_name,
                background_path=background_file,
                client_key=client_key,
                clip_path=tactile_clip_file,
            )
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
        api_key = gr.Textbox(label="client_key")
        api_clip = gr.File(label="tactile_clip")
        api_out = gr.JSON()
        api_btn = gr.Button("inspect")
    api_btn.click(
        api_inspect, [api_rgb, api_tac, api_part, api_bg, api_key, api_clip], api_out, api_name="inspect"
    )
