"""The station's services: what the UI handlers and the robot API call.

One :class:`Station` per process holds the store, the inference engine (with the store's active
adapter on it) and the access rules. Handlers in :mod:`app.ui` are thin: they turn components'
values into these calls and the results back into components. Roles are checked here, on the
server, for every action, whatever the page shows.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import logging
import math
import re
import shutil
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.security import HOLD, MAX_UPLOAD_BYTES, Access, AccessDenied, User
from finetune import jobs
from storage.errors import NotFound, StorageError
from storage.repository import SampleFilter, Store
from vitatouch.checkpoint import default_checkpoint
from vitatouch.errors import VitaTouchError, one_line
from vitatouch.imageio import load_rgb
from vitatouch.inference import SCORED_AS, Answer, Engine, PairContext
from vitatouch.prompts import TASKS
from vitatouch.tactile.clip import Clip, read_for_store

QUICK_QUESTIONS = {
    "hardness": "Is this object hard or soft?",
    "roughness": "Is the surface smooth, textured or rough?",
    "material": "Describe the material and surface properties of this object in five words.",
    "defect": SCORED_AS["defect"],  # the question the engine scores every defect question on
}
NORMAL_WORDS = ("normal", "ok", "good", "pass")
MATERIAL_LABEL_SET = "material_name"  # where a material answer's correction to a name goes
#: Within this of 50% defect probability the part is held for a person to look at.
VERDICT_MARGIN = 0.15
#: The held-out accuracy a defect adapter must have measured for the sorter to act on its
#: verdict; below it (or unmeasured) the verdict is shown but every part is held for a person.
#: A model right on 57% of its held-out pairs would reject good parts and pass bad ones. The
#: measurement is a sample: the sorter goes by its Wilson 95% lower bound, so 20 of 21 held-out
#: pairs (95%, bound 77%) is not yet enough, 49 of 50 (bound 89%) is.
MIN_SORT_ACCURACY = 0.8
ROLL_BACK = "roll back"
#: Stored samples whose encoded pair the robot API keeps, most recent first.
ROBOT_PAIRS = 32
#: Without a client key, the same images of the same part sent to ``/inspect`` again within this
#: many seconds are taken for a retry: answered with the first reply, not stored again.
ROBOT_REPEAT_S = 120.0
#: Under this much free space in the data dir the station takes no new work (uploads are refused
#: before Gradio writes them): an upload at the limit is written twice (Gradio's copy, then the
#: blob), and the database's journal needs room to commit.
MIN_FREE_BYTES = 64 * 1024 * 1024


def read_clip_for_store(path):
    """``vitatouch.tactile.clip.for_store`` as the store's importers call a clip reader: a clip
    it refuses (corrupt, empty, too long, frames of different sizes) is a ``StorageError``, so
    that it is its row's one-line error and the other rows still import."""
    from vitatouch.tactile.clip import for_store

    try:
        return for_store(path)
    except VitaTouchError as exc:
        raise StorageError(one_line(exc)) from None


def _size_words(n: int) -> str:
    return f"{n / 2**20:.0f} MB" if n >= 2**20 else f"{n / 1024:.0f} KB"


def free_space_problem(path: str | Path, min_free_bytes: int) -> str | None:
    """Why the disk under ``path`` cannot take new work (free space under ``min_free_bytes``),
    in one line, or None when it can."""
    try:
        free = shutil.disk_usage(path).free
    except OSError as exc:
        return f"the station cannot tell its free disk space ({exc.strerror or exc})"
    if free >= min_free_bytes:
        return None
    return (
        f"the station's disk is nearly full ({_size_words(free)} free, under its "
        f"{_size_words(min_free_bytes)} floor): it takes no new work until space is freed"
    )


def sweep_upload_cache(cache: Path, *, min_age_s: float = 60.0) -> int:
    """Remove what uploads of an earlier run left in Gradio's cache (``data/cache``): the empty
    ``tmp*`` file Gradio's form parser leaves per upload, files a full disk left part-written,
    and every other upload copy (each is stored as a blob when used; a restarted station's pages
    upload again). Only files older than ``min_age_s``, so a live station's are kept. Returns
    how many files went."""
    if not cache.is_dir():
        return 0
    now = time.time()
    removed = 0
    for path in sorted(cache.rglob("*"), reverse=True):  # files before their folders
        try:
            if path.is_symlink() or path.is_file():
                if now - path.lstat().st_mtime >= min_age_s:
                    path.unlink()
                    removed += 1
            elif path.is_dir() and not any(path.iterdir()):
                path.rmdir()
        except OSError:  # gone meanwhile, or not ours to remove: the next start tries again
            continue
    return removed


#: What a robot request's content is compared by (with its part id) when its key comes again.
_CONTENT = ("RGB image", "tactile image", "tactile background", "press clip")


def _and(words: list[str]) -> str:
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} and {words[-1]}"


def adapter_no_gain(store, adapter) -> dict | None:
    """What the adapter's own run said of it where it changes nothing (``no_gain``), or None."""
    if adapter.run_id is None:
        return None
    try:
        after = store.get_run(adapter.run_id).metrics_after or {}
    except StorageError:
        return None
    found = after.get("no_gain")
    return found if isinstance(found, dict) else None


def _plain(value):
    """``json.dumps``' fallback for numpy scalars and arrays in a reply."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


def _fraction(x) -> float | None:
    """A stored accuracy if it is one (a finite number in [0, 1]), else None."""
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or not 0 <= x <= 1:
        return None
    return float(x)


def defect_probability(scores: dict[str, float]) -> float | None:
    """P(any defect) of a defect answer's class probabilities: one minus the normal classes'
    (None without a normal class). Three defect classes at 0.22 each are a likely defect."""
    normal = [c for c in scores if c.split(",")[0].strip().lower() in NORMAL_WORDS]
    if not scores or not normal:
        return None
    return 1.0 - sum(scores[c] for c in normal)


def wilson_lower(accuracy: float, n: int, z: float = 1.96) -> float:
    """The Wilson score interval's lower bound of a proportion measured on ``n`` trials (95%
    by default): what an accuracy of 0.95 on 21 pairs can be trusted to be at least."""
    if n <= 0:
        return 0.0
    centre = accuracy + z * z / (2 * n)
    spread = z * math.sqrt(accuracy * (1 - accuracy) / n + z * z / (4 * n * n))
    return max(0.0, (centre - spread) / (1 + z * z / n))


def measured_words(measured: dict) -> str:
    """What an adapter measured, in words: "right on 57.1% of 21 validation pairs"."""
    n = f" of {measured['n']}" if measured.get("n") else ""
    pairs = f"{measured['held_out']} pairs" if measured.get("held_out") else "held-out pairs"
    same = measured.get("same_parts")
    also = f" ({', '.join(same)}: on parts training had)" if same else ""
    return f"right on {100 * measured['accuracy']:.1f}%{n} {pairs}{also}"


def sort_words(v: dict) -> str:
    """The sorter's decision on a verdict (:meth:`Station.verdict`), in a sentence."""
    sort = str(v.get("sort") or HOLD)
    if v.get("why") or sort == HOLD:
        why = v.get("why") or "the model is unsure whether the part has a defect"
        return f"{sort[0].upper()}{sort[1:]}: {why}."
    p = v.get("p_defect")
    odds = f" (any defect {100 * p:.0f}%)" if isinstance(p, int | float) else ""
    what = str(v.get("verdict"))
    if what == "defect" and v.get("label"):
        what = f"most likely {v['label']}"
    return f"{sort[0].upper()}{sort[1:]}: {what}{odds}."


