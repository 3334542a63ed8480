"""The multimodal prefix and the chat text around it: shapes, label alignment, absent modalities."""

import pytest
import torch

from vitatouch.model import IGNORE_INDEX, Encoded, build_inputs, tokenize_chat


def _chat(model, turns):
    return tokenize_chat(model.tokenizer, model.cfg.llm.system_prompt, turns)


def test_chat_segments_follow_the_llm_template(test_model):
    tok = test_model.tokenizer
    chat = _chat(test_model, [("Is it hard?", "Hard"), ("Rough?", "Smooth")])
    head = tok.decode(chat.head)
    assert head.startswith("<|im_start|>system\n") and head.endswith("<|im_start|>user\n")
    texts = [(tok.decode(ids), target) for ids, target in chat.segments]
    assert [t for _, t in texts] == [False, True, False, True]
    assert texts[1][0].startswith("Hard<|im_end|>") and texts[3][0].startswith("Smooth<|im_end|>")
    # The whole conversation, prefix removed, is exactly what the template renders.
    rendered = tok.apply_chat_template(
        [
            {"role": "system", "content": test_model.cfg.llm.system_prompt},
            {"role": "user", "content": "Is it hard?"},
            {"role": "assistant", "content": "Hard"},
            {"role": "user", "content": "Rough?"},
            {"role": "assistant", "content": "Smooth"},
        ],
        tokenize=False,
    )
    assert head + "".join(t for t, _ in texts) == rendered


def test_generation_prompt_ends_a_question_without_answer(test_model):
    chat = _chat(test_model, [("Describe it.", None)])
    assert [t for _, t in chat.segments] == [False]
    assert test_model.tokenizer.decode(chat.segments[-1][0]).endswith("<|im_start|>assistant\n")
    with pytest.raises(ValueError, match="last turn"):
        _chat(test_model, [("a", None), ("b", "c")])


def test_build_inputs_shapes_and_label_alignment(test_model):
    m = test_model
    x = torch.randn(2, 3, 32, 32)
    prefix, pmask = m.prefix(Encoded(m.encode_vision(x), m.encode_tactile(x)))
    n_q = m.cfg.qformer_vision.num_queries
    assert prefix.shape == (2, 2 * n_q, m.llm.config.hidden_size)
    chats = [_chat(m, [("Is it hard?", "Hard")]), _chat(m, [("Rough?", "Textured"), ("Hard?", "Soft")])]
    embeds, attn, labels = build_inputs(prefix, pmask, chats, m.llm.get_input_embeddings())
    longest = max(c.length for c in chats) + 2 * n_q
    assert embeds.shape == (2, longest, prefix.shape[2]) and attn.shape == labels.shape == (2, longest)
    for b, chat in enumerate(chats):
        h = len(chat.head)
        # The prefix sits right after the head, unchanged, and is never a target.
        assert torch.equal(embeds[b, h : h + 2 * n_q], prefix[b])
        assert (labels[b, : h + 2 * n_q] == IGNORE_INDEX).all()
        # Targets are exactly the answer tokens, at their own positions.
        ids = [i for seg, _ in chat.segments for i in seg]
        want = [i for seg, t in chat.segments for i in (seg if t else [IGNORE_INDEX] * len(seg))]
        rest = labels[b, h + 2 * n_q : h + 2 * n_q + len(ids)].tolist()
        assert rest == want
        tok_embeds = m.llm.get_input_embeddings()(torch.tensor(ids))
        assert torch.allclose(embeds[b, h + 2 * n_q : h + 2 * n_q + len(ids)], tok_embeds)
    # Right padding: the shorter sample's tail is masked and ignored.
    short = chats[0].length + 2 * n_q
    assert (attn[0, short:] == 0).all() and (labels[0, short:] == IGNORE_INDEX).all()
    decoded = m.tokenizer.decode([t for t in labels[0].tolist() if t != IGNORE_INDEX])
    assert decoded.startswith("Hard<|im_end|>")


