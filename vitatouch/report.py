"""The evaluation as a reader sees it: the Markdown table beside the paper's rows, the reliability
and confusion plots."""

from __future__ import annotations

from pathlib import Path


def plot_reliability(metrics: dict, path: Path, title: str) -> None:
    """Each closed-set task's reliability diagram (the share right per confidence bin, with its
    number of answers; the dots at each bin's mean confidence) with its expected calibration
    error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [k[: -len("_reliability")] for k in metrics if k.endswith("_reliability")]
    if not tasks:
        return
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        bins = metrics[f"{task}_reliability"]
        total = sum(b["n"] for b in bins) or 1
        ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1)
        centres = [(b["lo"] + b["hi"]) / 2 for b in bins]
        ax.bar(centres, [b["accuracy"] for b in bins], width=0.09, color="tab:blue", alpha=0.6)
        for x, b in zip(centres, bins, strict=True):  # how many answers each bar is
            ax.text(x, min(0.97, b["accuracy"] + 0.02), str(b["n"]), ha="center", fontsize=7)
        ax.plot([b["confidence"] for b in bins], [b["accuracy"] for b in bins], "o-", color="tab:orange")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("confidence")
        ax.set_ylabel("accuracy")
        noise = metrics.get(f"{task}_ece_noise", {}).get("median")
        by_chance = f", by chance {noise:.3f}" if noise is not None else ""
        ece = metrics.get(f"{task}_ece", float("nan"))
        ax.set_title(f"{task} (n={total})\nECE {ece:.3f}{by_chance}", fontsize=10)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


PAPER = {
    "full": {
        "hardness_accuracy": 0.8889,
        "roughness_accuracy": 0.7513,
        "descriptor_recall": 0.5481,
        "mean_task_score": 0.7295,
        "semantic_similarity": 0.9009,
    },
    "vision only": {
        "hardness_accuracy": 0.7381,
        "roughness_accuracy": 0.6111,
        "descriptor_recall": 0.3228,
        "mean_task_score": 0.5573,
    },
    "touch only": {
        "hardness_accuracy": 0.6825,
        "roughness_accuracy": 0.5820,
        "descriptor_recall": 0.0840,
        "mean_task_score": 0.4495,
    },
    "without stage 1": {
        "hardness_accuracy": 0.8480,
        "roughness_accuracy": 0.7250,
        "descriptor_recall": 0.1746,
        "mean_task_score": 0.5825,
    },
}


def markdown_table(variants: dict[str, dict]) -> str:
    cols = [
        ("hardness_accuracy", "Hardness acc."),
        ("roughness_accuracy", "Roughness acc."),
        ("descriptor_recall", "Descriptor recall"),
        ("semantic_similarity", "Semantic sim."),
        ("defect_accuracy", "Defect acc."),
        ("mean_task_score", "Mean task score"),
        ("hardness_ece", "Hardness ECE"),
        ("roughness_ece", "Roughness ECE"),
    ]
    present = [c for c in cols if any(c[0] in v for v in variants.values())]
    lines = [
        "| Variant | " + " | ".join(n for _, n in present) + " | Paper mean |",
        "|---|" + "---|" * (len(present) + 1),
    ]
    for name, m in variants.items():
        cells = []
        for key, _ in present:
            v = m.get(key)
            cells.append(
                "-"
                if v is None
                else (
                    f"{v:.3f}" if key == "semantic_similarity" or key.endswith("_ece") else f"{100 * v:.2f}%"
                )
            )
        paper = PAPER.get(name, {}).get("mean_task_score")
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {'-' if paper is None else f'{100 * paper:.2f}%'} |"
        )
    return "\n".join(lines) + "\n"


def plot_confusions(metrics: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mats = [(k[: -len("_confusion")], v) for k, v in metrics.items() if k.endswith("_confusion")]
    if not mats:
        return
    fig, axes = plt.subplots(1, len(mats), figsize=(4.2 * len(mats), 4), squeeze=False)
    for ax, (task, conf) in zip(axes[0], mats, strict=True):
        m = conf["matrix"]
        ax.imshow(m, cmap="Blues")
        ax.set_xticks(range(len(conf["classes"])), conf["classes"], rotation=45, ha="right")
        ax.set_yticks(range(len(conf["classes"])), conf["classes"])
        for i, row in enumerate(m):
            for j, v in enumerate(row):
                ax.text(j, i, str(v), ha="center", va="center")
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(task)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
