"""Touch as a press: reading clips, picking their frames, and the model that reads several."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import zipfile

import cv2
import numpy as np
import pytest
import torch

from vitatouch.config import preset
from vitatouch.errors import ImageError
from vitatouch.model import VitaTouch
from vitatouch.tactile import clip as C
from vitatouch.tactile import contact, optics
from vitatouch.tactile.specs import get_sensor


def _press_frames(n_before: int = 3, n_growing: int = 6, seed: int = 0) -> np.ndarray:
    """Rendered GelSight frames: ``n_before`` of the flat gel (noise only), then a ball pressed
    deeper each frame."""
    spec = get_sensor("gelsight_mini")
    unit = optics.Optics()
    rng = np.random.default_rng(seed)
    frames = []
    zero = np.zeros(spec.shape, np.float32)
    for _ in range(n_before):
        frames.append(optics.render_tactile(zero, spec, unit, rng=rng))
    for k in range(1, n_growing + 1):
        dent = contact.ball_imprint(spec.shape, (160, 120), 3.0, 0.08 * k, spec.mm_per_px)
        frames.append(optics.render_tactile(dent, spec, unit, rng=rng))
    return np.stack(frames)


def test_frame_selection_picks_the_frames_of_growing_contact():
    frames = _press_frames()
    chosen, positions = C.select_frames(frames, 5)
    assert chosen[-1] == len(frames) - 1  # the deepest frame, always
    assert all(i >= 3 for i in chosen), chosen  # none of the flat-gel frames before contact
    assert chosen == sorted(chosen)
    assert positions == [len(frames) - 1 - i for i in chosen]
    one, pos = C.select_frames(frames[-1:], 5)
    assert (one, pos) == ([0], [0])
    assert C.select_frames(frames, 1) == ([len(frames) - 1], [0])


def _avi(path, frames, fps=25.0):
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def test_a_video_a_folder_and_the_container_read_as_the_same_press(tmp_path):
    frames = _press_frames(1, 4)
    _avi(tmp_path / "press.avi", frames)
    video = C.read_clip(tmp_path / "press.avi")
    assert len(video) == 5 and video.fps == 25.0
    assert np.abs(video.frames.astype(int) - frames).mean() < 4  # MJPG is lossy, a little
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    (folder / "clip.json").write_text('{"fps": 30, "forces": [0, 1, 2, 3, 4]}')
    clip = C.read_clip(folder)
    assert (clip.frames == frames).all() and clip.fps == 30.0 and clip.forces == [0, 1, 2, 3, 4]
    contact_png, data, info = C.for_store(folder)
    assert info == {"frames": 5, "fps": 30.0, "width": 320, "height": 240, "format": "frames"}
    back = C.read_clip(data)
    assert (back.frames == frames).all() and back.names == [f"f{i}.png" for i in range(5)]
    assert (C.read_clip(C.pack(clip)).frames == frames).all()
    out = tmp_path / "exported"
    C.unpack_to(data, out)
    for i in range(5):
        assert (out / f"f{i}.png").read_bytes() == (folder / f"f{i}.png").read_bytes()
    assert cv2.imdecode(np.frombuffer(contact_png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].tolist() == (
        frames[-1].tolist()
    )


def test_bad_clips_are_one_line_refusals(tmp_path, monkeypatch):
    def refused(source) -> str:
        with pytest.raises(ImageError) as exc:
            C.read_clip(source)
        assert "\n" not in str(exc.value)
        return str(exc.value)

    (tmp_path / "empty.mp4").write_bytes(b"")
    assert "empty" in refused(tmp_path / "empty.mp4")
    (tmp_path / "junk.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(5000))
    assert "read" in refused(tmp_path / "junk.mp4") or "corrupt" in refused(tmp_path / "junk.mp4")
    (tmp_path / "none").mkdir()
    assert "no image frames" in refused(tmp_path / "none")
    many = tmp_path / "many"
    many.mkdir()
    tiny = cv2.imencode(".png", np.zeros((40, 40, 3), np.uint8))[1].tobytes()
    for i in range(1000):
        (many / f"{i:04d}.png").write_bytes(tiny)
    assert "1000 frames" in refused(many)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "0.png"), np.zeros((40, 40, 3), np.uint8))
    cv2.imwrite(str(mixed / "1.png"), np.zeros((48, 40, 3), np.uint8))
    assert "different sizes" in refused(mixed)
    assert "damaged" in refused(b"PK\x03\x04 not really a zip")
    buf = tmp_path / "bad.zip"
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("clip.json", '{"names": ["missing.png"]}')
    assert "does not hold" in refused(buf)
    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("0.png", bytes(3 * 2**20))  # 3 MiB of zeros in a few kilobytes
    assert "compressed members" in refused(bomb)  # refused before anything is unpacked
    stored = tmp_path / "stored.zip"
    with zipfile.ZipFile(stored, "w") as z:
        z.writestr("0.png", bytes(3 * 2**20))
    monkeypatch.setattr(C, "MAX_FILE_BYTES", 2**20)
    assert "3 MiB" in refused(stored)
    (tmp_path / "photo.txt").write_text("hello")
    assert "not a clip" in refused(tmp_path / "photo.txt")


@pytest.fixture(scope="module")
def clip_model():
    cfg = preset("test")
    cfg = dataclasses.replace(cfg, tactile=dataclasses.replace(cfg.tactile, frames=3))
    torch.manual_seed(0)
    model = VitaTouch(cfg).eval()
    with torch.no_grad():  # a trained model's positions differ; zeros would hide a wrong index
        model.tactile_frame_embedding.normal_(0, 0.5)
    return model


def test_one_frame_of_a_clip_model_is_a_clip_of_one_frame(clip_model):
    from vitatouch.inference import Engine

    engine = Engine(clip_model, {"tasks": {"hardness": ["Hard", "Soft"]}})
    frames = _press_frames(1, 4)
    single = engine.encode(None, frames[-1])
    one = engine.encode(None, None, clip=C.Clip(frames[-1:]))
    press = engine.encode(None, None, clip=C.Clip(frames))
    assert torch.allclose(single.prefix, one.prefix, atol=1e-6)
    assert (single.prefix - press.prefix).abs().max() > 1e-4  # the press is read


def test_a_single_frame_model_reads_the_deepest_frame_of_a_clip(test_model):
    from vitatouch.inference import Engine

    engine = Engine(test_model, {"tasks": {"hardness": ["Hard", "Soft"]}})
    frames = _press_frames(1, 4)
    assert not hasattr(test_model, "tactile_frame_embedding")
    # The clip's first frame is the gel at rest: it is the press's background.
    a = engine.encode(None, frames[-1], background=frames[0])
    b = engine.encode(None, None, clip=C.Clip(frames))
    assert torch.equal(a.prefix, b.prefix)
    assert not torch.equal(engine.encode(None, frames[-1]).prefix, b.prefix)  # not an estimate


def test_padded_frames_are_masked_out_of_the_cross_attention(clip_model):
    torch.manual_seed(1)
    tokens = torch.randn(1, 2, 16, clip_model.tactile_encoder.out_dim)
    positions = torch.tensor([[2, 0]])
    short = clip_model.encode_tactile(tokens=tokens, positions=positions, frame_mask=torch.ones(1, 2))
    padded = torch.cat([torch.randn(1, 1, 16, tokens.shape[-1]) * 50, tokens], dim=1)
    long = clip_model.encode_tactile(
        tokens=padded, positions=torch.tensor([[0, 2, 0]]), frame_mask=torch.tensor([[0, 1, 1]])
    )
    assert torch.allclose(short, long, atol=1e-5)
    none = clip_model.encode_tactile(
        tokens=torch.zeros_like(padded),
        positions=torch.zeros(1, 3, dtype=torch.long),
        frame_mask=torch.zeros(1, 3),
    )
    assert torch.isfinite(none).all()  # a pair without touch in a batch: finite, masked by the caller
    moved = clip_model.encode_tactile(
        tokens=tokens, positions=torch.tensor([[5, 0]]), frame_mask=torch.ones(1, 2)
    )
    assert not torch.allclose(short, moved, atol=1e-4)  # a frame's place in the press matters


def test_a_clip_model_trains_saves_and_answers_from_a_clip(tiny_data, tmp_path):
    from vitatouch.checkpoint import load_checkpoint
    from vitatouch.data import load_pairs
    from vitatouch.inference import Engine
    from vitatouch.train import TrainConfig, TrainData, pretrain

    pairs = load_pairs(tiny_data)
    assert all(p.tactile_clip is not None and p.tactile_clip.is_dir() for p in pairs)
    out = tmp_path / "clipck"
    pretrain(
        tiny_data,
        out,
        preset_name="test",
        progress=False,
        tactile_frames=3,
        cfg=TrainConfig(stage1_steps=2, stage2_steps=2, stage1_batch=6, stage2_batch=2, stage2_align_batch=3),
    )
    model, meta = load_checkpoint(out)
    assert model.cfg.tactile.frames == 3
    data = TrainData(model, pairs[:4], pairs[4:6], progress=False)
    assert data.tactile_images.shape[:2] == (6, 3) and data.tactile_tokens.shape[:2] == (6, 3)
    assert data.tactile_positions[:, -1].eq(0).all() and data.tactile_frame_mask[:, -1].all()
    engine = Engine(model, meta)
    clip = C.read_clip(pairs[0].tactile_clip)
    a = engine.ask(engine.encode(None, None, clip=clip), "Is it hard or soft?")
    b = Engine(*load_checkpoint(out)).ask(
        Engine(*load_checkpoint(out)).encode(None, None, clip=clip), "Is it hard or soft?"
    )
    assert a.label == b.label and a.confidence == pytest.approx(b.confidence, abs=1e-5)


def test_a_one_frame_checkpoint_grows_into_a_clip_model_that_answers_one_frame_as_before(
    test_checkpoint, tiny_data, tmp_path
):
    """``pretrain --init ONE_FRAME --tactile-frames F``: the press is learnt on top of what one
    frame gives. Before any step the grown model answers a single frame exactly as the one-frame
    checkpoint does; after stage 2 it is saved as a clip model that reads a clip."""
    from vitatouch.checkpoint import load_checkpoint
    from vitatouch.data import load_pairs
    from vitatouch.imageio import load_rgb
    from vitatouch.inference import Engine
    from vitatouch.train import STAGE2, TrainConfig, pretrain, warm_start

    pair = load_pairs(tiny_data)[0]
    rgb, tac = load_rgb(pair.rgb), load_rgb(pair.tactile)
    one = Engine(*load_checkpoint(test_checkpoint))
    before = one.ask(one.encode(rgb, tac), "Is it hard or soft?")
    grown, meta = load_checkpoint(test_checkpoint)
    grown.read_clips(3)
    assert grown.cfg.tactile.frames == 3 and not grown.tactile_frame_embedding.any()
    engine = Engine(grown, meta)
    after = engine.ask(engine.encode(rgb, tac), "Is it hard or soft?")
    assert after.label == before.label and after.confidence == pytest.approx(before.confidence, abs=1e-5)
    with pytest.raises(ValueError, match="already reads 3"):
        grown.read_clips(5)
    unchanged, _ = load_checkpoint(test_checkpoint)
    for frames, words in ((1, "2 frames or more"), (17, "between 1 and 16")):
        with pytest.raises(ValueError, match=words):
            unchanged.read_clips(frames)
    assert unchanged.cfg.tactile.frames == 1 and not hasattr(unchanged, "tactile_frame_embedding")

    # Stage 2 of a grown model: the new frame positions at ten times the peak, the rest at it.
    groups = warm_start(STAGE2).param_groups(grown)
    for g in groups:
        has_positions = any(p is grown.tactile_frame_embedding for p in g["params"])
        assert g["lr_scale"] == (10.0 if has_positions else 1.0)
    assert any(p is grown.tactile_frame_embedding for g in groups for p in g["params"])

    out = tmp_path / "grown"
    pretrain(
        tiny_data,
        out,
        init=test_checkpoint,
        stages="2",
        progress=False,
        tactile_frames=3,
        cfg=TrainConfig(stage2_steps=2, stage2_batch=2, stage2_align_batch=3),
    )
    # The warm start is a candidate: its own weights are validated first, as step 0.
    history = json.loads((out / "history.json").read_text())
    starts = [r for r in history if r["stage"] == "stage2" and "val" in r and r["step"] == 0]
    assert len(starts) == 1 and 0 <= starts[0]["val"]["hardness_accuracy"] <= 1
    clip_model, clip_meta = load_checkpoint(out)
    chosen = clip_meta["trained"]["best"]["stage2"]["step"]
    assert chosen in (0, 1, 2)
    assert clip_model.cfg.tactile.frames == 3
    # A step stage 2 took trained the press's positions; the start kept has them at zero.
    assert bool(clip_model.tactile_frame_embedding.any()) == (chosen > 0)
    clip_engine = Engine(clip_model, clip_meta)
    clip = C.read_clip(pair.tactile_clip)
    answer = clip_engine.ask(clip_engine.encode(None, None, clip=clip), "Hard or soft?")
    assert answer.label in ("Hard", "Soft")


def test_a_clip_checkpoint_does_not_shrink_or_change_its_frames(capsys, tiny_data, tmp_path):
    from cli import main

    def run(*argv):
        code = main([str(a) for a in argv])
        return code, capsys.readouterr().err

    ck = tmp_path / "clips"
    args = ("--data", tiny_data, "--preset", "test", "--max-steps", 1, "--quiet")
    code, err = run("pretrain", *args, "--out", ck, "--tactile-frames", 2)
    assert code == 0, err
    for frames in (1, 3):  # dropping the press, or reading it with another number of frames
        code, err = run(
            "pretrain", *args, "--out", tmp_path / f"to{frames}", "--init", ck,
            "--tactile-frames", frames, "--stage", "2",
        )  # fmt: skip
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "only a one-frame checkpoint grows" in err
        assert not (tmp_path / f"to{frames}" / "model.safetensors").exists()


def _presets_read_three_frames(monkeypatch) -> None:
    """Every preset reads three frames of a press, so the test preset has the recipe."""
    import vitatouch.config as config

    real = config.preset
    monkeypatch.setattr(
        config,
        "preset",
        lambda name, **kw: dataclasses.replace(
            real(name, **kw), tactile=dataclasses.replace(real(name, **kw).tactile, frames=3)
        ),
    )


@pytest.mark.slow
def test_a_recipe_killed_in_its_press_resumes_there_and_only_with_its_own_settings(
    tiny_data, tmp_path, monkeypatch
):
    """The recipe killed in the press step, just after a snapshot: started again with another
    --press-steps it refuses in one line that names the flag, and keeps the snapshot; with the
    same settings, its folder and data named by other paths, it resumes the press there (the
    one-frame model is not trained again: a start is named by its checkpoint's id and data by
    its pairs, not by their paths)."""
    import vitatouch.train as T
    from vitatouch.checkpoint import read_meta
    from vitatouch.errors import VitaTouchError

    _presets_read_three_frames(monkeypatch)

    def settings(press_steps=6):
        return T.TrainConfig(
            stage1_steps=2, stage2_steps=2, stage1_batch=6, stage2_batch=2, stage2_align_batch=3,
            val_pairs=2, eval_every=2, press_steps=press_steps, press_lr=3e-5,
        )  # fmt: skip

    save = T._save_resume

    def save_then_die(out, stage, step, *args, **kw):
        save(out, stage, step, *args, **kw)
        if stage.name == "stage2" and step == 4:  # only the press has a 4th step
            raise KeyboardInterrupt

    monkeypatch.setattr(T, "_save_resume", save_then_die)
    out = tmp_path / "recipe"
    with pytest.raises(KeyboardInterrupt):
        T.pretrain(tiny_data, out, preset_name="test", progress=False, cfg=settings())
    monkeypatch.setattr(T, "_save_resume", save)
    snapshot = (out / "resume.pt").read_bytes()
    assert (out / T.ONE_FRAME_DIR / "meta.json").is_file()
    with pytest.raises(VitaTouchError) as err:
        T.pretrain(tiny_data, out, preset_name="test", progress=False, cfg=settings(press_steps=8))
    assert "\n" not in str(err.value) and "--press-steps 6 there, 8 here" in str(err.value)
    assert (out / "resume.pt").read_bytes() == snapshot

    stages: list[str] = []
    fit = T.fit
    monkeypatch.setattr(
        T, "fit", lambda model, stage, *a, **kw: stages.append(stage.name) or fit(model, stage, *a, **kw)
    )
    monkeypatch.chdir(tmp_path)
    data = pathlib.Path(os.path.relpath(tiny_data))  # the same set, spelled another way
    T.pretrain(data, pathlib.Path("recipe"), preset_name="test", progress=False, cfg=settings())
    assert stages == ["stage2"] and not (out / "resume.pt").exists()
    rows = json.loads((out / "history.json").read_text())
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4, 5, 6]  # the press's six, once each
    assert read_meta(out)["trained"]["one_frame"]["stages"] == ["stage1", "stage2"]


def test_a_clip_preset_trains_one_frame_then_the_press_as_the_two_commands_do(
    tiny_data, tmp_path, monkeypatch
):
    """A preset that reads clips (the default) is trained by its recipe in one command: the
    one-frame model, then the press learnt on top of it. The weights equal those of the two
    commands run by hand with the same seed, and a run stopped after the first step goes on
    from there instead of training the one-frame model again."""
    import vitatouch.train as T
    from vitatouch.checkpoint import load_checkpoint, read_meta

    _presets_read_three_frames(monkeypatch)
    stages: list[str] = []
    fit = T.fit
    monkeypatch.setattr(
        T, "fit", lambda model, stage, *a, **kw: stages.append(stage.name) or fit(model, stage, *a, **kw)
    )

    def settings():
        return T.TrainConfig(
            stage1_steps=2, stage2_steps=2, stage1_batch=6, stage2_batch=2, stage2_align_batch=3,
            val_pairs=2, press_steps=2, press_lr=3e-5,
        )  # fmt: skip

    # The references (temperatures, fusion, familiarity) are fitted once, on the press model:
    # the one-frame model is read by the press step only.
    import vitatouch.fitting as E

    fitted: list[str] = []

    def counted(name):
        real = getattr(E, name)
        return lambda *a, **kw: fitted.append(name) or real(*a, **kw)

    for name in ("calibrate", "fit_checkpoint_familiarity"):
        monkeypatch.setattr(E, name, counted(name))

    out = tmp_path / "recipe"
    out.mkdir()
    (out / "resume.pt").write_bytes(b"a press snapshot of another one-frame model")  # dropped
    result = T.pretrain(tiny_data, out, preset_name="test", progress=False, cfg=settings())
    assert stages == ["stage1", "stage2", "stage2"] and not (out / "resume.pt").exists()
    assert fitted == ["calibrate", "fit_checkpoint_familiarity"]
    model, meta = load_checkpoint(out)
    assert meta["temperatures"] and "familiarity" in meta
    assert model.cfg.tactile.frames == 3 and not (out / T.ONE_FRAME_DIR).exists()
    trained = meta["trained"]
    assert trained["stages"] == ["stage2"] and trained["train_config"]["peak_lr"] == 3e-5
    assert trained["one_frame"]["id"] and trained["one_frame"]["stages"] == ["stage1", "stage2"]
    assert result["one_frame"] == trained["one_frame"]
    assert trained["one_frame"]["train_config"]["peak_lr"] == settings().peak_lr  # the first step's own
    assert (out / "history-one-frame.json").is_file() and trained["recipe_wall_s"] >= trained["wall_s"]

    by_hand = tmp_path / "one"
    T.pretrain(tiny_data, by_hand, preset_name="test", progress=False, cfg=settings(), tactile_frames=1)
    assert read_meta(by_hand)["id"] == trained["one_frame"]["id"]
    grown = tmp_path / "grown"
    press = dataclasses.replace(settings(), stage2_steps=2, peak_lr=3e-5)
    T.pretrain(tiny_data, grown, init=by_hand, stages="2", progress=False, cfg=press, tactile_frames=3)
    assert read_meta(grown)["id"] == meta["id"]  # the same seed, the same weights

    # Stopped after the one-frame model was written: the next run trains only the press.
    again = tmp_path / "again"
    shutil.copytree(by_hand, again / T.ONE_FRAME_DIR)
    stages.clear()
    threads = dataclasses.replace(settings(), threads=torch.get_num_threads())  # changes nothing learnt
    T.pretrain(tiny_data, again, preset_name="test", progress=False, cfg=threads)
    assert stages == ["stage2"] and read_meta(again)["id"] == meta["id"]
    # With no press steps the clip model is trained from scratch in one go, as before.
    stages.clear()
    scratch = dataclasses.replace(settings(), press_steps=0)
    T.pretrain(tiny_data, tmp_path / "scratch", preset_name="test", progress=False, cfg=scratch)
    assert stages == ["stage1", "stage2"] and load_checkpoint(tmp_path / "scratch")[0].cfg.tactile.frames == 3


# -- issue 48: a real press is a press and a release ---------------------------------------------


def test_a_press_and_its_release_is_read_as_the_press_up_to_its_deepest_frame(tmp_path):
    """A hand-held GelSight Mini video (PhysiCLeAR's) presses and lets go: read whole, its last
    frame, the one every reader takes for the deepest contact, was the gel back at rest, and
    hard parts read as soft. The clip is cut at its deepest frame; its first frame, at rest, is
    its background."""
    press = _press_frames(n_before=3, n_growing=6)
    release = press[::-1][1:]  # the same imprint going away, back to the flat gel
    whole = np.concatenate([press, release])
    _avi(tmp_path / "press-release.avi", whole)
    clip = C.read_clip(tmp_path / "press-release.avi")
    assert len(clip) == len(press)  # cut where it was deepest
    start, deepest = C.press_span(whole)
    assert deepest == len(press) - 1 and 3 <= start < deepest  # in the growing frames
    deep = np.abs(clip.contact.astype(float) - whole[0]).mean()
    assert deep > 0.8 * np.abs(press[-1].astype(float) - whole[0]).mean()
    assert np.array_equal(C.rest_frame(clip), clip.frames[0])
    # A press that ends at its deepest frame (VitaSim's, the station's) is kept whole; one that
    # does not grow from its first frame has no frame at rest.
    kept = C.as_press(C.Clip(press))
    assert len(kept) == len(press)
    assert C.rest_frame(C.Clip(np.stack([press[-1]] * 4))) is None


def test_the_imprint_features_read_how_deep_and_wide_a_press_is():
    from vitatouch.heads import imprint_features
    from vitatouch.press import CONTACT_FEATURES, GROWTH_FEATURES, contact_features

    frames = _press_frames(n_before=3, n_growing=6)
    rest = frames[0]
    shallow, deep = contact_features(frames[4], rest), contact_features(frames[-1], rest)
    assert shallow.shape == deep.shape == (len(CONTACT_FEATURES),)
    assert deep[0] > shallow[0] and deep[3] > shallow[3]  # mean and 99th percentile of change
    none = contact_features(frames[1], rest)
    over_24 = CONTACT_FEATURES.index("area_over_24")
    assert none[over_24] == 0.0 and none[0] < shallow[0]  # the flat gel: nothing over 24 grey levels
    assert np.isfinite(none).all() and np.isfinite(deep).all()
    got = imprint_features(frames[-1], rest, C.Clip(frames))
    assert set(got) == {"imprint", "imprint_growth"} and got["imprint_growth"].shape == (
        len(GROWTH_FEATURES),
    )
    assert set(imprint_features(frames[-1], None)) == {"imprint"}  # a frame alone: no growth


def test_the_imprint_features_tell_a_sharp_imprint_from_a_gentle_one_of_the_same_change():
    """A rigid part prints steep walls of change, a soft one gentle slopes (issue 48): at the
    same mean change the sharp imprint's edge over its level is the larger, whatever the depth."""
    from vitatouch.press import CONTACT_FEATURES, contact_features

    rest = np.full((240, 320, 3), 110, np.uint8)
    bumps = np.zeros((240, 320), np.float32)
    bumps[40:200:20, 40:280:20] = 1.0  # a grid of small nubs
    sharp = cv2.dilate(bumps, np.ones((5, 5), np.uint8)) * 40.0
    gentle = cv2.GaussianBlur(sharp, (0, 0), 9)
    gentle *= sharp.mean() / gentle.mean()  # the same mean change

    def touch(height: np.ndarray) -> np.ndarray:
        return np.clip(rest + height[..., None] * np.array([1.0, 0.6, 0.3]), 0, 255).astype(np.uint8)

    ratio = CONTACT_FEATURES.index("log_edge_over_change")
    a, b = contact_features(touch(sharp), rest), contact_features(touch(gentle), rest)
    assert abs(a[0] - b[0]) < 0.25  # about the same level of change (the frames are 8-bit)
    assert a[ratio] > b[ratio] + 0.5
    red = CONTACT_FEATURES.index("mean_shift_r")
    assert a[red] > 0 and a[red] > a[red + 2]  # the colours shift as the light's colours weigh


def test_a_press_with_its_release_is_stored_whole_and_read_back_as_the_press(tmp_path):
    """The store keeps what was given (a folder's every frame, a video's bytes) with the info of
    what it holds; the contact frame it keeps, and the clip read back, are the press."""
    from storage.blobs import inspect_clip

    press = _press_frames(n_before=3, n_growing=6)
    whole = np.concatenate([press, press[::-1][1:]])
    folder = tmp_path / "press-release"
    folder.mkdir()
    for i, f in enumerate(whole):
        cv2.imwrite(str(folder / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    _avi(tmp_path / "press-release.avi", whole)
    for source in (folder, tmp_path / "press-release.avi"):
        contact_png, data, info, clip = C.read_for_store(source)
        assert info["frames"] == len(whole) and len(clip) == len(press)
        inspect_clip(data, info)  # the store's own check of what it keeps: it holds every frame
        back = C.read_clip(data)
        assert len(back) == len(press)
        contact = cv2.cvtColor(
            cv2.imdecode(np.frombuffer(contact_png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
        )
        assert np.abs(contact.astype(int) - back.contact.astype(int)).mean() < 3  # the deepest frame
