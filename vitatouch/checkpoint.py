"""Checkpoints: a folder that describes itself.

``config.json`` (the model config), ``model.safetensors`` (only the weights that are not frozen
package weights), ``meta.json`` (the closed-set tasks and their classes, the descriptor
vocabulary, the confidence temperatures, how it was trained). Nothing here is a pickle.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

from vitatouch.config import VitaTouchConfig
from vitatouch.errors import VitaTouchError, one_line
from vitatouch.files import atomic_write

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
META = "meta.json"


def default_checkpoint() -> Path:
    """The shipped default: ``checkpoints/default`` in the repository."""
    return Path(__file__).resolve().parents[1] / "checkpoints" / "default"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def folder_sha256(path: Path) -> str:
    """One hash of a folder's files (relative names and contents, sorted): an adapter's identity,
    covering its weights, its PEFT config and its task file alike."""
    path = Path(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = f.relative_to(path).as_posix()
        h.update(f"{rel}\0{file_sha256(f)}\n".encode())
    return h.hexdigest()


PARTIAL_PREFIX = ".partial-"  # a folder being copied in; removed, never read, if it is left over


def install_folder(src: Path, dest: Path, *, expect_sha256: str | None, mismatch: str) -> str:
    """Copy the folder ``src`` to ``dest``: aside under a hidden ``.partial-`` name, hashed, then
    moved in over what was there, so a crash mid-copy leaves only the hidden folder. Where the
    copy's hash is not ``expect_sha256`` nothing is installed and ``mismatch`` is raised. Returns
    the installed folder's hash."""
    import shutil

    tmp = dest.with_name(f"{PARTIAL_PREFIX}{dest.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    sha = folder_sha256(tmp)
    if expect_sha256 and sha != expect_sha256:
        shutil.rmtree(tmp, ignore_errors=True)
        raise VitaTouchError(mismatch)
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp, dest)
    return sha


def save_checkpoint(model, out: str | Path, meta: dict, *, half: bool = False) -> str:
    """Write config, weights and meta into ``out``; returns the checkpoint id.

    Args:
        half: store float weights as float16 (the shipped default, to keep the repository small).
    """
    from safetensors.torch import save

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        state = {
            k: (v.half() if half and v.is_floating_point() else v).contiguous().clone()
            for k, v in model.saved_state().items()
        }
        blob = save(state)
        atomic_write(out / WEIGHTS, blob, durable=True)
        ckpt_id = f"vitatouch-{model.cfg.preset}-{hashlib.sha256(blob).hexdigest()[:12]}"
        meta = {**meta, "id": ckpt_id, "weights_sha256": hashlib.sha256(blob).hexdigest()}
        atomic_write(out / CONFIG, (json.dumps(model.cfg.to_dict(), indent=2) + "\n").encode(), durable=True)
        atomic_write(out / META, (json.dumps(meta, indent=2) + "\n").encode(), durable=True)
    except OSError as exc:
        raise VitaTouchError(f"cannot write checkpoint {out}: {exc.strerror or exc}") from None
    return ckpt_id


@torch.no_grad()
def round_to_half(model) -> None:
    """Round the weights a half-precision checkpoint stores (:func:`save_checkpoint` with
    ``half``) to float16 in place: the model then computes what a load of that checkpoint
    computes, so what pretrain fits on it before saving (the fusion, the temperatures, the
    familiarity references) holds for the weights that ship."""
    for value in model.saved_state().values():
        if value.is_floating_point():
            value.copy_(value.half().to(value.dtype))


def checkpoint_revision(meta: dict, folder: str | Path | None = None) -> str:
    """The checkpoint's full revision: its id (the preset and the weights' hash) and a hash of
    everything else that decides its answers (``meta.json`` as read, and the familiarity
    references file it names, where ``folder`` is given).

    ``meta["id"]`` names the weights alone, and stays when ``update_meta`` refits the fusion,
    the calibration or the press reader (what adapters are trained on and keyed by); the
    revision changes with each such refit, so a stored answer, a benchmark's JSON and the
    screenshots name the model that behaved as they show (issue 50).
    """
    body = {k: v for k, v in meta.items() if k != "id"}
    digest = hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())
    name = (meta.get("familiarity") or {}).get("file") if isinstance(meta.get("familiarity"), dict) else None
    if folder is not None and name and (Path(folder) / name).is_file():
        digest.update(file_sha256(Path(folder) / name).encode())
    return f"{meta.get('id')}.m{digest.hexdigest()[:8]}"


