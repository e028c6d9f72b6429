"""The run's records: a JSON report (machine, versions, every number) and a markdown summary."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

from .perturb import OFFSETS, format_offsets, offsets, result_name
from .runner import ALL_SEQUENCES, SequenceResult, TrackerSummary

REPORT_VERSION = 2  # 2: trackers' configs, sequences' datasets, jobs and timing_valid
CSRT = "cv-CSRT"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
_PACKAGES = (
    "numpy",
    "scipy",
    "numba",
    "opencv-contrib-python-headless",
    "onnxruntime",
    "matplotlib",
    "astabscf-tracking",
)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git_commit() -> str | None:
    repo = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


def machine_info(threads: int) -> dict:
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for package in _PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    try:
        import cv2

        versions["cv2"] = cv2.__version__
        cv2_threads = cv2.getNumThreads()
    except ImportError:
        cv2_threads = None
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "threads": threads,
        "thread_environment": {name: os.environ.get(name) for name in THREAD_VARIABLES},
        "cv2_num_threads": cv2_threads,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "versions": versions,
        "git_commit": _git_commit(),
    }


BIG_SPREAD = 0.10  # a sequence whose passes' AUCs differ by more than this is counted as fragile


def _run_record(result: SequenceResult, dataset: str | None) -> dict:
    """One tracker on one sequence. With several passes the scores and curves are the passes'
    mean, time and state counts their sum (``frames`` stays the sequence's length), and
    ``passes`` lists each pass's own numbers."""
    record = {
        "dataset": dataset,
        **result.scores.to_dict(with_curves=True),
        "frames": result.frames,
        "seconds": result.seconds,
        "fps": result.fps,
        "cpu_seconds": result.cpu_seconds,
        "cpu_fps": result.cpu_fps,
        **result.stats,
    }
    if len(result.passes) > 1:
        record["auc_spread"] = result.auc_spread
        record["passes"] = [
            {
                "pass": run.pass_index,
                "offset": list(OFFSETS[run.pass_index]),
                "result_file": result_name(run.sequence, run.pass_index),
                "auc": run.scores.auc,
                "dp": run.scores.dp,
                "op": run.scores.op,
                "seconds": run.seconds,
                "fps": run.fps,
                "cpu_seconds": run.cpu_seconds,
                "cpu_fps": run.cpu_fps,
            }
            for run in result.passes
        ]
    return record


def spread(results: list[SequenceResult]) -> dict:
    """How much the start decided, over one tracker's sequences: the mean (and the largest) of
    each sequence's max − min AUC across its passes, and how many exceed :data:`BIG_SPREAD`."""
    largest = max(results, key=lambda r: r.auc_spread)
    return {
        "auc_spread_mean": sum(r.auc_spread for r in results) / len(results),
        "auc_spread_max": largest.auc_spread,
        "auc_spread_max_sequence": largest.sequence,
        "sequences_spread_over_10": sum(1 for r in results if r.auc_spread > BIG_SPREAD),
    }


def build_report(
    summaries: list[TrackerSummary],
    runs: dict[str, list[SequenceResult]],
    *,
    trackers: dict[str, dict],
    datasets: dict[str, str | None],
    threads: int,
    jobs: int,
    command: list[str],
    sequences_dir: str,
    manifest: str | None,
    max_frames: int | None,
    started: datetime,
    load_average_start: list[float] | None,
    passes: int = 1,
) -> dict:
    """Everything about the run. ``trackers`` maps each tracker to its kind and effective config
    (:meth:`TrackerSpec.describe`), ``datasets`` each sequence to its manifest dataset. With
    ``jobs`` > 1 the trackers shared the cores with each other, so ``timing_valid`` is false.

    With ``passes`` > 1 (``--perturb``) the report gains ``perturb`` (the passes and their
    offsets), each tracker ``perturb_spread`` (:func:`spread`) and each sequence ``auc_spread``
    and ``passes``; with one pass it is exactly what it was before ``--perturb`` existed (a
    report without ``perturb`` is one unshifted pass)."""
    machine = machine_info(threads)
    machine["load_average_start"] = load_average_start
    perturbed = passes > 1
    return {
        "report_version": REPORT_VERSION,
        "started_utc": started.isoformat(),
        "finished_utc": datetime.now(UTC).isoformat(),
        "command": command,
        "sequences_dir": sequences_dir,
        "manifest": manifest,
        "max_frames": max_frames,
        "jobs": jobs,
        "timing_valid": jobs == 1,
        **({"perturb": perturb_record(passes)} if perturbed else {}),
        "protocol": "OTB one-pass evaluation (ALGORITHM.md §5): DP at 20 px, AUC = mean of 21 "
        "success values (IoU > t, t = 0:0.05:1), OP = success at 0.5, curves averaged over sequences; "
        "FPS = frames / wall clock inside init + update (decoding excluded; each tracker first makes "
        "one untimed 3-frame warm-up pass so one-off JIT/cache loading is not charged to a sequence)",
        "machine": machine,
        "trackers": {
            summary.name: {
                **trackers[summary.name],
                "overall": summary.groups[ALL_SEQUENCES].to_dict(),
                "fps_median": summary.fps_median,
                "fps_total": summary.fps_total,
                "cpu_fps_median": summary.cpu_fps_median,
                "cpu_fps_total": summary.cpu_fps_total,
                "frames": summary.frames,
                "seconds": summary.seconds,
                **({"perturb_spread": spread(runs[summary.name])} if perturbed else {}),
                "attributes": {
                    g: {
                        **s.to_dict(),
                        "fps_median": summary.group_fps[g][0],
                        "cpu_fps_median": summary.group_fps[g][1],
                    }
                    for g, s in summary.groups.items()
                    if g != ALL_SEQUENCES
                },
                "sequences": {
                    run.sequence: _run_record(run, datasets.get(run.sequence)) for run in runs[summary.name]
                },
            }
            for summary in summaries
        },
    }


def perturb_record(passes: int) -> dict:
    """report.json's ``perturb``: the passes, their offsets and what the numbers mean."""
    return {
        "passes": passes,
        "offsets": [list(offset) for offset in offsets(passes)],
        "start": "pass k starts from the first ground-truth box shifted by offsets[k] (x, y) in "
        "pixels, width and height unchanged; every pass is scored against the true ground truth",
        "scores": "a sequence's curves are the mean of its passes' curves (its AUC the mean of their "
        "AUCs); overall and per attribute the sequences are averaged as with one pass; seconds and "
        "state counts add up over the passes, FPS = every pass's frames / their seconds",
        "result_files": "<tracker>/<sequence>.txt is pass 0, <tracker>/<sequence>.pass<k>.txt pass k",
    }


def write_report(report: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, allow_nan=True) + "\n")
    return path


