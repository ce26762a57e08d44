"""Reports of evaluation results: Markdown tables, JSON, and the per-length plot.

``results`` everywhere is ``{method: protocol.evaluate_method(...)}``; a *run* is the dict
``protocol.run_evaluation`` and ``protocol.evaluate_checkpoints`` return
(``{"clips", "protocol", "results", "markdown"}``).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from keydance.errors import atomic_write

_FORMATS = {"LRP": ("LRP (cm)", "{:.2f}"), "AVF": ("AVF", "{:.2f}"), "ART": ("ART", "{:.2f}"),
            "mpjpe": ("Mean joint error (cm)", "{:.2f}"), "foot_skate": ("Foot skating (cm/frame)", "{:.3f}"),
            "foot_skate_gt": ("Foot skating of the ground truth (cm/frame)", "{:.3f}"),
            "bone_error": ("Bone-length error (cm)", "{:.3f}"),
            "key_error": ("Keyframe k2 error (cm)", "{:.2f}"),
            "g_v": ("g_v (cm/frame)", "{:.3f}"), "g_r": ("g_r (cm)", "{:.2f}")}
DEFAULT_TABLES = ("LRP", "AVF", "ART", "mpjpe", "foot_skate", "bone_error", "key_error")

#: What ``save_report_folder`` writes into its folder.
JSON_NAME, MARKDOWN_NAME, PLOT_NAME = "results.json", "results.md", "lrp.png"


def format_markdown(results: Mapping[str, Mapping], metrics: Sequence[str] = DEFAULT_TABLES) -> str:
    """One Markdown table per metric, rows = methods, columns = lengths and avg (the paper's
    layout)."""
    if not results:
        return ""
    lengths = list(next(iter(results.values()))["lengths"])
    blocks = []
    for metric in metrics:
        title, fmt = _FORMATS.get(metric, (metric, "{:.3f}"))
        lines = [f"| {title} | " + " | ".join(str(n) for n in lengths) + " | avg |",
                 "| --- |" + " --- |" * (len(lengths) + 1)]
        for name, res in results.items():
            cells = [res["lengths"][n][metric] for n in lengths] + [res["average"][metric]]
            text = ["-" if math.isnan(v) else fmt.format(v) for v in cells]
            lines.append(f"| {name} | " + " | ".join(text) + " |")
        blocks.append("\n".join(lines))
    counts = next(iter(results.values()))["lengths"]
    blocks.append("Transitions per length: " + ", ".join(f"N={n}: {counts[n]['count']}" for n in lengths))
    return "\n\n".join(blocks) + "\n"


def _plain(x):
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if math.isnan(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def to_json(results: Mapping, **extra) -> str:
    """JSON text of results (NaN as null), with any extra top-level fields (clips, protocol)."""
    return json.dumps(_plain({**extra, "results": results}), indent=2) + "\n"


def plot_lengths(results: Mapping[str, Mapping], lengths: Sequence[int], path: str | os.PathLike) -> None:
    """LRP, AVF and ART against the transition length N, one line per method, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for name, res in results.items():
        per = res["lengths"]
        for ax, key in zip(axes, ("LRP", "AVF", "ART")):
            ax.plot(list(lengths), [per[N][key] if N in per else float("nan") for N in lengths], "o-", label=name)
            ax.set_title(key)
            ax.set_xlabel("transition length N (frames)")
    axes[0].set_ylabel("cm")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_report(run: Mapping, json_path: str | os.PathLike | None = None,
                markdown_path: str | os.PathLike | None = None, plot_path: str | os.PathLike | None = None) -> None:
    """Write a run's JSON (results with its clips and protocol), Markdown and plot, each where a
    path is given."""
    if json_path is not None:
        with atomic_write(Path(json_path), "w") as fh:
            fh.write(to_json(run["results"], clips=run["clips"], protocol=run["protocol"]))
    if markdown_path is not None:
        with atomic_write(Path(markdown_path), "w") as fh:
            fh.write(run["markdown"])
    if plot_path is not None:
        plot_lengths(run["results"], run["protocol"]["lengths"], plot_path)


def save_report_folder(run: Mapping, folder: str | os.PathLike) -> Path:
    """``save_report`` into ``folder`` (made if missing) as results.json, results.md, lrp.png."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    save_report(run, folder / JSON_NAME, folder / MARKDOWN_NAME, folder / PLOT_NAME)
    return folder
