"""Instructions and answers for the four tasks, in one place for data, training and chat.

Each task has training paraphrases and held-out paraphrases; evaluation splits use only the
held-out ones, so a model is judged on phrasing it never saw (the paper's protocol). Answers use
the controlled vocabulary: the closed-set label, or five comma-separated descriptors.
"""

from __future__ import annotations

TASKS = ("hardness", "roughness", "material", "defect")

TRAIN_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "hardness": (
        "Is this object hard or soft?",
        "Judging by the touch and the image, is the material hard or soft?",
        "Classify the hardness of this part: Hard or Soft.",
        "How hard is this object? Answer Hard or Soft.",
        "Would you call this surface hard or soft to the touch?",
        "Hardness of the inspected part (Hard/Soft)?",
    ),
    "roughness": (
        "Is the surface smooth, textured or rough?",
        "Classify the surface roughness: Smooth, Textured or Rough.",
        "How rough is this part's surface?",
        "Describe the roughness of the contact surface in one word: Smooth, Textured or Rough.",
        "What is the surface finish like: smooth, textured or rough?",
        "Roughness class of this object (Smooth/Textured/Rough)?",
    ),
    "material": (
        "Describe the material and surface properties of this object in five words.",
        "List five descriptors of this material's look and feel.",
        "What does this material feel and look like? Give five adjectives.",
        "Give five words describing the material of the part.",
        "Characterise this surface with five property words.",
        "Which five attributes best describe this object's material?",
    ),
    "defect": (
        "Does this part have a defect? If so, which one and where?",
        "Inspect the part: is it normal or defective?",
        "Report any surface defect you detect.",
        "What defect, if any, does this part show?",
        "Classify the condition of this part.",
        "Is there a scratch, dent, crack, burr or pit on this part?",
    ),
}

HELD_OUT_INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "hardness": (
        "Tell me whether this item feels firm or yielding: Hard or Soft?",
        "From what you see and feel, what is the hardness category?",
        "Hard or soft: which describes this component?",
    ),
    "roughness": (
        "Rate the surface texture of this item as Smooth, Textured or Rough.",
        "Which roughness class fits the touched surface?",
        "Smooth, textured or rough: what is this surface?",
    ),
    "material": (
        "Summarise the material's properties using five descriptive words.",
        "Name five qualities of this object's material.",
        "In five words, how would you describe what this is made of?",
    ),
    "defect": (
        "Check this component for flaws and name any you find.",
        "Is the component acceptable, or does it have a defect?",
        "What is the defect status of this item?",
    ),
}

#: Words that route a free question to a task in chat (first match wins, in TASKS order).
TASK_KEYWORDS: dict[str, tuple[str, ...]] = {
    "hardness": ("hard", "soft", "firm", "stiff", "compliant"),
    "roughness": ("rough", "smooth", "texture", "finish"),
    "material": (
        "material",
        "made of",
        "describe",
        "descriptor",
        "adjective",
        "feel and look",
        "characteri",
        "property words",
    ),
    "defect": (
        "defect",
        "flaw",
        "scratch",
        "dent",
        "crack",
        "burr",
        "pit",
        "damage",
        "normal",
        "acceptable",
        "condition",
    ),
}


def instructions(task: str, *, held_out: bool) -> tuple[str, ...]:
    """The paraphrases of a task, training or held-out."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
    return (HELD_OUT_INSTRUCTIONS if held_out else TRAIN_INSTRUCTIONS)[task]


def descriptor_answer(descriptors: tuple[str, ...] | list[str]) -> str:
    """The material task's answer: descriptors joined as annotators write them."""
    return ", ".join(descriptors)