def _pct(value: float) -> str:
    return f"{100.0 * value:.1f}"


def _ratio(value: float, reference: float | None) -> str:
    if reference is None or reference <= 0:
        return "—"
    return f"{value / reference:.2f}×"


def summary_table(summaries: list[TrackerSummary]) -> str:
    """tracker | DP | AUC | OP | FPS | FPS ratio vs cv-CSRT, best AUC first (percentages).

    FPS is wall clock (the protocol's measure), as the median of per-sequence FPS and as all
    frames / all seconds; the last two columns repeat the ratio over process CPU time, which
    other jobs on the machine disturb far less.
    """
    csrt = next((s for s in summaries if s.name == CSRT), None)
    lines = [
        "| tracker | DP@20 | AUC | OP@0.5 | FPS (median of sequences) | FPS (all frames) "
        "| FPS ratio vs cv-CSRT (median / all) | CPU-time FPS (median / all) | CPU-time ratio vs cv-CSRT (median / all) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in sorted(summaries, key=lambda s: s.groups[ALL_SEQUENCES].auc, reverse=True):
        overall = s.groups[ALL_SEQUENCES]
        ratio = cpu_ratio = "—"
        if csrt:
            ratio = f"{_ratio(s.fps_median, csrt.fps_median)} / {_ratio(s.fps_total, csrt.fps_total)}"
            cpu_ratio = f"{_ratio(s.cpu_fps_median, csrt.cpu_fps_median)} / {_ratio(s.cpu_fps_total, csrt.cpu_fps_total)}"
        lines.append(
            f"| {s.name} | {_pct(overall.dp)} | {_pct(overall.auc)} | {_pct(overall.op)} | "
            f"{s.fps_median:.1f} | {s.fps_total:.1f} | {ratio} | "
            f"{s.cpu_fps_median:.1f} / {s.cpu_fps_total:.1f} | {cpu_ratio} |"
        )
    return "\n".join(lines)


def state_table(runs: dict[str, list[SequenceResult]]) -> str:
    """What each tracker's reported state meant, over every frame with a valid ground truth:
    how often `tracking` had the target (IoU >= 0.1), how often `lost` had really lost it, and
    how many of the frames without the target the tracker called uncertain or lost (every pass's
    frames, with ``--perturb``)."""
    lines = [
        "| tracker | frames tracking | of them with the target | frames lost | of them really lost "
        "| frames without the target | of them reported uncertain or lost |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, tracker_runs in runs.items():
        counts: dict[str, list[int]] = {}
        for run in tracker_runs:
            for state, (kept, missed) in run.stats.get("state_vs_iou", {}).items():
                total = counts.setdefault(state, [0, 0])
                total[0] += kept
                total[1] += missed
        if not counts:
            continue
        tracking, lost = counts.get("tracking", [0, 0]), counts.get("lost", [0, 0])
        without = sum(c[1] for c in counts.values())
        flagged = counts.get("uncertain", [0, 0])[1] + lost[1]
        lines.append(
            f"| {name} | {sum(tracking)} | {_share(tracking[0], sum(tracking))} | {sum(lost)} | "
            f"{_share(lost[1], sum(lost))} | {without} | {_share(flagged, without)} |"
        )
    return "\n".join(lines)


def _share(part: int, whole: int) -> str:
    return f"{100 * part / whole:.1f} %" if whole else "—"


def attribute_table(summaries: list[TrackerSummary]) -> str:
    """AUC / DP per attribute (rows) and tracker (columns)."""
    groups = sorted({g for s in summaries for g in s.groups} - {ALL_SEQUENCES})
    if not groups:
        return "(no attributes: no manifest entry names any)"
    header = "| attribute (sequences) | " + " | ".join(f"{s.name} AUC / DP" for s in summaries) + " |"
    lines = [header, "|---|" + "---|" * len(summaries)]
    for group in groups:
        count = max(s.groups[group].sequences for s in summaries if group in s.groups)
        cells = [
            f"{_pct(s.groups[group].auc)} / {_pct(s.groups[group].dp)}" if group in s.groups else "—"
            for s in summaries
        ]
        lines.append(f"| {group} ({count}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sequence_table(summaries: list[TrackerSummary], runs: dict[str, list[SequenceResult]]) -> str:
    """AUC / DP / FPS per sequence (rows) and tracker (columns); with several passes the AUC is
    their mean, followed by the lowest and highest pass's AUC."""
    names = sorted({r.sequence for rs in runs.values() for r in rs}, key=str.lower)
    by_key = {(r.tracker, r.sequence): r for rs in runs.values() for r in rs}
    perturbed = any(len(r.passes) > 1 for r in by_key.values())
    auc = "AUC (min–max)" if perturbed else "AUC"
    header = "| sequence (frames) | " + " | ".join(f"{s.name} {auc} / DP / FPS" for s in summaries) + " |"
    lines = [header, "|---|" + "---|" * len(summaries)]
    for name in names:
        frames = next(r.frames for (t, q), r in by_key.items() if q == name)
        cells = []
        for s in summaries:
            result = by_key.get((s.name, name))
            if result is None:
                cells.append("—")
                continue
            text = _pct(result.scores.auc)
            if perturbed:
                aucs = [run.scores.auc for run in result.passes]
                text += f" ({_pct(min(aucs))}–{_pct(max(aucs))})"
            cells.append(f"{text} / {_pct(result.scores.dp)} / {result.fps:.0f}")
        lines.append(f"| {name} ({frames}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def spread_table(summaries: list[TrackerSummary], report: dict) -> str:
    """Per tracker, how much its scores depend on the exact first box (report's perturb_spread)."""
    lines = [
        "| tracker | mean AUC spread (max − min over the passes) | largest spread (sequence) "
        f"| sequences with a spread over {_pct(BIG_SPREAD)} |",
        "|---|---|---|---|",
    ]
    for s in sorted(summaries, key=lambda s: s.groups[ALL_SEQUENCES].auc, reverse=True):
        values = report["trackers"][s.name]["perturb_spread"]
        lines.append(
            f"| {s.name} | {_pct(values['auc_spread_mean'])} | {_pct(values['auc_spread_max'])} "
            f"({values['auc_spread_max_sequence']}) | {values['sequences_spread_over_10']} |"
        )
    return "\n".join(lines)


def _perturb_section(summaries: list[TrackerSummary], report: dict) -> list[str]:
    perturb = report.get("perturb")
    if not perturb:
        return []
    passes = perturb["passes"]
    return [
        f"## Perturbed starts: {passes} passes per sequence",
        "",
        f"Pass k starts from the first ground-truth box shifted by offset k, (x, y) in pixels: "
        f"{format_offsets(perturb['offsets'])}; width and height unchanged, scoring against the true "
        f"ground truth. Every score above and below is the mean over the {passes} passes (a "
        "sequence's AUC is the mean of its passes' AUCs; each sequence weighs the same); FPS counts "
        "every pass. The spread says how much the exact first box decided (AUC points):",
        "",
        spread_table(summaries, report),
        "",
    ]


def summary_markdown(
    summaries: list[TrackerSummary], runs: dict[str, list[SequenceResult]], report: dict
) -> str:
    machine = report["machine"]
    parts = [
        "# OTB one-pass evaluation",
        "",
        f"Command: `{' '.join(report['command'])}`  ",
        f"Machine: {machine['cpu_model']}, {machine['cpu_count']} CPUs, {machine['threads']} thread(s); "
        f"load average at start {_load(machine.get('load_average_start'))}, at end {_load(machine.get('load_average'))}  ",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in machine["versions"].items() if v) + "  ",
        f"Commit: {machine.get('git_commit')}",
        "",
        "DP, AUC and OP in percent; FPS is update-only (init + updates, decoding excluded)."
        + _passes_note(report),
        "",
        *_timing_warning(report),
        summary_table(summaries),
        "",
        *_perturb_section(summaries, report),
        "## What the state means",
        "",
        "A frame has the target when its IoU with the ground truth is at least 0.1 (frames without "
        "a valid ground truth are left out).",
        "",
        state_table(runs),
        "",
        "## Per attribute",
        "",
        attribute_table(summaries),
        "",
        "## Per sequence",
        "",
        sequence_table(summaries, runs),
        "",
    ]
    return "\n".join(parts)


def _passes_note(report: dict) -> str:
    perturb = report.get("perturb")
    if not perturb:
        return ""
    return (
        f" **Perturbed starts:** every number is the mean over {perturb['passes']} passes per "
        "sequence, each from a slightly shifted first box (see below)."
    )


def _timing_warning(report: dict) -> list[str]:
    if report.get("timing_valid", True):
        return []
    return [
        f"**Timings are not comparable:** {report['jobs']} worker processes ran sequences in parallel "
        "on shared cores (`--jobs`), so each tracker's speed depends on what ran beside it. The "
        "accuracy numbers are the same as with `--jobs 1`; measure speed with `--jobs 1` or "
        "`python -m core.eval speed`.",
        "",
    ]


def _load(values) -> str:
    return "/".join(f"{v:.2f}" for v in values) if values else "n/a"
