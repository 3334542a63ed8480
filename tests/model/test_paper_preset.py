"""The ``paper`` preset loads the paper's components by local path: proved with tiny random
models in the same formats (a ViT for EVA-CLIP-G and AnyTouch, a BERT, a Llama for Vicuna)."""

import dataclasses

import numpy as np
import pytest
import torch

from vitatouch.checkpoint import load_checkpoint, save_checkpoint
from vitatouch.config import preset
from vitatouch.inference import Engine
from vitatouch.model import VitaTouch


@pytest.fixture(scope="module")
def paper_folders(tmp_path_factory):
    from transformers import BertConfig, BertModel, LlamaConfig, LlamaForCausalLM, ViTConfig, ViTModel

    from vitatouch.config import LLMConfig
    from vitatouch.encoders import minilm_folder
    from vitatouch.llm import load_tokenizer

    root = tmp_path_factory.mktemp("paper")
    torch.manual_seed(0)
    for name in ("eva", "anytouch"):
        ViTModel(
            ViTConfig(
                image_size=32,
                patch_size=8,
                hidden_size=24,
                num_hidden_layers=1,
                num_attention_heads=2,
                intermediate_size=48,
            )
        ).save_pretrained(root / name)
    bert = BertModel(
        BertConfig(
            vocab_size=30522, hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64
        ),
        add_pooling_layer=False,
    )
    bert.save_pretrained(root / "bert")
    from transformers import AutoTokenizer

    AutoTokenizer.from_pretrained(minilm_folder()).save_pretrained(root / "bert")
    tok = load_tokenizer(LLMConfig(kind="tiny_llama"))
    LlamaForCausalLM(
        LlamaConfig(
            vocab_size=len(tok),
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            num_key_value_heads=1,
        )
    ).save_pretrained(root / "vicuna")
    tok.save_pretrained(root / "vicuna")
    return {
        "vision": str(root / "eva"),
        "tactile": str(root / "anytouch"),
        "text": str(root / "bert"),
        "llm": str(root / "vicuna"),
    }


def test_paper_preset_builds_saves_loads_and_answers(paper_folders, tmp_path):
    cfg = preset("paper", paths=paper_folders)
    small = dataclasses.replace(
        cfg.qformer_vision, num_queries=4, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64
    )
    cfg = dataclasses.replace(
        cfg,
        qformer_vision=small,
        qformer_tactile=dataclasses.replace(small),
        vision=dataclasses.replace(cfg.vision, image_size=32),
        tactile=dataclasses.replace(cfg.tactile, image_size=32),
    )
    model = VitaTouch(cfg).eval()
    assert model.vision_encoder.out_dim == 24
    assert model.qformer_vision.model.config.encoder_hidden_size == 24  # derived, not typed
    # Frozen local weights are not copied into the checkpoint; the trained parts are.
    saved = model.saved_state()
    assert not any(k.startswith(("llm.", "vision_encoder.", "text_encoder.")) for k in saved)
    assert any(k.startswith("tactile_encoder.") for k in saved)
    save_checkpoint(model, tmp_path / "ck", {"tasks": {"hardness": ["Hard", "Soft"]}})
    loaded, meta = load_checkpoint(tmp_path / "ck")
    assert loaded.cfg == cfg
    img = np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    engine = Engine(loaded, meta)
    ans = engine.ask(engine.encode(img, img), "Hard or soft?")
    assert ans.label in ("Hard", "Soft")
    ref = Engine(model, meta)
    assert torch.allclose(
        engine.score(engine.encode(img, img), "Hard or soft?", ["Hard", "Soft"]),
        ref.score(ref.encode(img, img), "Hard or soft?", ["Hard", "Soft"]),
        atol=1e-5,
    )


def test_a_clip_style_folder_gives_its_image_tower(tmp_path):
    """EVA-CLIP ships as a CLIP-style model (text and image towers): the encoder takes the
    image tower's tokens, not the composite model (which wants input_ids too)."""
    from transformers import CLIPConfig, CLIPModel

    from vitatouch.config import EncoderConfig
    from vitatouch.encoders import ImageEncoder

    CLIPModel(
        CLIPConfig(
            text_config={
                "hidden_size": 16,
                "num_hidden_layers": 1,
                "num_attention_heads": 2,
                "intermediate_size": 32,
            },
            vision_config={
                "image_size": 32,
                "patch_size": 8,
                "hidden_size": 24,
                "num_hidden_layers": 1,
                "num_attention_heads": 2,
                "intermediate_size": 48,
            },
            projection_dim=8,
        )
    ).save_pretrained(tmp_path / "clip")
    enc = ImageEncoder(EncoderConfig(kind="hf", path=str(tmp_path / "clip"), image_size=32))
    assert enc.out_dim == 24
    tokens = enc(torch.randn(2, 3, 32, 32))
    assert tokens.shape == (2, 17, 24)  # 16 patches and the class token


