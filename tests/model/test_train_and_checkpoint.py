"""A few steps of each stage on the ``test`` preset, and the checkpoint round trip."""

import itertools
import json
import random

import numpy as np
import pytest
import torch

from vitatouch.checkpoint import load_checkpoint
from vitatouch.config import preset
from vitatouch.data import load_pairs
from vitatouch.errors import VitaTouchError
from vitatouch.inference import Engine
from vitatouch.model import VitaTouch
from vitatouch.train import STAGE1, STAGE2, TrainConfig, TrainData, lr_at, stage1_losses, stage2_losses


def test_schedule_warms_up_then_decays():
    cfg = TrainConfig()
    lrs = [lr_at(s, 100, cfg) for s in range(100)]
    assert lrs[0] == pytest.approx(cfg.warmup_lr)
    assert max(lrs) == pytest.approx(cfg.peak_lr, rel=0.05)
    assert lrs[-1] < 0.02 * cfg.peak_lr
    peak = lrs.index(max(lrs))
    assert all(a <= b for a, b in itertools.pairwise(lrs[: peak + 1]))


def test_stages_freeze_what_the_paper_freezes():
    model = VitaTouch(preset("test"))
    STAGE1.apply(model)
    assert not any(p.requires_grad for p in model.tactile_encoder.parameters())
    assert all(p.requires_grad for p in model.qformer_vision.parameters())
    assert not any(p.requires_grad for p in model.llm.parameters())
    STAGE2.apply(model)
    assert all(p.requires_grad for p in model.tactile_encoder.parameters())
    assert not any(p.requires_grad for p in model.vision_encoder.parameters())
    assert not any(p.requires_grad for p in model.proj_text.parameters())
    assert not any(p.requires_grad for p in model.llm.parameters())


def test_a_step_of_each_stage_lowers_its_loss(tiny_data):
    torch.manual_seed(0)
    model = VitaTouch(preset("test"))
    pairs = load_pairs(tiny_data)
    train = [p for p in pairs if p.split == "train"]
    data = TrainData(model, train, [p for p in pairs if p.split == "val"], progress=False)
    batch = train[:8]
    for stage in (STAGE1, STAGE2):
        params = stage.apply(model)
        opt = torch.optim.AdamW(params, lr=3e-3)
        losses = []
        for _ in range(8):
            rng, gen = random.Random(0), torch.Generator().manual_seed(0)
            terms = (
                stage1_losses(model, data, batch, "hardness", gen)
                if stage is STAGE1
                else stage2_losses(model, data, batch[:2], rng, 0.0, autocast=False)
            )
            loss = sum(stage.losses[k] * v for k, v in terms.items())
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            assert set(terms) == set(stage.losses)
        assert losses[-1] < losses[0], (stage.name, losses)


