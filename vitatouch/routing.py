"""Which task a question asks about, by meaning: the question's sentence embedding against each
task's own phrasings.

The embedding is all-MiniLM-L6-v2's (mean-pooled and normalised, as sentence-transformers
computes it), the text encoder the model already holds. Each task's anchors are its training
paraphrases (:data:`vitatouch.prompts.TRAIN_INSTRUCTIONS`) and the everyday phrasings below; a
question's score for a task is its best cosine to the task's anchors, plus a small prior where
the task's keywords appear. A question nearest the off-task anchors, or near none, is answered in
free text; one nearest the sorting anchors is a defect question answered with the sorter's
decision. Where the two best tasks are close, the answer says how it read the question.

The held-out paraphrases and the colloquial set under ``tests/data/routing/`` are never anchors:
they are what the routing is measured on (``vitatouch eval``, the tests).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch

from vitatouch.encoders import sentence_embeddings
from vitatouch.prompts import TASK_KEYWORDS, TASKS, TRAIN_INSTRUCTIONS

#: Everyday phrasings of each task (anchors beside the training paraphrases).
ROUTING_EXAMPLES: dict[str, tuple[str, ...]] = {
    "hardness": (
        "Does it squash when I squeeze it?",
        "Is it stiff?",
        "Is this soft like foam or hard like steel?",
        "Does it deform under my finger?",
        "How firm is it?",
        "Is it flexible or rigid?",
        "Does the surface push in when pressed?",
        "Is it a soft material?",
        "Would it give under load?",
        "Is it rubbery?",
        # Scratch resistance is hardness (issue 54, 5: "would it scratch easily?" went to the
        # defect classifier on the word "scratch"); a scratch on the part is a defect.
        "Would it scratch easily?",
        "Is the material scratch resistant?",
        "Would a fingernail leave a mark in it?",
    ),
    "roughness": (
        "Is the surface smooth?",
        "Does it feel rough?",
        "How fine is the finish?",
        "Is the face textured or polished?",
        "Is it grainy to the touch?",
        "Does it feel like sandpaper or like glass?",
        "Is it scratchy to run a finger over?",
        "Is the surface even or uneven?",
        "How coarse is the surface?",
        "Is the finish matte and rough or mirror smooth?",
    ),
    "material": (
        "What material is this?",
        "What is it made from?",
        "Is it metal, plastic, wood or glass?",
        "Identify the material.",
        "What is this object made of?",
        "Is this rubber or foam?",
        "Describe the material.",
        "What sort of material is the part?",
        "Could it be aluminium or steel?",
        "Name the material of the sample.",
    ),
    "defect": (
        "Is there anything wrong with the part?",
        "Any damage?",
        "Are there scratches or dents?",
        "Is it cracked?",
        "Do you find any flaws?",
        "Is the part in good condition?",
        "Is there a burr on the edge?",
        "Any pits or holes in the surface?",
        "Is the surface damaged anywhere?",
        "Is this part defective?",
    ),
}

#: Sorting decisions: defect questions answered with what the sorter does with the part.
SORT_EXAMPLES: tuple[str, ...] = (
    "Does it pass inspection?",
    "Should I reject this part?",
    "Accept or reject?",
    "Can it be shipped?",
    "Is it good enough to use?",
    "Does it go in the reject bin?",
    "Should this part be scrapped?",
    "Is it OK to send on?",
    "Good part or bad part?",
    "Keep or discard?",
)

#: Questions about something else: answered in free text, never forced into a closed set.
OTHER_EXAMPLES: tuple[str, ...] = (
    "Hello",
    "What is your name?",
    "How are you today?",
    "What day is it?",
    "Thank you",
    "Can you help me?",
    "What can you do?",
    "Where is the coffee machine?",
    "Write a poem.",
    "How do I log out?",
)

#: Word stems an inspector uses for each task (a question's words starting with one): a prior
#: beside the meaning, where MiniLM's sentence embedding of a short question is vague.
ROUTING_KEYWORDS: dict[str, tuple[str, ...]] = {
    "hardness": (
        *TASK_KEYWORDS["hardness"],
        # How easily it scratches is hardness (the word "scratch" is the defect's too).
        "easily",
        "resist",
        "coin",
        "fingernail",
        "squish",
        "squash",
        "squeez",
        "compress",
        "give",
        "gives",
        "yield",
        "bend",
        "flex",
        "pliab",
        "pliant",
        "spong",
        "spring",
        "elastic",
        "rigid",
        "mushy",
        "rubbery",
        "deform",
        "cushion",
        "tough",
        "resilien",
        "push in",
        "sink into",
    ),
    "roughness": (
        *TASK_KEYWORDS["roughness"],
        "bump",
        "grain",
        "grit",
        "coarse",
        "polish",
        "slick",
        "sleek",
        "silky",
        "gloss",
        "ridge",
        "ribbed",
        "lump",
        "knurl",
        "uneven",
        "even",
        "sandpaper",
        "fine",
        "flat",
        "catch",
        "scratchy",
    ),
    "material": (
        *TASK_KEYWORDS["material"],
        "made from",
        "made out",
        "built from",
        "composition",
        "substance",
        "stuff",
        "metal",
        "plastic",
        "wood",
        "glass",
        "ceramic",
        "fabric",
        "leather",
        "alumin",
        "steel",
        "iron",
        "cork",
        "polymer",
        "cardboard",
        "paper",
        "foam",
        "stone",
    ),
    "defect": (
        *TASK_KEYWORDS["defect"],
        "chip",
        "nick",
        "gouge",
        "scuff",
        "marred",
        "mark",
        "imperfect",
        "fault",
        "broken",
        "intact",
        "wrong",
        "blemish",
    ),
}
SORT_KEYWORDS = (
    "ok",
    "okay",
    "pass",
    "fail",
    "reject",
    "ship",
    "scrap",
    "accept",
    "approve",
    "discard",
    "keep",
    "send",
)

#: MiniLM layers the router reads a question with. Chosen on the tuning set (dev.jsonl: 45 of 47
#: right with the first layer, 44 with two, 44 with all six); on the held-out paraphrases (all
#: right) and the colloquial set (44 of 46) the first layer reads as all six do, in about a
#: sixth of the time (docs/routing.md).
READER_LAYERS = 1
KEYWORD_PRIOR = 0.15  # added to a task's score when one of its keyword stems is in the question
FLOOR = 0.30  # below this best similarity the question is read as about something else
MARGIN = 0.06  # below this gap between the two best tasks the answer says how it was read
CACHE = 512  # routed questions kept (the quick-question buttons ask the same ones)


@dataclass(frozen=True)
class Routing:
    """How a question was read: the task, whether it asks for the sorter's decision
    (``intent`` "sort"), the best similarity, the gap to the next task, and ``sure`` (the gap is
    at least :data:`MARGIN`; an unsure reading is said with the answer)."""

    task: str
    similarity: float
    margin: float
    sure: bool
    intent: str = "ask"
    runner_up: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["similarity"], d["margin"] = round(self.similarity, 3), round(self.margin, 3)
        return d


def keyword_hits(question: str, tasks: Sequence[str] = TASKS) -> set[str]:
    """The tasks (and "sort") whose keyword stems the question uses."""
    text = question.lower()
    lexicon = {**{t: ROUTING_KEYWORDS[t] for t in tasks if t in ROUTING_KEYWORDS}, "sort": SORT_KEYWORDS}
    return {t for t, words in lexicon.items() if any(re.search(rf"\b{re.escape(k)}", text) for k in words)}


def first_layers(encoder, layers: int):
    """A BERT-style ``encoder`` that runs only its embeddings and first ``layers`` layers, sharing
    their weights (no copy): the model keeps its own full encoder."""
    import copy

    stack = list(encoder.encoder.layer)
    if layers >= len(stack):
        return encoder
    short = copy.copy(encoder)
    short._modules = dict(encoder._modules)
    inner = copy.copy(encoder.encoder)
    inner._modules = dict(encoder.encoder._modules)
    inner._modules["layer"] = torch.nn.ModuleList(stack[:layers])
    short._modules["encoder"] = inner
    return short


class Router:
    """Routes questions by meaning with a MiniLM ``encoder`` (a BERT model) and its
    ``tokenizer``, read with its first ``layers`` layers (:data:`READER_LAYERS`); the anchors
    are embedded once, the same way."""

    def __init__(self, tokenizer, encoder, *, layers: int = READER_LAYERS) -> None:
        self.tokenizer, self.encoder = tokenizer, first_layers(encoder, layers)
        anchors: list[tuple[str, str]] = []
        for task in TASKS:
            anchors += [(task, q) for q in (*TRAIN_INSTRUCTIONS[task], *ROUTING_EXAMPLES[task])]
        anchors += [("sort", q) for q in SORT_EXAMPLES] + [("other", q) for q in OTHER_EXAMPLES]
        self.labels = [lab for lab, _ in anchors]
        self.anchors = self.embed([q for _, q in anchors])
        self._cache: OrderedDict[tuple, Routing] = OrderedDict()

    def embed(self, texts: Sequence[str]) -> torch.Tensor:
        return sentence_embeddings(self.tokenizer, self.encoder, texts, max_length=64)

    def route(self, question: str, tasks: Sequence[str] = TASKS, *, cached: bool = True) -> Routing:
        """The task of ``tasks`` the question asks about ("other": none of them); ``cached``:
        a question routed before is answered from memory."""
        key = (question, tuple(tasks))
        if cached and key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        sims = self.anchors @ self.embed([question])[0]
        allowed = [*tasks, "other", *(["sort"] if "defect" in tasks else [])]
        hits = keyword_hits(question, tasks)
        best: dict[str, float] = {}
        for label, s in zip(self.labels, sims.tolist(), strict=True):
            if label in allowed:
                best[label] = max(best.get(label, -1.0), s + (KEYWORD_PRIOR if label in hits else 0.0))
        ranked = sorted(best.items(), key=lambda kv: -kv[1])
        top, sim = ranked[0]
        # The gap is to the best other task: a sorting question and a defect question are one.
        same = {"sort", "defect"} if top in ("sort", "defect") else {top}
        second, sim2 = next(((lab, s) for lab, s in ranked if lab not in same), ("other", -1.0))
        if top == "sort":
            routing = Routing("defect", sim, sim - sim2, sim - sim2 >= MARGIN, "sort", second)
        elif top == "other" or sim < FLOOR:
            routing = Routing("other", sim, sim - sim2, True, "ask", second)
        else:
            routing = Routing(top, sim, sim - sim2, sim - sim2 >= MARGIN, "ask", second)
        self._cache[key] = routing
        while len(self._cache) > CACHE:
            self._cache.popitem(last=False)
        return routing


def reading_words(routing: Routing | dict | None) -> str | None:
    """ "Reading this as a hardness question" where the router was unsure, else None."""
    if routing is None:
        return None
    r = routing if isinstance(routing, dict) else routing.to_dict()
    if r.get("sure", True) or r.get("task") == "other":
        return None
    what = "a sorting" if r.get("intent") == "sort" else f"a {r['task']}"
    return f"Reading this as {what} question"