def test_left_padding_for_generation(test_model):
    m = test_model
    x = torch.randn(2, 3, 32, 32)
    prefix, pmask = m.prefix(Encoded(m.encode_vision(x), m.encode_tactile(x)))
    chats = [_chat(m, [("Hard?", None)]), _chat(m, [("Is this object hard or soft, please?", None)])]
    _, attn, _ = build_inputs(prefix, pmask, chats, m.llm.get_input_embeddings(), padding_side="left")
    assert attn[0, 0] == 0 and attn[0, -1] == 1 and attn[1].all()


def test_an_absent_modality_is_masked_out_of_the_prefix(test_model):
    m = test_model
    x = torch.randn(3, 3, 32, 32)
    n_q = m.cfg.qformer_vision.num_queries
    prefix, pmask = m.prefix(Encoded(None, m.encode_tactile(x)))
    assert (pmask[:, :n_q] == 0).all() and (pmask[:, n_q:] == 1).all()
    assert (prefix[:, :n_q] == 0).all()
    # Per-sample absence (modality dropout) zeroes and masks only that sample's block.
    enc = Encoded(m.encode_vision(x), m.encode_tactile(x))
    has_v = torch.tensor([True, False, True])
    has_t = torch.tensor([True, True, False])
    prefix, pmask = m.prefix_with_presence(enc, has_v, has_t)
    assert pmask[1, :n_q].sum() == 0 and pmask[1, n_q:].all()
    assert pmask[2, n_q:].sum() == 0 and pmask[2, :n_q].all()
    assert (prefix[1, :n_q] == 0).all() and (prefix[2, n_q:] == 0).all()


def test_query_and_shared_embedding_shapes(test_model):
    m = test_model
    x = torch.randn(2, 3, 32, 32)
    q = m.encode_vision(x)
    assert q.shape == (2, m.cfg.qformer_vision.num_queries, m.cfg.qformer_vision.hidden_size)
    z = m.shared_embedding(q, "vision")
    assert z.shape == (2, m.cfg.embed_dim)
    assert torch.allclose(z.norm(dim=-1), torch.ones(2), atol=1e-5)


@pytest.mark.parametrize("absent", ["vision", "tactile"])
def test_training_reads_a_one_modality_pair_as_the_engine_does(test_model, absent):
    """Training keeps an absent modality's block as masked zeros (batches stay rectangular);
    the engine leaves the block out. With packed positions the two are the same computation:
    the LLM's logits over the chat text agree."""
    from vitatouch.model import packed_positions

    m = test_model
    torch.manual_seed(0)
    x = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        q_v, q_t = m.encode_vision(x), m.encode_tactile(x)
    enc = Encoded(None if absent == "vision" else q_v, None if absent == "tactile" else q_t)
    prefix, pmask = m.prefix(enc)
    chat = _chat(m, [("Is it hard?", "Hard")])
    embeds, attn, _ = build_inputs(prefix, pmask, [chat], m.llm.get_input_embeddings())
    with torch.no_grad():
        masked = m.llm(inputs_embeds=embeds, attention_mask=attn, position_ids=packed_positions(attn)).logits
        keep = attn[0].bool()
        packed = m.llm(inputs_embeds=embeds[:, keep]).logits
    n_text = int(keep.sum()) - len(chat.head) - int(pmask.sum())
    assert torch.allclose(masked[0, keep][-n_text:], packed[0, -n_text:], atol=1e-4)


def test_a_huge_tactile_frame_is_reduced_before_it_is_read(test_model):
    """A 27-megapixel upload is read at 1280 px on its long side (the encoder reads 224 px;
    the difference at full size cost seconds and gigabytes); a sensor-sized frame is read as is."""
    import numpy as np

    from vitatouch.model import MAX_TACTILE_SIDE
    from vitatouch.tactile.difference import difference_image

    rng = np.random.default_rng(0)
    big = rng.integers(0, 255, (4500, 6000, 3), dtype=np.uint8)
    out = test_model.tactile_input(big, rng.integers(0, 255, (4500, 6000, 3), dtype=np.uint8))
    assert out.shape == (960, MAX_TACTILE_SIDE, 3) and out.dtype == np.uint8
    frame = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    assert np.array_equal(test_model.tactile_input(frame), difference_image(frame))
