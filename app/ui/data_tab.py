"""The Data tab: import a dataset from the station's disk, export the store, back it up."""

from __future__ import annotations

import json

import gradio as gr

from app.security import EXPORT_ARCHIVE
from app.services import Station
from app.ui.common import USER_ERRORS, _fail, _user, md_text
from vitatouch.errors import VitaTouchError


def build_data_tab(station: Station) -> gr.Tab:
    """The Data tab and its events; returns the tab (the page shows it to engineers only)."""
    with gr.Tab("Data") as tab:
        with gr.Row():
            d_fmt = gr.Dropdown(
                ["folder", "vitaset", "tvl"], value="vitaset", label="Import format", elem_id="import-format"
            )
            d_src = gr.Textbox(
                label="Path on the station (manifest.csv or dataset folder)", elem_id="import-path"
            )
            d_add = gr.Checkbox(
                label="Add new classes (label values the store does not know; off: such a row is refused)",
                elem_id="import-add-classes",
            )
            d_btn = gr.Button("Import", elem_id="import-btn")
        d_status = gr.Markdown(elem_id="import-status")
        with gr.Row():
            e_fmt = gr.Dropdown(
                ["jsonl", "parquet"], value="jsonl", label="Export format", elem_id="export-format"
            )
            e_btn = gr.Button("Export", elem_id="export-btn")
            b_btn = gr.Button("Backup", elem_id="backup-btn")
        e_file = gr.File(label="Export", interactive=False, elem_id="export-file")

    def on_import(fmt, src, add_classes, request: gr.Request, progress=gr.Progress()):  # noqa: B008 (gradio's way)
        from app.services import read_clip_for_store
        from storage.importers import import_dataset

        try:
            user = station.access.require(_user(request), "import")
            station.check_disk()  # an import writes blobs: not onto a disk under its floor
            report = import_dataset(
                station.store,
                fmt,
                (src or "").strip(),
                operator=user.name,
                add_classes=bool(add_classes),
                clip_reader=read_clip_for_store,
                progress=lambda r: progress(
                    (r.rows, r.total), desc=f"{r.rows} of {r.total} rows", unit="rows"
                ),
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
            # Parquet writes samples.parquet and its companion tables beside it: the browser gets
            # one zip of every file the export wrote, in either format.
            target = out / "export"
            if fmt == "parquet":
                target.mkdir()
                target = target / "samples.parquet"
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
        import shutil

        # Served to engineers only, by this name (app.security.ENGINEER_FILES): its format and
        # time in it, so two exports are told apart where the browser saves them.
        name = f"{EXPORT_ARCHIVE}-{fmt}-{out.name[:15]}"
        return shutil.make_archive(str(out / name), "zip", out / "export")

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
    return tab


#: The command line's advice in an import error, and the page's words for it.
_ADD_CLI, _ADD_PAGE = "import with --add-classes", "tick *Add new classes*"


def _import_summary(d: dict, shown: int = 8) -> str:
    """An import's counts in words and, when rows failed, why (the first few, in the page's
    words). It was raw JSON (issue 54, 8)."""
    text = (
        f"Imported {d['rows']} row{'' if d['rows'] == 1 else 's'}: {d['added']} new "
        f"sample{'' if d['added'] == 1 else 's'}, {d['existing']} already in the store, "
        f"{d['failed']} not imported."
    )
    errors = d.get("errors") or []
    if errors:
        lines = ["- " + md_text(e.replace(_ADD_CLI, "\0")).replace("\0", _ADD_PAGE) for e in errors[:shown]]
        more = d["failed"] - len(lines)
        if more > 0:
            lines.append(f"- ... and {more} more")
        text += "\n\nRows not imported:\n" + "\n".join(lines)
    return text
