"""What the app tests share: images to upload, an auth file, a free port."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
from PIL import Image

from app.services import hash_password

USERS = {"ana": ("operator", "op-pass"), "eve": ("engineer", "eng-pass")}


def png(path: Path, seed: int, size: tuple[int, int] = (48, 40)) -> str:
    """A random RGB PNG of (width, height), written to ``path``; returns the path as a string."""
    a = np.random.default_rng(seed).integers(0, 255, (size[1], size[0], 3)).astype(np.uint8)
    Image.fromarray(a).save(path)
    return str(path)


def write_users(path: Path) -> Path:
    """An auth file with an operator (ana) and an engineer (eve); passwords in :data:`USERS`."""
    users = [
        {"name": name, "role": role, "password_hash": hash_password(pw, iterations=1000)}
        for name, (role, pw) in USERS.items()
    ]
    path.write_text(json.dumps({"users": users}))
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def handler(demo, name: str):
    """The app's handler function called ``name``, to call as the page would (a plain function)."""
    fns = [f.fn for f in demo.fns.values() if getattr(f.fn, "__name__", "") == name]
    assert fns, f"no handler {name}"
    return fns[0]