def read_revision(path: str | Path) -> str:
    """:func:`checkpoint_revision` of the checkpoint folder ``path``."""
    return checkpoint_revision(read_meta(path), path)


def read_meta(path: str | Path) -> dict:
    path = Path(path)
    try:
        meta = json.loads((path / META).read_text())
    except FileNotFoundError:
        raise VitaTouchError(f"{path} is not a checkpoint folder (no {META})") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise VitaTouchError(f"cannot read {path / META}: {exc}") from None
    if not isinstance(meta, dict):
        raise VitaTouchError(f"{path / META} is not a JSON object")
    for key, kind in (
        ("tasks", dict),
        ("temperatures", dict),
        ("fusion", dict),
        ("descriptions", list),
        ("familiarity", dict),
        ("calibration", dict),
    ):
        if key in meta and not isinstance(meta[key], kind):
            raise VitaTouchError(f"{path / META}: {key!r} must be a JSON {kind.__name__}")
    return meta


def load_checkpoint(path: str | Path, *, tokenizer=None, llm=None):
    """Build the model a checkpoint describes and load its weights. Returns ``(model, meta)``."""
    from safetensors.torch import load_file

    from vitatouch.model import VitaTouch

    path = Path(path)
    if not path.is_dir():
        raise VitaTouchError(f"checkpoint {path} does not exist")
    for name in (CONFIG, WEIGHTS, META):
        if not (path / name).is_file():
            raise VitaTouchError(f"checkpoint {path} is incomplete: {name} is missing")
    try:
        cfg = VitaTouchConfig.load(path / CONFIG)
    except (ValueError, TypeError, AttributeError, KeyError) as exc:  # a hand-edited config.json
        raise VitaTouchError(f"checkpoint {path}: {CONFIG} is not a valid config ({exc})") from None
    meta = read_meta(path)
    expected = meta.get("weights_sha256")
    if expected and file_sha256(path / WEIGHTS) != expected:
        raise VitaTouchError(
            f"checkpoint {path}: {WEIGHTS} does not match the hash in {META} "
            "(corrupt or tampered); refusing to load it"
        )
    try:
        model = VitaTouch(cfg, tokenizer=tokenizer, llm=llm)
    except VitaTouchError:
        raise
    except (ValueError, TypeError, RuntimeError) as exc:  # sizes no model can have
        raise VitaTouchError(
            f"checkpoint {path}: cannot build the model {CONFIG} describes ({one_line(exc)})"
        ) from None
    try:
        state = load_file(path / WEIGHTS)
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise VitaTouchError(f"checkpoint {path}: cannot read {WEIGHTS} ({exc})") from None
    own = model.state_dict()
    unknown = sorted(set(state) - set(own))
    missing = sorted(k for k in own if k.startswith(model.saved_prefixes()) and k not in state)
    if unknown or missing:
        raise VitaTouchError(
            f"checkpoint {path} does not fit its config: "
            f"{len(missing)} missing and {len(unknown)} unexpected weights"
        )
    wrong = [k for k, v in state.items() if tuple(v.shape) != tuple(own[k].shape)]
    if wrong:
        raise VitaTouchError(
            f"checkpoint {path} does not fit its config: {len(wrong)} weights have other shapes "
            f"(first: {wrong[0]} {tuple(state[wrong[0]].shape)}, the config gives "
            f"{tuple(own[wrong[0]].shape)})"
        )
    with torch.no_grad():
        for k, v in state.items():
            own[k].copy_(v.to(own[k].dtype))
    model.eval()
    return model, meta


def update_meta(path: str | Path, **fields) -> dict:
    """Replace top-level fields of a checkpoint's ``meta.json`` (weights untouched)."""
    path = Path(path)
    meta = {**read_meta(path), **fields}
    atomic_write(path / META, (json.dumps(meta, indent=2) + "\n").encode(), durable=True)
    return meta
