"""Precision and success plots in the OTB style (one curve per tracker, score in the legend)."""

from __future__ import annotations

from pathlib import Path

from .metrics import PRECISION_THRESHOLDS, SUCCESS_THRESHOLDS
from .runner import ALL_SEQUENCES, TrackerSummary

_LINE_STYLES = ("-", "--", "-.", ":")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display; must precede the pyplot import
    import matplotlib.pyplot as plt

    return plt


def plot_group(summaries: list[TrackerSummary], group: str, kind: str, path: str | Path) -> Path:
    """Draw one plot: ``kind`` is "precision" (legend: DP@20) or "success" (legend: AUC)."""
    if kind not in ("precision", "success"):
        raise ValueError(f"unknown plot kind {kind!r}")
    plt = _pyplot()
    members = [s for s in summaries if group in s.groups]
    score = (lambda s: s.groups[group].dp) if kind == "precision" else (lambda s: s.groups[group].auc)
    members.sort(key=score, reverse=True)  # best first, as the OTB toolkit orders its legend

    figure, axes = plt.subplots(figsize=(6.4, 4.8), dpi=100)
    for index, summary in enumerate(members):
        scores = summary.groups[group]
        x, y = (
            (PRECISION_THRESHOLDS, scores.precision)
            if kind == "precision"
            else (SUCCESS_THRESHOLDS, scores.success)
        )
        style = _LINE_STYLES[(index // 10) % len(_LINE_STYLES)]
        axes.plot(x, y, style, linewidth=2, label=f"{summary.name} [{score(summary):.3f}]")

    count = members[0].groups[group].sequences if members else 0
    label = "all sequences" if group == ALL_SEQUENCES else group
    title = "Precision plots of OPE" if kind == "precision" else "Success plots of OPE"
    axes.set_title(f"{title} - {label} ({count})")
    if kind == "precision":
        axes.set_xlabel("Location error threshold (px)")
        axes.set_ylabel("Precision")
        axes.set_xlim(0, 50)
        axes.legend(loc="lower right")
    else:
        axes.set_xlabel("Overlap threshold")
        axes.set_ylabel("Success rate")
        axes.set_xlim(0, 1)
        axes.legend(loc="lower left")
    axes.set_ylim(0, 1)
    axes.grid(True, alpha=0.3)
    figure.tight_layout()

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)
    return path


def plot_all(summaries: list[TrackerSummary], out_dir: str | Path) -> list[Path]:
    """Overall and per-attribute precision and success plots as ``<out_dir>/<kind>_<group>.png``."""
    groups = [ALL_SEQUENCES] + sorted({g for s in summaries for g in s.groups} - {ALL_SEQUENCES})
    paths = []
    for group in groups:
        for kind in ("precision", "success"):
            paths.append(plot_group(summaries, group, kind, Path(out_dir) / f"{kind}_{group}.png"))
    return paths