def test_stage2_trains_the_tactile_encoder_on_more_pairs_than_go_through_the_llm(tiny_data):
    torch.manual_seed(0)
    model = VitaTouch(preset("test"))
    pairs = load_pairs(tiny_data)
    train = [p for p in pairs if p.split == "train"]
    data = TrainData(model, train, [p for p in pairs if p.split == "val"], progress=False)
    STAGE2.apply(model)
    model.eval()  # no dropout: the two calls must see the same network
    batch = train[:6]

    def terms(llm_batch):
        return stage2_losses(model, data, batch, random.Random(0), 0.0, autocast=False, llm_batch=llm_batch)

    every, first_two = terms(None), terms(2)
    # The shared-space terms take all six pairs either way; only the VQA loss is on fewer.
    for name in ("align", "vt", "ground"):
        assert torch.allclose(every[name], first_two[name]), name
    assert not torch.allclose(every["vqa"], first_two["vqa"])
    # A pair beyond the LLM's sub-batch still trains the tactile encoder (through "align").
    model.zero_grad()
    only_rest = stage2_losses(model, data, batch, random.Random(0), 0.0, autocast=False, llm_batch=2)
    (only_rest["align"]).backward()
    grads = [p.grad for p in model.tactile_encoder.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    with pytest.raises(ValueError, match="stage2_align_batch"):
        TrainConfig(stage2_align_batch=0)
    with pytest.raises(ValueError, match="calibration_pairs"):
        TrainConfig(calibration_pairs=-1)
    for lr in (0.0, -1e-4, float("nan")):
        with pytest.raises(ValueError, match="peak_lr"):
            TrainConfig(peak_lr=lr)


def test_pretrain_writes_a_self_describing_checkpoint(test_checkpoint):
    names = {p.name for p in test_checkpoint.iterdir()}
    assert {"config.json", "model.safetensors", "meta.json", "curves.png", "history.json"} <= names
    assert "resume.pt" not in names
    meta = json.loads((test_checkpoint / "meta.json").read_text())
    assert meta["tasks"]["hardness"] and meta["tasks"]["roughness"]
    assert "defect" not in meta["tasks"]  # stage 3's business
    for task in ("hardness", "roughness"):
        assert meta["temperatures"][task] > 0
        f = meta["fusion"][task]
        assert {"llm", "vision", "tactile"} <= set(f) and min(f[k] for k in ("llm", "vision", "tactile")) >= 0
        assert set(f["alone"]) == {"vision", "tactile"}  # one-image weights, fitted separately
        assert all(set(w) == {"llm", "align"} for w in f["alone"].values())
    assert meta["trained"]["stages"] == ["stage1", "stage2"]
    assert meta["id"].startswith("vitatouch-test-")


def test_checkpoint_round_trip_gives_the_same_answers(test_checkpoint, tiny_data):
    model, meta = load_checkpoint(test_checkpoint)
    again, _ = load_checkpoint(test_checkpoint)
    pair = load_pairs(tiny_data, splits=("test",))[0]
    from vitatouch.imageio import load_rgb

    rgb, tac = load_rgb(pair.rgb), load_rgb(pair.tactile)
    a, b = Engine(model, meta), Engine(again, meta)
    sa = a.score(a.encode(rgb, tac), "Is it hard or soft?", ["Hard", "Soft"])
    sb = b.score(b.encode(rgb, tac), "Is it hard or soft?", ["Hard", "Soft"])
    assert torch.allclose(sa, sb)


def test_tampered_or_incomplete_checkpoints_are_refused(test_checkpoint, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(test_checkpoint, bad)
    data = bytearray((bad / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (bad / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(VitaTouchError, match="does not match the hash"):
        load_checkpoint(bad)
    (bad / "model.safetensors").unlink()
    with pytest.raises(VitaTouchError, match=r"model\.safetensors is missing"):
        load_checkpoint(bad)
    with pytest.raises(VitaTouchError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")


def _few_steps() -> TrainConfig:
    return TrainConfig(
        stage1_steps=4,
        stage2_steps=2,
        stage1_batch=8,
        stage2_batch=2,
        stage2_align_batch=4,
        eval_every=2,
        val_pairs=2,
    )


def test_resume_continues_an_interrupted_stage(tiny_data, tmp_path):
    from vitatouch.train import load_resume, pretrain

    cfg = _few_steps()
    out = tmp_path / "ck"
    pretrain(tiny_data, out, preset_name="test", stages="1", cfg=cfg, progress=False, max_steps=2)
    # Simulate a kill after step 2 of 4: the resume file is what a dead run leaves.
    assert not (out / "resume.pt").exists()
    cfg2 = _few_steps()  # pretrain capped the first one's steps in place
    from vitatouch.train import History, fit

    model = VitaTouch(preset("test"))
    pairs = load_pairs(tiny_data)
    data = TrainData(
        model,
        [p for p in pairs if p.split == "train"],
        [p for p in pairs if p.split == "val"],
        progress=False,
    )
    cfg2.stage1_steps = 2
    fit(model, STAGE1, data, cfg2, out, history=History(), progress=False)
    snap = load_resume(out)
    assert snap["stage"] == "stage1" and snap["step"] == 2
    cfg2.stage1_steps = 4
    history = History(list(snap["history"]))
    model.load_state_dict(snap["model"], strict=False)
    best = fit(model, STAGE1, data, cfg2, out, history=history, progress=False, resume=snap)
    assert [r["step"] for r in history.rows if "loss" in r][-2:] == [3, 4]
    assert best["step"] in (2, 4)


def test_engine_answers_with_one_modality_and_refuses_none(test_checkpoint):
    engine = Engine.load(test_checkpoint)
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for rgb, tac in ((img, None), (None, img), (img, img)):
        ctx = engine.encode(rgb, tac)
        ans = engine.ask(ctx, "Is this object hard or soft?")
        assert ans.task == "hardness" and ans.label in ("Hard", "Soft")
        assert 0.0 < ans.confidence <= 1.0
        assert sum(ans.scores.values()) == pytest.approx(1.0)
    assert engine.encode(img, None).modalities == ("vision",)
    with pytest.raises(VitaTouchError, match="RGB image, a tactile image, or both"):
        engine.encode(None, None)
    with pytest.raises(VitaTouchError, match="background needs its tactile image"):
        engine.encode(img, None, background=img)
    # Touch is read against its background: a different background is a different prefix.
    flat = np.full_like(img, 100)
    a = engine.encode(None, img, background=flat).prefix
    b = engine.encode(None, img, background=img).prefix
    assert not torch.allclose(a, b)


def test_engine_multi_turn_stream_and_bounded_questions(test_checkpoint):
    engine = Engine.load(test_checkpoint)
    img = np.full((40, 40, 3), 128, np.uint8)
    ctx = engine.encode(img, img)
    first = engine.ask(ctx, "Describe the material.", max_new_tokens=4)
    # A material answer names the material (the description after it), from a closed set.
    assert first.task == "material" and first.label in engine.classes_of("material")
    assert first.answer.lower().startswith(f"{first.label.lower()}: ")
    follow = engine.ask(ctx, "Is it rough?", history=[("Describe the material.", first.answer)])
    assert follow.label in engine.tasks["roughness"]
    # A closed-set label is the pair's, not the conversation's: the same first or after others.
    alone = engine.ask(ctx, "Is it rough?")
    assert (follow.label, follow.scores) == (alone.label, alone.scores)
    # The same question in other words: the same label at the same confidence (issue 54, 5).
    for task, asked in (("hardness", ("Is this object hard or soft?", "is this thing soft?")),
                        ("roughness", ("Is it rough?", "How smooth does the surface feel?"))):  # fmt: skip
        one, other = (engine.ask(ctx, q) for q in asked)
        assert one.task == other.task == task and (one.label, one.scores) == (other.label, other.scores)
    # Free text follows the conversation.
    assert (
        engine.score(ctx, "Why?", ["Yes", "No"], [("Is it rough?", "Rough")]).tolist()
        != engine.score(ctx, "Why?", ["Yes", "No"]).tolist()
    )
    streamed = "".join(engine.stream(ctx, "Describe the material.", max_new_tokens=4))
    assert streamed.strip() == engine.generate(ctx, "Describe the material.", max_new_tokens=4)
    # 100 KB of text and control characters: bounded, answered.
    long = engine.ask(ctx, "hard? " * 20000 + "\x00\x07\x1b[2J")
    assert long.label in ("Hard", "Soft")
    with pytest.raises(VitaTouchError, match="empty"):
        engine.ask(ctx, " \x00 ")


def test_score_matches_a_full_forward(test_checkpoint):
    from vitatouch.model import build_inputs, tokenize_chat

    engine = Engine.load(test_checkpoint)
    m = engine.model
    img = np.random.default_rng(1).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    ctx = engine.encode(img, img)
    q = "Is the surface smooth, textured or rough?"
    scores = engine.score(ctx, q, ["Smooth", "Textured", "Rough"], exact=True)
    for cand, score in zip(["Smooth", "Textured", "Rough"], scores, strict=True):
        chat = tokenize_chat(m.tokenizer, m.cfg.llm.system_prompt, [(q, cand)])
        embeds, attn, labels = build_inputs(ctx.prefix, ctx.prefix_mask, [chat], m.llm.get_input_embeddings())
        with torch.no_grad():
            logits = m.llm(inputs_embeds=embeds, attention_mask=attn).logits[0, :-1]
        target = labels[0, 1:]
        keep = (target != -100).nonzero().squeeze(1)[:-1]  # the answer and its end-of-turn token
        full = torch.log_softmax(logits, -1)[keep, target[keep]].sum()
        assert score == pytest.approx(float(full), abs=1e-3)


def test_batched_generation_matches_one_at_a_time(test_checkpoint):
    engine = Engine.load(test_checkpoint)
    rng = np.random.default_rng(2)
    items = []
    for i in range(3):
        img = rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)
        ctx = engine.encode(img, img if i != 1 else None)  # mixed prefix lengths are grouped
        items.append((ctx, "Describe the material." if i else "Give five words describing the part, please."))
    batched = engine.generate_many(items, max_new_tokens=6, batch_size=2)
    single = [engine.generate(ctx, q, max_new_tokens=6) for ctx, q in items]
    assert batched == single


def test_adapter_round_trip_and_swap_without_reload(test_checkpoint, tmp_path):
    import json as _json

    from peft import LoraConfig, get_peft_model

    engine = Engine.load(test_checkpoint)
    base_llm = engine.model.llm
    img = np.random.default_rng(3).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    q, cands = "Is this object hard or soft?", ["Hard", "Soft"]
    dq, dcands = "Does this part have a defect?", ["Normal", "Scratch"]
    before = engine.score(engine.encode(img, img), q, cands)
    before_defect = engine.score(engine.encode(img, img), dq, dcands, task="defect")
    # An adapter as stage 3 writes it: PEFT's own folder format, LoRA on the attention projections.
    import copy

    torch.manual_seed(0)
    peft_model = get_peft_model(
        copy.deepcopy(base_llm),
        LoraConfig(
            r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"], lora_dropout=0.0, init_lora_weights=False
        ),
    )
    peft_model.save_pretrained(tmp_path / "adapter")
    (tmp_path / "adapter" / "vitatouch_task.json").write_text(
        _json.dumps({"task": "defect", "classes": ["Normal", "Scratch"]})
    )
    engine.set_adapter(tmp_path / "adapter", adapter_id="run-1")
    ctx = engine.encode(img, img)
    with_adapter = engine.score(ctx, dq, dcands, task="defect")
    assert not torch.allclose(before_defect, with_adapter)
    # A task adapter answers its own task only: a hardness question still gets the base model,
    # from the same encoded pair (each LLM state keeps its own cache of the pair).
    assert torch.allclose(engine.score(ctx, q, cands, task="hardness"), before)
    assert torch.allclose(engine.score(ctx, dq, dcands, task="defect"), with_adapter)
    assert engine.version == {"checkpoint": engine.revision, "adapter": "run-1"}
    assert engine.revision.startswith(engine.meta["id"] + ".m")
    ans = engine.ask(engine.encode(img, img), "Does this part have a defect?")
    assert ans.task == "defect" and ans.label in ("Normal", "Scratch")
    # Roll back to no adapter: the base model's answers exactly, no reload.
    engine.set_adapter(None)
    assert engine.adapter_id is None and "defect" not in engine.tasks
    assert torch.allclose(engine.score(engine.encode(img, img), q, cands), before)
    # A fresh engine with the adapter gives the same scores as the swapped one.
    fresh = Engine.load(test_checkpoint, tmp_path / "adapter")
    assert torch.allclose(
        fresh.score(fresh.encode(img, img), dq, dcands, task="defect"), with_adapter, atol=1e-5
    )
    with pytest.raises(VitaTouchError, match="not a PEFT adapter"):
        engine.set_adapter(tmp_path)
    from vitatouch.checkpoint import folder_sha256

    good = folder_sha256(tmp_path / "adapter")
    engine.set_adapter(tmp_path / "adapter", sha256=good)
    with pytest.raises(VitaTouchError, match="recorded hash"):
        engine.set_adapter(tmp_path / "adapter", sha256="0" * 64)


def test_fused_class_scores_are_probabilities_and_fall_back_without_fusion(test_checkpoint):
    engine = Engine.load(test_checkpoint)
    img = np.random.default_rng(4).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    ctx = engine.encode(img, img)
    classes = engine.tasks["roughness"]
    probs, raw = engine.class_scores(ctx, "roughness", "Smooth, textured or rough?", classes)
    assert probs.shape == raw.shape == (len(classes),)
    assert float(probs.sum()) == pytest.approx(1.0, abs=1e-5)
    parts = engine.alignment_by_modality(ctx, classes)
    assert set(parts) == {"vision", "tactile"}
    f = engine.fusion["roughness"]
    want = f["llm"] * raw + f["vision"] * parts["vision"] + f["tactile"] * parts["tactile"]
    # Fused logits reach the thousands for the random test model, where float32 sums in another
    # order differ by 1e-4: compare at that resolution.
    assert torch.allclose(probs, torch.softmax(want, dim=0), atol=1e-4)
    # A pair with one image is scored with the weights fitted for one image of that modality.
    one = engine.encode(None, img)
    probs1, raw1 = engine.class_scores(one, "roughness", "Smooth, textured or rough?", classes)
    g = f["alone"]["tactile"]
    want1 = g["llm"] * raw1 + g["align"] * engine.alignment(one, classes)
    assert torch.allclose(probs1, torch.softmax(want1, dim=0), atol=1e-5)
    # Weights of 0 for everything a pair has would leave no score: the LLM's then answers.
    engine.fusion = {"roughness": {"llm": 0.0, "vision": 0.0, "tactile": 1.0}}
    rgb_only = engine.encode(img, None)
    probs3, raw3 = engine.class_scores(rgb_only, "roughness", "Smooth, textured or rough?", classes)
    assert torch.allclose(probs3, engine.confidence("roughness", raw3))
    # A checkpoint fitted before the per-modality weights (one "align" weight) still loads.
    engine.fusion = {"roughness": {"llm": 0.5, "align": 2.0}}
    probs2, raw2 = engine.class_scores(ctx, "roughness", "Smooth, textured or rough?", classes)
    want2 = 0.5 * raw2 + 2.0 * engine.alignment(ctx, classes)
    assert torch.allclose(probs2, torch.softmax(want2, dim=0), atol=1e-5)
    engine.fusion = {}
    probs, raw = engine.class_scores(ctx, "roughness", "Smooth, textured or rough?", classes)
    assert torch.allclose(probs, engine.confidence("roughness", raw))


def test_a_description_is_chosen_among_the_trained_ones(test_checkpoint, tiny_data):
    engine = Engine.load(test_checkpoint)
    train = {p.questions["material"].answer for p in load_pairs(tiny_data) if p.split == "train"}
    assert engine.descriptions and set(engine.descriptions) == train
    # Calibration fits the description fusion where the true descriptions are known ones.
    from vitatouch.fitting import calibrate

    pairs = [p for p in load_pairs(tiny_data) if p.split == "train"][:6]
    temps, fusion = calibrate(engine.model, pairs, engine.tasks, engine.descriptions)
    assert {"llm", "vision", "tactile"} <= set(fusion["material"]) and "material" not in temps
    img = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    ctx = engine.encode(img, img)
    text, probs = engine.describe(ctx, "Describe the material.")
    assert text in engine.descriptions and text == max(probs, key=probs.get)
    assert 1 < len(probs) <= 6 and sum(probs.values()) == pytest.approx(1.0)
    ans = engine.ask(ctx, "Which descriptors fit this material?")
    assert ans.task == "material" and ans.label in engine.classes_of("material")
    assert ans.answer.split(": ", 1)[1] in engine.descriptions
    assert engine.describes("material") and engine.describes("hardness") and not engine.describes("other")
    # Every candidate's score is its own: the shortlist's LLM scores follow the candidates.
    cands = list(probs)
    s1 = engine.description_scores(ctx, "Describe the material.", cands)
    s2 = engine.description_scores(ctx, "Describe the material.", cands[::-1])
    assert torch.allclose(s1, s2.flip(0), atol=1e-5)
    # A checkpoint without descriptions (older ones) generates its description.
    engine.descriptions = []
    assert not engine.describes("material")
    assert isinstance(engine.ask(ctx, "Describe the material.", max_new_tokens=4).answer, str)


def test_a_half_precision_save_loads_back_within_float16(test_model, tmp_path):
    """The shipped default is stored as float16 (to stay small): it loads into the float32 model
    with every trained weight within float16's rounding, the integer buffers exact."""
    from vitatouch.checkpoint import load_checkpoint, save_checkpoint

    save_checkpoint(test_model, tmp_path / "half", {"tasks": {"hardness": ["Hard", "Soft"]}}, half=True)
    loaded, meta = load_checkpoint(tmp_path / "half")
    assert meta["id"].startswith("vitatouch-test-")
    want, got = test_model.saved_state(), loaded.saved_state()
    assert set(want) == set(got)
    for k, v in want.items():
        assert got[k].dtype == v.dtype
        if v.is_floating_point():
            assert torch.allclose(got[k], v.half().float(), atol=0, rtol=0), k
        else:
            assert torch.equal(got[k], v), k


def test_a_model_rounded_to_half_computes_what_its_half_checkpoint_loads_as(tmp_path):
    """pretrain fits the fusion, temperatures and familiarity of a half-precision checkpoint on
    the model rounded as it will be saved, so they hold for the weights that ship."""
    from vitatouch.checkpoint import load_checkpoint, round_to_half, save_checkpoint
    from vitatouch.config import preset
    from vitatouch.model import VitaTouch

    torch.manual_seed(1)
    model = VitaTouch(preset("test")).eval()
    before = {k: v.clone() for k, v in model.saved_state().items()}
    round_to_half(model)
    after = model.saved_state()
    assert any(not torch.equal(before[k], after[k]) for k in before if before[k].is_floating_point())
    save_checkpoint(model, tmp_path / "half", {"tasks": {"hardness": ["Hard", "Soft"]}}, half=True)
    loaded, _ = load_checkpoint(tmp_path / "half")
    for k, v in loaded.saved_state().items():
        assert torch.equal(v, after[k]), k  # the same numbers, to the bit
    size = model.cfg.tactile.image_size
    frame = torch.rand(1, 3, size, size)
    assert torch.equal(model.tactile_tokens(frame), loaded.tactile_tokens(frame))
    round_to_half(model)  # rounding twice changes nothing
    assert all(torch.equal(v, after[k]) for k, v in model.saved_state().items())


def _killed_after_snapshot(monkeypatch, stage_name: str, at_step: int):
    """Make training die just after ``stage_name``'s snapshot at ``at_step`` (the plug pulled),
    as a KeyboardInterrupt; returns the real snapshot writer, to put back."""
    from vitatouch import train

    real = train._save_resume

    def save_then_die(out, stage, step, *args, **kw):
        real(out, stage, step, *args, **kw)
        if stage.name == stage_name and step == at_step:
            raise KeyboardInterrupt

    monkeypatch.setattr(train, "_save_resume", save_then_die)
    return real


def test_a_resumed_stage_takes_the_steps_the_killed_one_would_have(tiny_data, tmp_path, monkeypatch):
    """Killed after its step-2 snapshot, then resumed in a fresh model: the same batches, random
    draws and optimiser state, so the same losses at steps 3 and 4 and the same weights as a run
    never interrupted."""
    from vitatouch import train

    pairs = load_pairs(tiny_data)
    split = ([p for p in pairs if p.split == "train"], [p for p in pairs if p.split == "val"])

    def fresh():
        torch.manual_seed(0)
        model = VitaTouch(preset("test"))
        return model, TrainData(model, *split, progress=False)

    cfg = _few_steps()
    cfg.stage1_steps = 4
    model, data = fresh()
    whole_history = train.History()
    train.fit(model, STAGE1, data, cfg, tmp_path / "whole", history=whole_history, progress=False)
    whole = {k: v.clone() for k, v in model.saved_state().items()}

    real = _killed_after_snapshot(monkeypatch, "stage1", 2)
    model, data = fresh()
    with pytest.raises(KeyboardInterrupt):
        train.fit(model, STAGE1, data, cfg, tmp_path / "killed", history=train.History(), progress=False)
    monkeypatch.setattr(train, "_save_resume", real)
    snap = train.load_resume(tmp_path / "killed")
    assert snap["step"] == 2 and snap["order"]
    torch.manual_seed(123)  # a new process: whatever state torch starts in
    model, data = fresh()
    model.load_state_dict(snap["model"], strict=False)
    history = train.History(list(snap["history"]))
    train.fit(model, STAGE1, data, cfg, tmp_path / "killed", history=history, progress=False, resume=snap)

    def losses(h):
        return [(r["step"], r["loss"]) for r in h.rows if "loss" in r and r["step"] > 2]

    assert losses(history) == losses(whole_history) and len(losses(history)) == 2
    resumed = model.saved_state()
    assert all(torch.equal(resumed[k], whole[k]) for k in whole)


def test_a_run_resumed_in_stage_2_still_records_what_stage_1_reached(tiny_data, tmp_path, monkeypatch):
    """Killed after stage 2's first snapshot and started again with the same ``--out``: the
    checkpoint's meta.json names both stages, stage 1's best validation taken from the kept
    history (a resumed run once recorded stage 2 alone)."""
    import json

    from vitatouch import train

    cfg = _few_steps()
    cfg.stage2_steps = 4
    real = _killed_after_snapshot(monkeypatch, "stage2", 2)
    out = tmp_path / "ck"
    with pytest.raises(KeyboardInterrupt):
        train.pretrain(tiny_data, out, preset_name="test", cfg=cfg, progress=False)
    stage1_vals = [r for r in train.load_resume(out)["history"] if r["stage"] == "stage1" and "val" in r]
    monkeypatch.setattr(train, "_save_resume", real)
    train.pretrain(tiny_data, out, preset_name="test", cfg=cfg, progress=False)
    trained = json.loads((out / "meta.json").read_text())["trained"]
    assert trained["stages"] == ["stage1", "stage2"]
    best = max(stage1_vals, key=lambda r: r["val"]["mean_task_score"])
    assert trained["best"]["stage1"]["step"] == best["step"] and trained["best"]["stage1"]["resumed"]
    assert trained["best"]["stage2"]["step"] in (2, 4)


def test_a_snapshot_resumes_only_the_run_that_left_it(tiny_data, tmp_path, monkeypatch):
    """Killed in stage 1, then started again with other settings (another stage-2 length, a cap
    of steps): refused in one line naming the setting, the snapshot kept; with the same
    settings and another thread count it resumes. (A snapshot once resumed whatever the flags.)"""
    from dataclasses import replace

    from vitatouch import train

    cfg = _few_steps()
    real = _killed_after_snapshot(monkeypatch, "stage1", 2)
    out = tmp_path / "ck"
    with pytest.raises(KeyboardInterrupt):
        train.pretrain(tiny_data, out, preset_name="test", cfg=replace(cfg), progress=False)
    monkeypatch.setattr(train, "_save_resume", real)
    snapshot = (out / "resume.pt").read_bytes()
    with pytest.raises(VitaTouchError) as err:
        train.pretrain(tiny_data, out, preset_name="test", cfg=replace(cfg, stage2_steps=3), progress=False)
    msg = str(err.value)
    assert "\n" not in msg and "--stage2-steps 2 there, 3 here" in msg and "delete it to start over" in msg
    with pytest.raises(VitaTouchError, match="--stage1-steps 4 there, 3 here"):
        train.pretrain(tiny_data, out, preset_name="test", cfg=replace(cfg), max_steps=3, progress=False)
    with pytest.raises(VitaTouchError, match="--llm-dtype"):
        train.pretrain(
            tiny_data, out, preset_name="test", cfg=replace(cfg), llm_dtype="bfloat16", progress=False
        )
    assert (out / "resume.pt").read_bytes() == snapshot and not (out / "meta.json").exists()
    resumed = train.pretrain(
        tiny_data, out, preset_name="test", cfg=replace(cfg, threads=torch.get_num_threads()), progress=False
    )
    assert resumed["stages"] == ["stage1", "stage2"] and not (out / "resume.pt").exists()
    rows = json.loads((out / "history.json").read_text())
    assert [r["step"] for r in rows if r["stage"] == "stage1" and "loss" in r] == [1, 2, 3, 4]


def test_run_settings_read_unset_model_folders_as_none_and_keep_given_ones():
    """The command line passes the paper preset's folders as a dict of Nones when none is given:
    the same run as the Python call without them (a rerun from the CLI once refused the
    snapshot of the same run for it); folders that are given count."""
    from types import SimpleNamespace

    from vitatouch.data import Pair
    from vitatouch.train import run_settings

    model = SimpleNamespace(
        cfg=SimpleNamespace(tactile=SimpleNamespace(frames=1), llm=SimpleNamespace(dtype="float32"))
    )
    pairs = [Pair("a", "o", "train", None, None), Pair("b", "o", "val", None, None)]

    def settings(paths):
        return run_settings(
            TrainConfig(), model, preset_name="default", stages="all", init_id=None, pairs=pairs, paths=paths
        )

    unset = {"vision": None, "tactile": None, "text": None, "llm": None}
    assert settings(unset) == settings(None)
    assert settings({**unset, "llm": "/models/vicuna"}) != settings(None)
    moved = [Pair("a", "o", "val", None, None), Pair("b", "o", "train", None, None)]
    assert run_settings(
        TrainConfig(), model, preset_name="default", stages="all", init_id=None, pairs=moved
    ) != settings(None)
