import math

import numpy as np
import torch

from vitatouch.losses import infonce, matching_loss, same_matrix, sample_hard_negatives


def test_same_matrix_marks_shared_keys():
    same = same_matrix(["Hard", "Soft", "Hard"])
    assert same.tolist() == [[True, False, True], [False, True, False], [True, False, True]]


def test_infonce_is_low_for_aligned_and_high_for_shuffled_pairs():
    torch.manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(8, 16), dim=-1)
    assert infonce(a, a, 20.0) < 0.1
    assert infonce(a, a.roll(1, dims=0), 20.0) > 2.0


def test_infonce_masks_true_matches_out_of_the_denominator():
    # Two items with the same answer and identical text embeddings: without the mask the loss
    # cannot go below log 2, with it the duplicate is no negative.
    t = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), dim=-1)
    z = t.clone()
    unmasked = infonce(z, t, 50.0)
    masked = infonce(z, t, 50.0, same_matrix(["Hard", "Hard", "Soft"]))
    assert unmasked > math.log(2) * 2 / 3 - 1e-3
    assert masked < 1e-3


def test_hard_negatives_never_pick_a_true_match():
    torch.manual_seed(0)
    keys = ["Hard", "Soft", "Hard", "Soft", "Hard"]
    same = same_matrix(keys)
    sim = torch.randn(5, 5)
    gen = torch.Generator().manual_seed(0)
    for _ in range(50):
        picks = sample_hard_negatives(sim, same, gen)
        for i, j in enumerate(picks.tolist()):
            assert keys[i] != keys[j]
    # All matches: nothing to sample.
    assert (sample_hard_negatives(sim[:2, :2], torch.ones(2, 2, dtype=torch.bool), gen) == -1).all()


def test_hard_negatives_follow_similarity():
    same = torch.eye(3, dtype=torch.bool)
    sim = torch.tensor([[0.0, 10.0, -10.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    gen = torch.Generator().manual_seed(1)
    picks = [int(sample_hard_negatives(sim, same, gen)[0]) for _ in range(30)]
    assert picks.count(1) >= 28


def test_matching_loss_is_bce():
    logits = torch.tensor([10.0, -10.0])
    assert matching_loss(logits, torch.tensor([1, 0])) < 1e-3
    assert matching_loss(logits, torch.tensor([0, 1])) > 5


def test_stage1_draws_hard_negatives_at_the_contrastive_temperature(test_model, tiny_data, monkeypatch):
    """BLIP-2 samples matching negatives from softmax(similarity / temperature): the sampler
    must see the cosines times the learnt scale, not the bare cosines (whose softmax over
    [-1, 1] is nearly uniform)."""
    import random

    from vitatouch import train
    from vitatouch.data import load_pairs

    pairs = load_pairs(tiny_data, splits=("train",))
    data = train.TrainData(test_model, pairs, [], progress=False)
    seen = []
    real = train.sample_hard_negatives

    def spy(sim, same, gen):
        seen.append(sim)
        return real(sim, same, gen)

    monkeypatch.setattr(train, "sample_hard_negatives", spy)
    with torch.no_grad():
        test_model.logit_scale.fill_(float(np.log(50.0)))
    batch = random.Random(0).sample([p for p in pairs if "hardness" in p.questions], 6)
    train.stage1_losses(test_model, data, batch, "hardness", torch.Generator().manual_seed(0))
    assert seen
    for sim in seen:
        assert not sim.requires_grad and sim.abs().max() <= 50.0 + 1e-4
        assert sim.abs().max() > 1.0  # scaled: bare cosines never leave [-1, 1]
