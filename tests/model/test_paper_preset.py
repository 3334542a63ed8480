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
    from vitatouch.cli import main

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
