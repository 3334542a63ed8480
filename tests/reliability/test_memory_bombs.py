"""Press clips that are memory bombs (issue 49, items 1, 2 and 5): a few megabytes that claim one
frame or a small first frame and decode to gigabytes. Each is read in a fresh process whose peak
resident memory is measured: refused in one line, within a bound far under what decoding the
whole clip costs.

The bombs are made here from OpenCV's and zipfile's own writers, then forged as the attacker
did (a patched AVI header; a container whose first frame is small)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from vitatouch.tactile import clip as C

#: Megabytes over the reader's baseline (its imports) that a refused bomb may cost. A clip at the
#: budget (100 M pixels) is 300 MB decoded; every bomb here decodes to more than twice that.
BOUND_MB = 450

_CHILD = textwrap.dedent(
    """
    import json, resource, sys
    from vitatouch.errors import ImageError
    from vitatouch.tactile.clip import read_clip
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    source = sys.argv[1]
    try:
        clip = read_clip(open(source, "rb").read() if sys.argv[2] == "bytes" else source)
        error = None
    except ImageError as exc:
        error = str(exc)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"error": error, "grew_mb": (peak - base) / 1024}))
    """
)


def _read_in_child(path: Path, how: str = "path") -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path), how],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _forged_avi(path: Path, frames: int, size=(1920, 1080)) -> Path:
    """An MJPG AVI of ``frames`` full-HD frames whose headers say it holds one frame."""
    w, h = size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (w, h))
    frame = np.zeros((h, w, 3), np.uint8)
    for i in range(frames):
        frame[:, :] = (i % 251, 80, 160)
        out.write(frame)
    out.release()
    data = bytearray(path.read_bytes())
    main = data.find(b"avih")  # dwTotalFrames: the sixth field of the main header
    struct.pack_into("<I", data, main + 8 + 16, 1)
    stream = data.find(b"strh")  # dwLength: the tenth field of the stream header
    struct.pack_into("<I", data, stream + 8 + 32, 1)
    path.write_bytes(bytes(data))
    return path


def _png(w: int, h: int, value: int = 0) -> bytes:
    return cv2.imencode(".png", np.full((h, w, 3), value, np.uint8))[1].tobytes()


@pytest.mark.slow
def test_a_forged_frame_count_is_refused_within_the_pixel_budget(tmp_path):
    bomb = _forged_avi(tmp_path / "press.avi", frames=150)  # 311 M pixels, 0.9 GB decoded
    cap = cv2.VideoCapture(str(bomb))
    claimed = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    cap.release()
    assert claimed == 1  # the forgery works: the header's count is not the file's
    assert bomb.stat().st_size < 5 * 2**20
    for how in ("path", "bytes"):  # a path on the station, and an upload's bytes
        got = _read_in_child(bomb, how)
        assert got["error"] and "too large to read as one press" in got["error"], got
        assert "\n" not in got["error"]
        assert got["grew_mb"] < BOUND_MB, got


def test_a_small_first_frame_does_not_set_the_budget_for_large_ones(tmp_path):
    small, large = _png(64, 64), _png(1920, 1080)
    names = ["000.png", *(f"{i:03d}.png" for i in range(1, 300))]
    container = tmp_path / "press.zip"
    with zipfile.ZipFile(container, "w") as z:  # stored, as the station writes its own
        for i, n in enumerate(names):
            z.writestr(n, small if i == 0 else large)
        z.writestr(C.INDEX_NAME, json.dumps({"names": names}))
    assert container.stat().st_size < 5 * 2**20  # 299 full-HD frames: 1.9 GB decoded
    folder = tmp_path / "press"
    folder.mkdir()
    for i, n in enumerate(names):
        (folder / n).write_bytes(small if i == 0 else large)
    for source, how in ((container, "path"), (container, "bytes"), (folder, "path")):
        got = _read_in_child(source, how)
        assert got["error"] and "frames of different sizes (64x64, 1920x1080)" in got["error"], got
        assert got["grew_mb"] < 100, got


def test_frames_of_one_size_past_the_budget_are_refused_before_they_are_decoded(tmp_path):
    names = [f"{i:03d}.png" for i in range(60)]  # 60 full-HD frames: 124 M pixels
    container = tmp_path / "press.zip"
    with zipfile.ZipFile(container, "w") as z:
        for n in names:
            z.writestr(n, _png(1920, 1080))
        z.writestr(C.INDEX_NAME, json.dumps({"names": names}))
    got = _read_in_child(container)
    assert "60 frames of 1920x1080" in got["error"], got
    assert got["grew_mb"] < 100, got  # from the headers: not one frame decoded


def test_a_member_the_index_does_not_name_is_refused_and_never_exported(tmp_path):
    frame = _png(64, 48, 90)
    hidden = tmp_path / "hidden.zip"
    with zipfile.ZipFile(hidden, "w") as z:
        z.writestr("000.png", frame)
        z.writestr(C.INDEX_NAME, json.dumps({"names": ["000.png"]}))
        z.writestr("payload.bin", bytes(2**20), compress_type=zipfile.ZIP_DEFLATED)
    with pytest.raises(C.ImageError, match=r"'payload\.bin', which is not one of its frames"):
        C.read_clip(hidden)
    deflated = tmp_path / "deflated.zip"
    with zipfile.ZipFile(deflated, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("000.png", frame)
        z.writestr(C.INDEX_NAME, json.dumps({"names": ["000.png"]}))
    with pytest.raises(C.ImageError, match="compressed members"):
        C.read_clip(deflated)
    # The store refuses such a container too, whoever hands it over (an import, an older client).
    from storage.errors import StorageError
    from storage.repository import Store

    with Store(tmp_path / "data") as store:
        with pytest.raises(StorageError, match="does not name"):
            store.add_labelled_sample(
                tactile=frame,
                tactile_clip=hidden.read_bytes(),
                clip_info={"frames": 1, "fps": None, "width": 64, "height": 48},
            )
        assert store.page_samples().total == 0


def test_a_link_planted_in_a_frame_folder_is_refused_not_followed(tmp_path):
    folder = tmp_path / "press"
    folder.mkdir()
    for i in range(3):
        (folder / f"{i}.png").write_bytes(_png(64, 48, 40 * i))
    secret = tmp_path / "secret.png"
    secret.write_bytes(_png(64, 48, 255))
    (folder / "1.png").unlink()
    (folder / "1.png").symlink_to(secret)  # as if planted after the folder was checked
    with pytest.raises(C.ImageError, match="is a link"):
        C.read_clip(folder)
    (folder / "1.png").unlink()
    (folder / "1.png").write_bytes(_png(64, 48, 40))
    _, data, info, clip = C.read_for_store(folder)
    assert info["frames"] == 3 and C.read_clip(data).frames.tobytes() == clip.frames.tobytes()
