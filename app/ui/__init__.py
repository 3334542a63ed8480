"""The operator workstation: a Gradio 6 app over :class:`app.services.Station`.

Tabs: Inspect (pair, chat, correction, verdict, 3D touch), Review (samples, queue), Labels,
Adapt, Data. Every handler is a plain function of component values and the request; errors
the operator can fix are shown as one-line messages (``gr.Warning``) and change nothing.
The named API endpoint ``/inspect`` lets a robot cell call the station without a browser
(gradio_client).

:mod:`.page` composes the page; each tab is built in its own module against the station
(:mod:`.inspect_tab`, :mod:`.review_tab`, :mod:`.labels_tab`, :mod:`.adapt_tab`, :mod:`.data_tab`,
the robot cell's endpoints in :mod:`.robot_api`), with what they share in :mod:`.common`.
"""

from app.ui.adapt_tab import _worse_note
from app.ui.common import _checked_upload, _save_view, _verdict_html, _views_dir
from app.ui.page import build, launch

__all__ = ["_checked_upload", "_save_view", "_verdict_html", "_views_dir", "_worse_note", "build", "launch"]