def check_min_sort_accuracy(value: float) -> None:
    """Refuse a minimum sorting accuracy that is not a fraction between 0 and 1."""
    if not 0.0 <= value <= 1.0:  # also NaN
        hint = f" (a fraction: {value / 100:g} for {value:g}%)" if 1 < value <= 100 else ""
        raise VitaTouchError(f"the minimum sorting accuracy must be between 0 and 1, not {value:g}{hint}")


#: The addresses a station without an auth file may listen on.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def check_host(host: str, *, open_access: bool) -> None:
    """Refuse to serve beyond this machine without an auth file (``vitatouch serve`` checks it
    before anything is opened or created)."""
    if open_access and host not in LOOPBACK_HOSTS:
        raise VitaTouchError(f"--host {host}: without --auth-file the station listens on 127.0.0.1 only")


#: A question about the last answer's certainty, not about the part.
HOW_SURE = re.compile(
    r"\b(how (sure|certain|confident) (are you|is (it|that|this))|are you (sure|certain|confident)"
    r"|how much (do|can|should) (you|i) trust)\b",
    re.IGNORECASE,
)


@dataclass
class Inspection:
    """One browser session's current pair and conversation."""

    sample_id: int | None = None
    conversation_id: int | None = None
    ctx: PairContext | None = None
    rgb: np.ndarray | None = None
    tactile: np.ndarray | None = None
    background: np.ndarray | None = None
    clip: Clip | None = None  # the press clip the touch came with (its contact frame: tactile)
    clip_info: dict | None = None  # as stored: frames, fps, format, width, height
    history: list[tuple[str, str]] = field(default_factory=list)
    turns: list[dict] = field(default_factory=list)  # {id, task, label, classes}
    turn_at: dict[int, int] = field(default_factory=dict)  # chat message index -> index in turns
    session_key: str = ""
    operator: str = ""  # who started it: only they may go on with it
    part: str | None = None  # the part it was stored as
    # The page's files it was made from (their upload paths: RGB, touch, background, clip), so a
    # change event for those same files, landing after Inspect, does not retire it.
    sources: tuple = ()
    # What the operator should check about the images themselves (a background that is not
    # this sensor's frame at rest): said with the verdict, to the page and the robot.
    warnings: list[str] = field(default_factory=list)


def background_warning(tactile: np.ndarray | None, background: np.ndarray | None) -> str | None:
    """Why a touch's background looks like another sensor's or set-up's frame at rest (a
    background slot kept from an earlier part: issue 54, 8), or None."""
    from vitatouch.tactile.difference import REST_MISMATCH, rest_mismatch

    if tactile is None or background is None:
        return None
    off = rest_mismatch(tactile, background)
    if off <= REST_MISMATCH:
        return None
    return (
        f"the tactile background differs from the touch by {off:.0f} grey levels over the whole gel "
        "(this sensor's frame at rest differs by a few): it looks like another sensor's or an "
        "earlier set-up's; capture the background again, or clear it"
    )


def _upload_bytes(path: str | Path | None, what: str) -> bytes | None:
    """An uploaded file's bytes (None when nothing was uploaded), refused in one line when it is
    gone or over the upload limit."""
    if path is None or path == "":
        return None
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError:
        raise VitaTouchError(f"the {what} upload is gone; upload it again") from None
    if size > MAX_UPLOAD_BYTES:
        raise VitaTouchError(
            f"the {what} is {size / 2**20:.0f} MB; the limit is {MAX_UPLOAD_BYTES // 2**20} MB"
        )
    return p.read_bytes()


def read_upload(path: str | Path | None, what: str) -> tuple[bytes, np.ndarray] | None:
    """An uploaded image's bytes and its decoded RGB array, or None when nothing was uploaded;
    anything else (empty, huge, not an image, truncated) is a one-line :class:`ImageError`."""
    data = _upload_bytes(path, what)
    return None if data is None else (data, load_rgb(data, what=what))


@dataclass
class ClipUpload:
    """An uploaded press clip, read and checked whole: what the store keeps of it (its contact
    frame as PNG, its bytes, its info) and the clip itself, for the engine and the views."""

    contact_png: bytes
    data: bytes
    info: dict
    clip: Clip


def read_clip_upload(path: str | Path | None, what: str = "tactile clip") -> ClipUpload | None:
    """An uploaded press clip (a video, mp4/mov/avi/mkv, or the station's .zip of frames), or
    None when nothing was uploaded. The bytes decide what it is, not the name; anything else
    (empty, not a clip, corrupt, more frames than a press has, frames of different sizes) is a
    one-line :class:`ImageError`, before anything is stored."""
    data = _upload_bytes(path, what)
    return None if data is None else ClipUpload(*read_for_store(data, what=what))


def clip_words(info: dict | None) -> str:
    """A stored clip's info in words: "press clip, 12 frames at 25 fps" ("" without a clip)."""
    if not info:
        return ""
    fps = info.get("fps")
    rate = f" at {fps:g} fps" if isinstance(fps, int | float) and fps > 0 else ""
    n = info.get("frames")
    return f"press clip, {n} frame{'' if n == 1 else 's'}{rate}"


