import dataclasses

import pytest

from vitatouch.config import EncoderConfig, LLMConfig, QFormerConfig, VitaTouchConfig, preset


@pytest.mark.parametrize("name", ["default", "test"])
def test_presets_round_trip_through_json(name, tmp_path):
    cfg = preset(name)
    cfg.save(tmp_path / "config.json")
    assert VitaTouchConfig.load(tmp_path / "config.json") == cfg


def test_default_preset_is_the_paper_shape():
    cfg = preset("default")
    assert cfg.qformer_vision.num_queries == cfg.qformer_tactile.num_queries == 32
    assert cfg.prefix_length == 64
    assert cfg.vision.kind == cfg.tactile.kind == "efficientnet_lite0"
    assert cfg.llm.kind == "smollm2" and cfg.text.kind == "minilm"


def test_paper_preset_needs_its_folders():
    with pytest.raises(ValueError, match="vision, tactile, text, llm"):
        preset("paper")
    cfg = preset(
        "paper", paths={"vision": "/m/eva", "tactile": "/m/anytouch", "text": "/m/bert", "llm": "/m/vicuna"}
    )
    assert cfg.llm.path == "/m/vicuna" and cfg.qformer_vision.num_layers == 12


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: EncoderConfig(kind="resnet"), "EncoderConfig.kind"),
        (lambda: EncoderConfig(kind="hf"), "EncoderConfig.path"),
        (lambda: QFormerConfig(hidden_size=30, num_heads=4), "QFormerConfig.hidden_size"),
        (lambda: QFormerConfig(num_queries=0), "QFormerConfig.num_queries"),
        (lambda: QFormerConfig(dropout=1.5), "QFormerConfig.dropout"),
        (lambda: LLMConfig(max_length=10), "LLMConfig.max_length"),
        (lambda: VitaTouchConfig(embed_dim=2), "VitaTouchConfig.embed_dim"),
    ],
)
def test_bad_values_name_their_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_unknown_config_keys_are_refused():
    data = preset("test").to_dict()
    data["qformer_vision"]["num_querys"] = 8
    with pytest.raises(ValueError, match="num_querys"):
        VitaTouchConfig.from_dict(data)
    data = dataclasses.asdict(preset("test"))
    data["extra"] = 1
    with pytest.raises(ValueError, match="extra"):
        VitaTouchConfig.from_dict(data)