def test_pretrain_paper_names_the_folders_it_needs(tmp_path, tiny_data, capsys):
    from cli import main

    code = main(
        [
            "pretrain",
            "--data",
            str(tiny_data),
            "--out",
            str(tmp_path / "ck"),
            "--preset",
            "paper",
            "--vision-model",
            str(tmp_path),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--tactile-model DIR --text-model DIR --llm-model DIR" in err and "--vision-model" not in err


def _small_paper(paths, **llm):
    cfg = preset("paper", paths=paths)
    small = dataclasses.replace(
        cfg.qformer_vision, num_queries=4, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64
    )
    return dataclasses.replace(
        cfg,
        qformer_vision=small,
        qformer_tactile=dataclasses.replace(small),
        vision=dataclasses.replace(cfg.vision, image_size=32),
        tactile=dataclasses.replace(cfg.tactile, image_size=32),
        llm=dataclasses.replace(cfg.llm, **llm),
    )


def test_the_paper_llm_is_held_in_bfloat16_under_float32_trained_parts(paper_folders, tiny_data, tmp_path):
    """Vicuna-7B takes 28 GB in float32: the paper preset holds the frozen LLM in bfloat16
    (14 GB) while the parts that train stay float32. Stage 2, the engine and stage 3 all run
    on it, and it answers as the float32 LLM does to bfloat16's precision."""
    import random

    from finetune.lora import LoraSettings, encode_examples, train_lora
    from vitatouch.data import load_pairs, load_rgb
    from vitatouch.train import STAGE2, TrainData, stage2_losses

    cfg = _small_paper(paper_folders)
    assert cfg.llm.dtype == "bfloat16"
    torch.manual_seed(0)
    model = VitaTouch(cfg)
    assert model.llm_dtype == torch.bfloat16
    assert all(p.dtype == torch.bfloat16 for p in model.llm.parameters())
    assert model.llm_proj_tactile.weight.dtype == torch.float32
    assert model.qformer_tactile.query_tokens.dtype == torch.float32

    # Stage 2: the VQA loss through the bfloat16 LLM reaches the float32 projections.
    pairs = load_pairs(tiny_data)
    train = [p for p in pairs if p.split == "train"]
    data = TrainData(model, train, [p for p in pairs if p.split == "val"], progress=False)
    STAGE2.apply(model)
    terms = stage2_losses(model, data, train[:2], random.Random(0), 0.0, autocast=False)
    sum(terms.values()).backward()
    grad = model.llm_proj_tactile.weight.grad
    assert (
        grad is not None
        and grad.dtype == torch.float32
        and torch.isfinite(grad).all()
        and grad.abs().sum() > 0
    )
    model.eval()

    # The engine: the same trained parts over a float32 copy of the LLM give the same scores to
    # bfloat16's precision (8 bits of mantissa).
    save_checkpoint(model, tmp_path / "ck", {"tasks": {"hardness": ["Hard", "Soft"]}})
    loaded, meta = load_checkpoint(tmp_path / "ck")
    assert loaded.cfg.llm.dtype == "bfloat16" and loaded.llm_dtype == torch.bfloat16
    wide = VitaTouch(_small_paper(paper_folders, dtype="float32")).eval()
    wide.load_state_dict(loaded.saved_state(), strict=False)
    assert wide.llm_dtype == torch.float32
    img = np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    narrow_engine, wide_engine = Engine(loaded, meta), Engine(wide, meta)
    q, cands = "Is this object hard or soft?", ["Hard", "Soft"]
    ctx = narrow_engine.encode(img, img)
    assert ctx.prefix.dtype == torch.bfloat16
    narrow = narrow_engine.score(ctx, q, cands, exact=True)
    assert narrow.dtype == torch.float32 and torch.isfinite(narrow).all()
    assert torch.allclose(
        narrow, wide_engine.score(wide_engine.encode(img, img), q, cands, exact=True), atol=0.01
    )
    assert isinstance(narrow_engine.generate(ctx, "Describe the material.", max_new_tokens=4), str)

    # Stage 3: LoRA trains (in float32, peft's default) on the bfloat16 LLM.
    items = [
        (p.pair_id, "Normal" if i % 2 else "Dent", load_rgb(p.rgb, what="rgb"), load_rgb(p.tactile, what="t"))
        for i, p in enumerate(train[:6])
    ]
    examples = encode_examples(loaded, items)
    result = train_lora(
        loaded,
        examples[:4],
        examples[4:],
        "defect",
        ["Normal", "Dent"],
        tmp_path / "adapter",
        LoraSettings(max_epochs=1, min_epochs=1, batch_size=2, top_layers=1),  # the split forward
    )
    assert result.steps > 0 and np.isfinite(result.best_val_loss)
    assert result.state and all(v.dtype == torch.float32 for v in result.state.values())
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    # ... and the engine over the bfloat16 LLM swaps it in and answers with it.
    narrow_engine.set_adapter(tmp_path / "adapter", adapter_id="run-1")
    with_adapter = narrow_engine.score(
        narrow_engine.encode(img, img), "Any defect?", ["Normal", "Dent"], task="defect"
    )
    assert with_adapter.dtype == torch.float32 and torch.isfinite(with_adapter).all()