class Station:
    """The station's state: store, engine, access."""

    def __init__(
        self,
        data_dir: str | Path = "data",
        db_url: str | None = None,
        *,
        checkpoint: str | Path | None = None,
        auth_file: str | Path | None = None,
        engine: Engine | None = None,
        spawn_workers: bool = True,
        worker_idle_exit_s: float = 600,
        orphan_grace_s: float = 60.0,
        min_sort_accuracy: float = MIN_SORT_ACCURACY,
        min_free_bytes: int = MIN_FREE_BYTES,
    ) -> None:
        check_min_sort_accuracy(min_sort_accuracy)
        self.min_free_bytes = min_free_bytes
        self.min_sort_accuracy = min_sort_accuracy
        self.data_dir = Path(data_dir)
        self.db_url = db_url
        self.store = Store(self.data_dir, db_url)
        self.access = Access(auth_file)
        self.checkpoint = checkpoint
        self.engine = engine or Engine.load(checkpoint, default_adapter=False)
        self.base_model = str(self.engine.meta.get("id"))
        self.spawn_workers = spawn_workers
        self.worker_idle_exit_s = worker_idle_exit_s
        self._worker = None  # the worker process this station started last
        self._lock = threading.RLock()
        self._robot: OrderedDict[int, Inspection] = OrderedDict()  # the robot API's pairs
        # Recovery and the starter's install under the worker lock when no worker holds it: a
        # worker starting meanwhile would otherwise take the starter's folder, not yet
        # registered, for one a crash left.
        with jobs.worker_lock(self.data_dir) as got:
            self.recovered = jobs.recover(self.store) if got else None
            # Files a crash left without a row (older than the grace, so no live writer's).
            self.swept = self.store.sweep(min_age_s=orphan_grace_s)
            self.swept["upload_files"] = sweep_upload_cache(self.data_dir / "cache", min_age_s=orphan_grace_s)
            self._install_shipped_adapter()
        self.adapter_problem: str | None = None
        self._synced_at = 0.0
        self._follow_store(force=True)
        self.station = jobs.station_of(self.data_dir)
        # Runs queued before a crash or a restart are not left waiting for the next click.
        self._serve_waiting_runs()

    def close(self) -> None:
        self.store.close()

    def _recover(self) -> dict | None:
        """After a crash (the app's or its worker's): fail the runs left running and remove
        half-written adapter folders, unless a live worker holds the data dir (then it is
        the worker's to do, and its runs are not interrupted)."""
        with jobs.worker_lock(self.data_dir) as got:
            return jobs.recover(self.store) if got else None

    def _adapter_path(self, a) -> Path:
        """An adapter's folder, which must lie in the data dir's adapters folder: a row that
        names anything else (edited, or from another station) is refused, not loaded."""
        root = jobs.adapters_dir(self.data_dir).resolve()
        path = (self.data_dir / a.path).resolve()
        if not path.is_relative_to(root) or path == root:
            raise VitaTouchError(f"adapter {a.name}: {a.path} is not in this station's adapters folder")
        return path

    # -- adapters -----------------------------------------------------------------------------

    def _install_shipped_adapter(self) -> None:
        """First start on a store: register the checkpoint's starter adapter and activate it
        (once; after that activations are the operators' own)."""
        info = self.engine.meta.get("default_adapter")
        if not info or self.store.activation_history(self.base_model):
            return
        from vitatouch.checkpoint import folder_sha256, install_folder

        src = Path(self.checkpoint or default_checkpoint()) / info["path"]
        if not src.is_dir():
            return
        name = str(info.get("id") or src.name)
        dest = jobs.adapters_dir(self.data_dir) / name
        sha = folder_sha256(dest) if dest.exists() else None
        if sha is None or sha != info.get("sha256"):
            sha = install_folder(
                src, dest, expect_sha256=info.get("sha256"),
                mismatch=f"the shipped adapter {src} does not match its recorded hash",
            )  # fmt: skip
        existing = {a.name: a for a in self.store.adapters(self.base_model)}
        adapter_id = (
            existing[name].id
            if name in existing
            else self.store.register_adapter(
                name=name,
                base_model=self.base_model,
                path=f"{jobs.ADAPTERS}/{name}",
                sha256=sha,
                metrics=info.get("metrics"),
            )
        )
        self.store.activate_adapter(self.base_model, adapter_id, reason="shipped starter adapter")

    def sync_adapter(self) -> None:
        """Put the store's active adapter on the engine (hash-checked), or none. The store is read
        under the lock, so an activation cannot be undone by a look that began before it."""
        with self._lock:
            active = self.store.active_adapter(self.base_model)
            if active is None:
                self.engine.set_adapter(None)
            elif self.engine.adapter_id != active.name:
                self.engine.set_adapter(
                    self._adapter_path(active), adapter_id=active.name, sha256=active.sha256
                )

    def _follow_store(self, force: bool = False) -> None:
        """Answer with the adapter the store says is active, also when another process changed
        it (``vitatouch adapt --activate``, another station on the same database): looked up at
        most once a second, before a question. A tampered or misplaced adapter is not loaded;
        the station serves without it and says why (``adapter_problem``)."""
        now = time.monotonic()
        if not force and now - self._synced_at < 1.0:
            return
        self._synced_at = now
        self._follow_onboarding()
        try:
            self.sync_adapter()
            self.adapter_problem = None
        except VitaTouchError as exc:
            self.adapter_problem = one_line(exc)
            with self._lock:
                self.engine.set_adapter(None)

    def _follow_onboarding(self) -> None:
        """Use the sensor onboarding ``vitatouch onboard`` wrote for this base model (re-read
        when the file changes; a damaged one is not used, and said like a bad adapter)."""
        from vitatouch.onboarding import Onboarding, onboarding_path

        path = onboarding_path(self.data_dir, self.base_model)
        try:
            stamp = path.stat().st_mtime_ns
        except OSError:
            stamp = None
        if stamp == getattr(self, "_onboarding_stamp", None):
            return
        self._onboarding_stamp = stamp
        try:
            found = Onboarding.load(path) if stamp is not None else None
        except VitaTouchError as exc:
            logging.getLogger("vitatouch.app").warning("sensor onboarding not used: %s", one_line(exc))
            found = None
        if found is not None and found.checkpoint != self.engine.revision:
            logging.getLogger("vitatouch.app").warning(
                "sensor onboarding not used: it was fitted on %s, this station runs %s "
                "(run `vitatouch onboard` again)",
                found.checkpoint,
                self.engine.revision,
            )
            found = None
        with self._lock:
            self.engine.onboarding = found

    def activate(
        self,
        username: str | None,
        adapter_id: int | None,
        reason: str | None = None,
        *,
        override: bool = False,
    ) -> str:
        """Make an adapter (or none) the active one: the engine loads it first (hash-checked), and
        only then is the activation recorded, so the store never names an adapter that failed.
        An adapter whose run found it changes nothing (:func:`finetune.evaluation.no_gain`) is
        refused, saying why and what would help, unless ``override``."""
        user = self.access.require(username, "activate")
        with self._lock:
            if adapter_id is None:
                self.engine.set_adapter(None)
            else:
                a = self.store.get_adapter(adapter_id)
                if a.base_model != self.base_model:
                    raise VitaTouchError(
                        f"adapter {a.name} was trained on {a.base_model}, not {self.base_model}"
                    )
                if (nothing := adapter_no_gain(self.store, a)) is not None and not override:
                    raise VitaTouchError(
                        f"adapter {a.name} changes nothing: {nothing['why']}; what would help: "
                        f"{'; '.join(nothing['advice'])}. Activate it anyway only with the override"
                    )
                if nothing is not None and reason != ROLL_BACK:
                    reason = f"{reason or 'activated'} (override: its run found it changes nothing)"
                self.engine.set_adapter(self._adapter_path(a), adapter_id=a.name, sha256=a.sha256)
            try:
                self.store.activate_adapter(self.base_model, adapter_id, operator=user.name, reason=reason)
            except StorageError:
                self.sync_adapter()  # back to what the store says
                raise
        return self.engine.adapter_id or "none"

    def roll_back(self, username: str | None) -> str:
        """Go back to the adapter (or none) that was active before the current one; pressing it
        again goes further back, never to and fro (each roll back undoes one activation)."""
        stack: list[int | None] = []
        for adapter_id, reason in self.store.activations(self.base_model):
            if reason == ROLL_BACK and len(stack) > 1:
                stack.pop()
            else:
                stack.append(adapter_id)
        if len(stack) < 2:
            raise VitaTouchError("nothing to roll back to: no earlier activation")
        # Back to what was active: an adapter activated once with the override is taken back
        # without asking again.
        return self.activate(username, stack[-2], reason=ROLL_BACK, override=True)

    # -- inspection ----------------------------------------------------------------------------

    def start(
        self,
        username: str | None,
        rgb_path: str | None,
        tactile_path: str | None,
        *,
        part: str | None = None,
        background_path: str | None = None,
        session_key: str = "",
        clip_path: str | None = None,
    ) -> Inspection:
        """Store the pair as a sample and encode it: the start of an inspection. ``clip_path``:
        the press as a clip (a video or the station's .zip), beside the tactile image or instead
        of it (then its deepest frame is the tactile image)."""
        user = self.access.require(username, "inspect")
        self.check_disk()
        return self._store_pair(
            user,
            *self._read_pair(rgb_path, tactile_path, background_path, clip_path),
            part=part,
            session_key=session_key,
        )

    def disk_problem(self, need_bytes: int = 0) -> str | None:
        """Why the station takes no new work now (its disk nearly full, or under its floor once
        ``need_bytes`` more are written: the uploads in flight), or None."""
        return free_space_problem(self.data_dir, self.min_free_bytes + max(0, need_bytes))

    def check_disk(self) -> None:
        """Refuse new work, in one line, while the data dir's disk is under its floor."""
        if (problem := self.disk_problem()) is not None:
            raise VitaTouchError(problem)

    @staticmethod
    def _read_pair(rgb_path, tactile_path, background_path, clip_path=None) -> tuple:
        rgb = read_upload(rgb_path, "RGB image")
        tac = read_upload(tactile_path, "tactile image")
        bg = read_upload(background_path, "tactile background")
        clip = read_clip_upload(clip_path)
        if rgb is None and tac is None and clip is None:
            raise VitaTouchError("upload an RGB image, a tactile image (or a press clip), or both")
        if bg is not None and tac is None and clip is None:
            raise VitaTouchError("a tactile background needs its tactile image")
        return rgb, tac, bg, clip

    def _store_pair(
        self,
        user: User,
        rgb,
        tac,
        bg,
        clip: ClipUpload | None = None,
        *,
        part: str | None,
        session_key: str = "",
        **robot,
    ) -> Inspection:
        # A clip is stored beside its tactile image: the one given, else its contact frame.
        with_clip = {} if clip is None else {"tactile_clip": clip.data, "clip_info": clip.info}
        tactile = tac[0] if tac else clip.contact_png if clip else None
        sid, _, _ = self.store.add_labelled_sample(
            rgb=rgb[0] if rgb else None,
            tactile=tactile,
            background=bg[0] if bg else None,
            part=(part or "").strip() or None,
            operator=user.name,
            source="upload",
            **with_clip,
            **robot,
        )
        ctx = self.engine.encode(
            rgb[1] if rgb else None,
            tac[1] if tac else None,
            background=bg[1] if bg else None,
            **({} if clip is None else {"clip": clip.clip}),
        )
        conv = self.store.start_conversation(sid, user.name)
        warning = background_warning(
            tac[1] if tac else clip.clip.contact if clip else None, bg[1] if bg else None
        )
        return Inspection(
            sid,
            conv,
            ctx,
            rgb[1] if rgb else None,
            tac[1] if tac else clip.clip.contact if clip else None,  # the depth view's frame
            bg[1] if bg else None,
            clip=clip.clip if clip else None,
            clip_info=clip.info if clip else None,
            session_key=session_key,
            operator=user.name,
            part=(part or "").strip() or None,
            warnings=[warning] if warning else [],
        )

    def robot_inspect(
        self,
        username: str | None,
        rgb_path: str | None,
        tactile_path: str | None,
        *,
        part: str | None = None,
        background_path: str | None = None,
        client_key: str | None = None,
        clip_path: str | None = None,
    ) -> dict:
        """A robot cell's ``/inspect``: store the pair, answer the closed-set questions, return
        the verdict. One part, one sample: under a ``client_key`` (the robot's part and attempt
        id) a repeat of the same images and part gets the first reply and stores nothing, also
        after the station died between the sample and the reply (the reply is then made from the
        stored sample); other content under a used key is a conflict (:meth:`_keyed_repeat`,
        the part held, nothing stored); without one,
        the same images of the same part within :data:`ROBOT_REPEAT_S` are a repeat too.
        ``clip_path``: the press as a clip, beside the tactile image or instead of it."""
        user = self.access.require(username, "inspect")
        key = (client_key or "").strip() or None
        found = None
        if key is not None:
            if len(key) > 200 or "\n" in key:
                raise VitaTouchError("the client key must be one line of at most 200 characters")
            found = self.store.robot_request(user.name, key)
        if found is None:  # a repeat stores nothing, so a full disk does not refuse it
            self.check_disk()
        rgb, tac, bg, clip = self._read_pair(rgb_path, tactile_path, background_path, clip_path)
        part = (part or "").strip() or None
        # What the sample would store, by sha256: a clip alone is stored with its contact frame
        # as the tactile image, a frame folder as the container of its files.
        touch = tac[0] if tac else clip.contact_png if clip else None
        files = (rgb[0] if rgb else None, touch, bg[0] if bg else None, clip.data if clip else None)
        sha = dict(zip(_CONTENT, (hashlib.sha256(x).hexdigest() if x else None for x in files), strict=True))
        if found is not None:
            return self._keyed_repeat(user, key, found, sha, part)
        if key is None:
            since = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=ROBOT_REPEAT_S)
            found = self.store.recent_robot_request(
                user.name,
                rgb=sha["RGB image"],
                tactile=sha["tactile image"],
                background=sha["tactile background"],
                part=part,
                since=since,
            )
            if found is not None:
                why = f"the same images of {f'part {part}' if part else 'the same part'} were inspected"
                return self._repeat(user, *found, f"{why} {ROBOT_REPEAT_S:.0f} s ago or less")
        try:
            ins = self._store_pair(user, rgb, tac, bg, clip, part=part, robot_request=True, client_key=key)
        except StorageError:
            if key is None or (found := self.store.robot_request(user.name, key)) is None:
                raise
            return self._keyed_repeat(user, key, found, sha, part)
        return self._robot_reply(user, ins)

    def _keyed_repeat(
        self, user: User, key: str, found: tuple[int, dict | None], sha: dict, part: str | None
    ) -> dict:
        """The answer to a request under a client key that was inspected already: the first
        reply where this request is the same part's same images (a retry), else a conflict.

        A key is the robot's word that this is the same attempt; the content decides. A robot
        whose attempt counter reset after a power cycle sends a new part under an old key: given
        the first part's reply, a defect would pass on a normal part's verdict. A conflict is not
        inspected or stored, and the part is held, with what differs, so the robot (or whoever
        reads its log) sends it again under a new key."""
        sample_id = found[0]
        first = self.store.get_sample(sample_id)
        stored = {
            "RGB image": first.rgb_sha,
            "tactile image": first.tactile_sha,
            "tactile background": first.background_sha,
            "press clip": (first.clip or {}).get("sha256"),
        }
        differs = [what for what in _CONTENT if stored[what] != sha[what]]
        if (first.part or None) != part:
            differs.append("part id")
        if not differs:
            return self._repeat(user, *found, f"client key {key!r} was inspected already")
        logging.getLogger("vitatouch.app").warning(
            "robot key conflict: %s sent key %r (sample %d) with another %s; held, not stored",
            user.name,
            key,
            sample_id,
            ", ".join(differs),
        )
        return {
            "verdict": None,
            "sort": HOLD,
            "adapter_measured": None,
            "sample_id": None,
            "conflict": {"client_key": key, "sample_id": sample_id, "differs": differs},
            "error": (
                f"client key {key!r} was used for sample {sample_id} with another "
                f"{_and(differs)}: this request was not inspected or stored; hold the part and "
                "send it under a new key"
            ),
        }

    def _repeat(self, user: User, sample_id: int, reply: dict | None, why: str) -> dict:
        """The first reply to a repeated request (made from its sample if the station died
        before it replied), saying it is a repeat."""
        if reply is None:
            with self._lock:
                ins = self._robot.get(sample_id)
            reply = self._robot_reply(user, ins or self._inspection_of(user.name, sample_id))
        return {**reply, "repeat": f"{why}: sample {sample_id}, not stored again"}

    def _robot_reply(self, user: User, ins: Inspection) -> dict:
        answers = {}
        for task in ("hardness", "roughness"):
            if task in self.engine.tasks:
                ans, turn = self.ask(user.name, ins, QUICK_QUESTIONS[task], task)
                answers[task] = {
                    "label": ans.label,
                    "confidence": ans.confidence,
                    "familiar": ans.familiar,
                    "turn": turn,
                }
        v = self.verdict(user.name, ins)
        reply = json.loads(json.dumps({"sample_id": ins.sample_id, "answers": answers, **v}, default=_plain))
        self.store.save_robot_reply(ins.sample_id, reply)
        self._keep_for_robot(ins)
        return reply

    def _keep_for_robot(self, ins: Inspection) -> Inspection:
        """Keep a stored sample's encoded pair for the robot's ``/ask`` (the most recent
        :data:`ROBOT_PAIRS`). What is kept is what a question reads, the encoded pair: not the
        decoded images or the press's frames, which only a page shows (a clip at its budget
        is 300 MB decoded; 32 of them would be gigabytes held for nothing)."""
        slim = dataclasses.replace(ins, rgb=None, tactile=None, background=None, clip=None)
        with self._lock:
            self._robot[ins.sample_id] = slim
            self._robot.move_to_end(ins.sample_id)
            while len(self._robot) > ROBOT_PAIRS:
                self._robot.popitem(last=False)
        return slim

    def check_owner(self, username: str | None, ins: Inspection) -> User:
        """The user, if the inspection is theirs. A page's state is kept by its session hash; a
        second user sending the first one's hash must not reach their pair, chat or turns."""
        user = self.access.user(username)
        if ins.operator and ins.operator != user.name:
            raise AccessDenied(f"{user.name}: this inspection is another user's; press Inspect for your own")
        return user

    def may_open_sensor(self, username: str | None, source: str) -> None:
        """Refuse a sensor source the user may not open: devices are every operator's, but a
        recording is a file on the station, so playing one is an engineer's import (else any
        operator could page through the station's disk). The role is checked on what the source
        names, before the path is looked at: an operator's refusal must not tell which files
        exist."""
        self.access.require(username, "inspect")
        text = (source or "").strip()
        device = text.startswith("/dev/") or (text.isascii() and text.isdigit())
        if text and not device:
            self.access.require(username, "import")

    def new_conversation(self, username: str | None, ins: Inspection) -> None:
        """A cleared chat: the same pair, a new conversation with no history."""
        user = self.access.require(username, "inspect")
        self.check_owner(username, ins)
        ins.conversation_id = self.store.start_conversation(ins.sample_id, user.name)
        ins.history.clear()
        ins.turns.clear()
        ins.turn_at.clear()

    def _classes(self, task: str) -> list[str] | None:
        """The classes a correction of a ``task`` answer may name (None: not a closed-set task):
        the model's, then every other class of the store's label set the correction goes to,
        so a class the operator created ("Crack, edge") or one the adapter was not trained on
        can be the right answer."""
        model = self.engine.classes_of(task)  # for "material", the names of the materials it knows
        if model is None:
            return None
        try:
            stored = self.store.label_set(self._label_set_of(task, create=False)).classes
        except StorageError:  # not created yet: the model's classes are all there is
            stored = ()
        return [*model, *(c for c in stored if c not in model)]

    def ask(
        self, username: str | None, ins: Inspection, question: str, task: str | None = None
    ) -> tuple[Answer, int]:
        """Answer a question about the session's pair and record the turn."""
        self.access.require(username, "inspect")
        self.check_owner(username, ins)
        if ins.ctx is None:
            raise VitaTouchError("start an inspection first: upload a pair")
        self._follow_store()
        ans = None if task else self._how_sure(ins, question)
        if ans is None:
            ans = self._sorted(username, ins, self.engine.ask(ins.ctx, question, ins.history, task=task))
        return ans, self._record(ins, question, ans)

    def _sorted(self, username: str | None, ins: Inspection, ans: Answer) -> Answer:
        """A sorting question ("pass or fail?") is answered with the sorter's decision, the
        verdict box's, in words; any other answer as it is."""
        if (ans.routing or {}).get("intent") != "sort" or ans.task != "defect":
            return ans
        return dataclasses.replace(ans, answer=sort_words(self.verdict(username, ins)))

    def ask_sample(self, username: str | None, sample_id: int, question: str) -> tuple[Answer, int]:
        """A robot cell's question about a stored sample, without a browser session: the pair
        is encoded once and kept (the most recent :data:`ROBOT_PAIRS` samples); each question
        is answered on its own (no history) and recorded as a turn."""
        user = self.access.require(username, "inspect")
        key = int(sample_id)
        with self._lock:
            ins = self._robot.get(key)
            if ins is not None:
                self._robot.move_to_end(key)
        if ins is None:
            ins = self._keep_for_robot(self._inspection_of(user.name, key))
        self._follow_store()
        ans = self._sorted(username, ins, self.engine.ask(ins.ctx, question, (), task=None))
        turn = self._record(ins, question, ans)
        ins.history.clear()  # single questions: nothing carries over to the next one
        ins.turns.clear()
        return ans, turn

    def _inspection_of(self, operator: str, sample_id: int) -> Inspection:
        rgb, tac, bg = jobs.sample_images(self.store, sample_id)
        clip, info = jobs.sample_clip(self.store, sample_id)
        ctx = self.engine.encode(rgb, tac, background=bg, **({} if clip is None else {"clip": clip}))
        conv = self.store.start_conversation(sample_id, operator)
        return Inspection(sample_id, conv, ctx, rgb, tac, bg, clip=clip, clip_info=info)

    def _record(self, ins: Inspection, question: str, ans: Answer) -> int:
        turn = self.store.record_turn(
            ins.conversation_id,
            question=question[:2000],
            answer=ans.answer,
            task=ans.task if ans.task in ("hardness", "roughness", "material", "defect") else "other",
            label=ans.label,
            confidence=ans.confidence,
            latency_ms=ans.latency_ms,
            model_id=ans.model.get("checkpoint"),
            adapter_id=ans.model.get("adapter"),
            familiar=ans.familiar,
        )
        ins.history.append((question, ans.answer))
        ins.turns.append(
            {
                "id": turn,
                "task": ans.task,
                "label": ans.label,
                "classes": self._classes(ans.task),
                "confidence": ans.confidence,
                "scores": dict(ans.scores),
                "familiar": ans.familiar,
                "model": dict(ans.model),
            }
        )
        return turn

    def _how_sure(self, ins: Inspection, question: str) -> Answer | None:
        """A question about the last answer's certainty ("how sure are you?", issue 54, 5):
        answered with that answer's confidence and what it rests on, not read as a new question
        about the part (it was answered as free text). None for any other question."""
        if not HOW_SURE.search(question):
            return None
        last = next(
            (
                t
                for t in reversed(ins.turns)
                if t.get("label") is not None and t.get("confidence") is not None
            ),
            None,
        )
        if last is None:
            words = "There is no answer with a confidence yet: ask about the part first."
        else:
            others = sorted(
                ((c, p) for c, p in (last.get("scores") or {}).items() if c != last["label"]),
                key=lambda cp: -cp[1],
            )[:3]
            rest = ", ".join(f"{c} {100 * p:.0f}%" for c, p in others)
            have = " and ".join(
                {"vision": "the RGB image", "tactile": "the touch"}.get(m, m) for m in ins.ctx.modalities
            )
            words = (
                f"{last['label']} ({last['task']}), at {100 * last['confidence']:.0f}% confidence"
                + (f"; next {rest}" if rest else "")
                + f". Read from {have or 'no image'}"
                + (
                    "; the pair is unlike anything the model learnt, so take it as a guess"
                    if last.get("familiar") is False
                    else ""
                )
                + "."
            )
        return Answer(
            words,
            "other",
            None,
            None,
            0.0,
            dict((last or {}).get("model") or self.engine.version_for("other")),
        )

    def stream(self, username: str | None, ins: Inspection, question: str):
        """Yield the growing answer text; the last item is the finished (Answer, turn id)."""
        self.access.require(username, "inspect")
        self.check_owner(username, ins)
        if ins.ctx is None:
            raise VitaTouchError("start an inspection first: upload a pair")
        self._follow_store()
        sure = self._how_sure(ins, question)
        if sure is not None:
            yield sure, self._record(ins, question, sure)
            return
        routing = self.engine.routing(question)
        task = routing.task
        if self.engine.describes(task):  # a scored answer (a label, a description): nothing to stream
            # The one path the robot API takes too (issue 54, 1): the engine reads the question
            # itself (cached), so the answer carries its routing: a sorting question gets the
            # sorter's decision, an unsure reading is said.
            yield self.ask(username, ins, question)
            return
        t0 = time.perf_counter()
        text = ""
        for piece in self.engine.stream(ins.ctx, question, ins.history, task=task):
            text += piece
            yield text
        ans = Answer(
            text.strip(),
            task,
            None,
            None,
            (time.perf_counter() - t0) * 1000,
            self.engine.version_for(task),
            familiarity=self.engine.familiarity(ins.ctx, task),
            routing=routing.to_dict(),
        )
        yield ans, self._record(ins, question, ans)

    def verdict(self, username: str | None, ins: Inspection) -> dict:
        """The line's decision: defect or normal, with confidence, and what the sorter does, and
        ``warnings``: what to check about the images themselves."""
        return {**self._verdict(username, ins), "warnings": list(ins.warnings)}

    def _verdict(self, username: str | None, ins: Inspection) -> dict:
        self.access.require(username, "inspect")
        self.check_owner(username, ins)
        if ins.ctx is None:
            raise VitaTouchError("start an inspection first: upload a pair")
        self._follow_store()
        if "defect" not in self.engine.tasks:
            known = self.engine.familiarity(ins.ctx)
            return {
                "verdict": None,
                "sort": HOLD,
                "adapter_measured": None,
                "why": "no defect adapter is active; adapt one or activate the starter",
                "familiar": None if known is None else known["familiar"],
                "familiarity": known,
            }
        ans = self.engine.ask(ins.ctx, QUICK_QUESTIONS["defect"], (), task="defect")
        p_defect = defect_probability(ans.scores)
        if p_defect is None:
            return {
                "verdict": None,
                "label": ans.label,
                "confidence": None,
                "sort": HOLD,
                "model": ans.model,
                "adapter_measured": self.adapter_measured(ans.model.get("adapter")),
                "why": "the defect adapter has no Normal class",
            }
        # Decide on the probability of any defect (all non-normal classes together), not on the
        # top class: three defect classes at 0.22 each are a likely defect, not a normal part.
        if abs(p_defect - 0.5) < VERDICT_MARGIN:
            verdict, sort, conf = "uncertain", HOLD, max(p_defect, 1 - p_defect)
        elif p_defect > 0.5:
            verdict, sort, conf = "defect", "reject bin", p_defect
        else:
            verdict, sort, conf = "normal", "pass to the next station", 1 - p_defect
        out = {
            "verdict": verdict,
            "label": ans.label,
            # Unrounded: the page rounds once, as the chat does (issue 54, 8: 82% in the verdict
            # beside 81% in the chat, rounded twice).
            "confidence": float(conf),
            "p_defect": float(p_defect),
            "scores": {c: float(p) for c, p in ans.scores.items()},
            "sort": sort,
            "model": ans.model,
            "adapter_measured": self.adapter_measured(ans.model.get("adapter")),
            "familiar": ans.familiar,
            "familiarity": ans.familiarity,
        }
        if ans.familiar is False:
            # Nothing the model or the adapter learnt is like this pair: its verdict is a guess,
            # and the sorter holds it whatever the verdict (an uncertain one too), saying why.
            odd = [m for m, v in ans.familiarity["images"].items() if not v["familiar"]]
            names = " and ".join({"vision": "RGB", "tactile": "touch"}.get(m, m) for m in odd)
            out["sort"] = HOLD
            out["why"] = (
                f"the {names} image{'s are' if len(odd) > 1 else ' is'} unlike anything the model or "
                "the adapter learnt; label a few examples of this sensor or product and adapt"
            )
            return out
        why = self.hold_reason(out["adapter_measured"], ans.model.get("adapter"))
        if why is None and not self.engine.fusion_covers(ins.ctx):
            # The adapter was measured on pairs with both images through its heads; this pair's
            # answer came from what is left, which nothing measured.
            have = " and ".join(ins.ctx.modalities) or "no image"
            why = (
                f"the defect adapter {ans.model.get('adapter')} was measured on pairs like those it "
                f"was adapted on; this pair has {have} only, so its verdict was not measured"
            )
        if why and sort != HOLD:
            out["sort"], out["why"] = HOLD, why
        return out

    def adapter_measured(self, name: str | None) -> dict | None:
        """What the adapter ``name`` (of this base model) measured on its held-out pairs:
        ``accuracy``, ``n``, ``accuracy_before`` (the model without it) and ``held_out`` (which
        pairs: "test", "validation" or None), or None when it has no usable measurement."""
        if name is None:
            return None
        found = [a for a in self.store.adapters(self.base_model) if a.name == name]
        if not found:
            return None
        a = found[0]
        m = a.metrics if isinstance(a.metrics, dict) else {}
        accuracy = _fraction(m.get("accuracy"))
        if accuracy is None:
            return None
        before = _fraction(m.get("accuracy_before"))  # the shipped starter records it beside its own
        if before is None and a.run_id is not None:
            run_before = self.store.get_run(a.run_id).metrics_before
            before = _fraction(run_before.get("accuracy")) if isinstance(run_before, dict) else None
        n = m.get("n") if isinstance(m.get("n"), int) and not isinstance(m.get("n"), bool) else None
        held_out = (
            m.get("held_out") if m.get("held_out") in ("cross-validated", "test", "validation") else None
        )
        product = m.get("product") if isinstance(m.get("product"), str) and m.get("product") else None
        same = m.get("same_parts") if isinstance(m.get("same_parts"), list) else []
        return {
            "accuracy": accuracy,
            "n": n,
            "accuracy_before": before,
            "held_out": held_out,
            "product": product,
            "same_parts": [str(c) for c in same],
        }

    def hold_reason(self, measured: dict | None, name: str | None) -> str | None:
        """Why the sorter holds a part whatever the verdict (None: it may act on the verdict)."""
        need = self.min_sort_accuracy
        if need <= 0:
            return None
        if measured is None:
            return (
                f"the defect adapter {name} has no held-out measurement; this station sorts on its "
                f"own only with one measured at {100 * need:g}% or better"
            )
        if measured.get("same_parts"):
            classes = ", ".join(measured["same_parts"])
            return (
                f"the defect adapter {name} was measured on the parts it was trained on for {classes} "
                "(on too few parts to hold one out); label them on more parts and adapt again to "
                "let the station sort on its own"
            )
        if measured["accuracy"] < need:
            return (
                f"the defect adapter {name} was {measured_words(measured)}, under the {100 * need:g}% "
                "this station needs to sort on its own"
            )
        # A sample's accuracy: its lower bound must clear the bar (unknown n: no bound at all).
        bound = wilson_lower(measured["accuracy"], measured["n"] or 0)
        if bound < need:
            return (
                f"the defect adapter {name} was {measured_words(measured)}: on so few pairs that is "
                f"at least {100 * bound:.0f}% (95% confidence), under the {100 * need:g}% this station "
                "needs to sort on its own; measure it on more held-out pairs"
            )
        return None

    def correct(
        self,
        username: str | None,
        turn_id: int,
        new_answer: str,
        *,
        new_label: str | None = None,
        reason: str | None = None,
        meant_task: str | None = None,
    ) -> int:
        """Correct a turn's answer (and with ``new_label`` the sample's label). ``meant_task``:
        the question asked about another task than the one it was read as (a wrong reading is
        a correction too, said in the correction's reason and so in the audit)."""
        user = self.access.require(username, "correct")
        turn = self.store.get_turn(turn_id)
        if meant_task and meant_task != turn.task:
            if meant_task not in (*TASKS, "other"):
                known = ", ".join((*TASKS, "other"))
                raise VitaTouchError(f"{meant_task!r} is not a task (known: {known})")
            misread = f"read as a {turn.task} question; it asked about {meant_task}"
            reason = f"{misread}; {reason}" if reason else misread
        self._check_answer_task(turn.task, new_answer, meant_task)
        label_set = None
        if new_label is not None:
            classes = self._classes(turn.task)
            if classes is None or new_label not in classes:
                raise VitaTouchError(f"{new_label!r} is not a class of {turn.task}")
            label_set = self._label_set_of(turn.task)
        return self.store.correct_turn(
            turn_id, new_answer, operator=user.name, reason=reason, new_label=new_label, label_set=label_set
        )

    def _check_answer_task(self, task: str, answer: str, meant_task: str | None) -> None:
        """Refuse a corrected answer that names a class of another task's label set and none of
        this one's ("Dent, edge" typed on a roughness answer, issue 54, 2): it would be stored
        as the roughness the part has. A question marked as meant for that task may name it."""
        classes = self._classes(task)
        text = (answer or "").strip().casefold()
        if classes is None or not text or text in {c.casefold() for c in classes}:
            return
        for other in self.engine.tasks:
            if other in (task, meant_task):
                continue
            theirs = self._classes(other) or []
            named = next((c for c in theirs if c.casefold() == text), None)
            if named is not None:
                raise VitaTouchError(
                    f"{named!r} is a {other} class and this answer is about {task}: pick one of "
                    f"{', '.join(classes)}, say in words what is wrong, or mark the question as "
                    f"one about {other}"
                )

    def _label_set_of(self, task: str, *, create: bool = True) -> str:
        """The store's label set a task's corrections go to: the active adapter's for its task,
        else the task's own name (created with the model's classes on first use, unless
        ``create`` is False)."""
        if task == self.engine.adapter_task:
            active = self.store.active_adapter(self.base_model)
            if active is not None and active.run_id is not None:
                return self.store.get_run(active.run_id).label_set
            info_file = self.data_dir / (active.path if active else "") / "vitatouch_task.json"
            if active is not None and info_file.is_file():
                name = json.loads(info_file.read_text()).get("label_set")
                if name:
                    if create:
                        self.store.create_label_set(name, self.engine.tasks[task], exist_ok=True)
                    return name
        # A material answer names one of the materials the model knows: the store's
        # "material_name" set (VitaSim's manifests fill it; "material" holds the descriptors).
        name = MATERIAL_LABEL_SET if task == "material" else task
        if create:
            self.store.create_label_set(name, self.engine.classes_of(task) or (), exist_ok=True)
        return name

    def feedback(self, username: str | None, turn_id: int, liked: bool | None) -> None:
        self.access.require(username, "review")
        self.store.set_feedback(turn_id, liked)

    # -- labels ----------------------------------------------------------------------------------

    def set_label(
        self,
        username: str | None,
        sample_id: int,
        label_set: str,
        value: str | None,
        reason: str | None = None,
    ) -> None:
        user = self.access.require(username, "label")
        self.store.set_label(sample_id, label_set, value, operator=user.name, reason=reason)

    def add_class(
        self,
        username: str | None,
        label_set: str,
        name: str,
        description: str | None = None,
        *,
        new_set: bool = False,
    ) -> None:
        """Add a class to a label set; a set that does not exist is created only with
        ``new_set`` or where it is a task's own (``defect``, ``hardness``...; issue 54, 8:
        "defects" typed for "defect" made a new set silently), and never beside one of the same
        name in other letters."""
        user = self.access.require(username, "label")
        try:
            self.store.label_set(label_set)
        except NotFound:
            names = [ls.name for ls in self.store.label_sets()]
            alike = next((n for n in names if n.casefold() == label_set.strip().casefold()), None)
            if alike is not None:
                raise VitaTouchError(
                    f"there is no label set {label_set!r}; did you mean {alike!r}?"
                ) from None
            if not new_set and label_set not in TASKS:  # a task's own set is no typo
                raise VitaTouchError(
                    f"there is no label set {label_set!r} (there are: {', '.join(names) or 'none'}); "
                    "tick *New label set* to create it"
                ) from None
            self.store.create_label_set(label_set, [], operator=user.name)
        self.store.add_class(label_set, name, description=description, operator=user.name)

    # -- adaptation ------------------------------------------------------------------------------

    def adapt(self, username: str | None, label_set: str, k: int, classes: list[str] | None = None) -> int:
        """Queue a run (on the label set's classes, or the ``classes`` chosen) and make sure a
        worker process takes it."""
        user = self.access.require(username, "adapt")
        self.check_disk()  # a run writes an adapter: not onto a disk under its floor
        run_id = jobs.submit(
            self.store,
            label_set,
            int(k),
            base_model=self.base_model,
            operator=user.name,
            classes=classes,
            checkpoint=self.checkpoint or default_checkpoint(),
        )
        self._ensure_worker()
        return run_id

    def _serve_waiting_runs(self) -> None:
        """Make sure a worker runs when this station has queued runs."""
        if self.store.next_queued_run(station=self.station) is not None:
            self._ensure_worker()

    def _ensure_worker(self) -> None:
        """Start a worker unless one runs, or the one started last is still starting (it takes
        the lock only after its imports, seconds later: the progress poll must not start a
        worker a second meanwhile)."""
        if not self.spawn_workers:
            return
        with self._lock:
            if self._worker is not None and self._worker.poll() is None:
                return
            self._worker = jobs.spawn_worker(
                self.data_dir,
                db_url=self.db_url,
                checkpoint=self.checkpoint,
                idle_exit_s=self.worker_idle_exit_s,
            )

    def cancel(self, username: str | None, run_id: int | None = None) -> int:
        """Cancel a run; without an id (a page reloaded since the run was queued), this
        station's running run, else its newest queued one. Returns the run cancelled."""
        self.access.require(username, "adapt")
        if run_id is None:
            runs = self.store.open_runs(self.base_model, station=self.station)
            if not runs:
                raise VitaTouchError("no queued or running run to cancel")
            running = [r for r in runs if r.status == "running"]
            run_id = (running or runs)[-1].id
        jobs.cancel(self.store, run_id)
        return run_id

    # -- browsing --------------------------------------------------------------------------------

    def samples(self, username: str | None, f: SampleFilter, page: int = 1, per_page: int = 24):
        self.access.require(username, "review")
        return self.store.page_samples(f, page=page, per_page=per_page)

    def label_sets(self, username: str | None) -> list[str]:
        self.access.require(username, "review")
        return [ls.name for ls in self.store.label_sets()]

    def classes(self, username: str | None, label_set: str) -> list[str]:
        self.access.require(username, "review")
        return list(self.store.label_set(label_set).classes)

    def class_counts(self, username: str | None, label_set: str) -> dict[str, int]:
        self.access.require(username, "review")
        return self.store.class_counts(label_set)

    def class_parts(self, username: str | None, label_set: str) -> dict[str, tuple[int, int]]:
        """Each labelled class: (examples, parts), what adaptation splits by."""
        self.access.require(username, "review")
        return jobs.class_parts(self.store, label_set)

    def plan_words(
        self, username: str | None, label_set: str, k: int, classes: list[str] | None = None
    ) -> str:
        """What adapting at K would train and measure, or what to label first, in a sentence."""
        self.access.require(username, "review")
        return jobs.plan_words(self.store, label_set, int(k), classes=classes)

    def label_history(self, username: str | None, sample_id: int, label_set: str):
        self.access.require(username, "review")
        return self.store.label_history(sample_id, label_set)

    def audit(
        self, username: str | None, *, operator: str | None = None, since=None, actions=None, limit: int = 200
    ):
        """The newest changes first: labels, corrections, classes, runs, activations (``actions``:
        only these kinds)."""
        self.access.require(username, "review")
        return self.store.audit(limit=limit, operator=operator or None, since=since, actions=actions or None)

    def review_queue(self, username: str | None, limit: int = 50):
        self.access.require(username, "review")
        return self.store.review_queue(limit=limit)

    def runs(self, username: str | None, limit: int = 20):
        """(runs, adapters of this base model, the active adapter) for the runs table."""
        self.access.require(username, "review")
        return (
            self.store.runs(limit),
            self.store.adapters(self.base_model),
            self.store.active_adapter(self.base_model),
        )

    def run(self, username: str | None, run_id: int):
        """A run as it stands. One shown running with no worker alive for the data dir (killed,
        or the machine restarted) is marked failed here, not left running for ever; one still
        queued with no worker gets a worker."""
        self.access.require(username, "review")
        r = self.store.get_run(run_id)
        if r.status in ("running", "queued") and not jobs.worker_running(self.data_dir):
            if r.status == "running":
                self._recover()
                r = self.store.get_run(run_id)
            else:
                self._serve_waiting_runs()
        return r

    def confusion_image(self, username: str | None, adapter_id: int) -> np.ndarray | None:
        self.access.require(username, "review")
        path = self.data_dir / self.store.get_adapter(adapter_id).path / "confusion.png"
        return load_rgb(path) if path.is_file() else None

    def thumbnail(self, sha: str | None, size: int = 96) -> np.ndarray | None:
        if not sha:
            return None
        import cv2

        try:
            img = load_rgb(self.store.image(sha))
        except (VitaTouchError, StorageError):
            return None
        h, w = img.shape[:2]
        s = size / max(h, w)
        return cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)
