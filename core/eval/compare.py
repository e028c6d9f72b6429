"""The ``compare`` command: is run B better than run A, sequence by sequence?

Per sequence present in both runs, ΔAUC and ΔDP = B − A in percentage points; over all of them,
over each half of the fixed two-way split and over each dataset group (:mod:`core.eval.splits`):
mean, median, wins/losses/ties and the bootstrap 90 % interval of the mean ΔAUC
(:mod:`core.eval.stats`). The verdict (issue 9, "decide with statistics"):

* **adopt**: the interval's lower bound is above 0 and the mean ΔAUC of both halves is above 0;
* **neutral**: the interval contains 0;
* **reject**: otherwise (the interval lies below 0, or it lies above 0 while a half does not gain).

Runs made with ``run --perturb N`` pair only with runs of the same passes and offsets; each
sequence then contributes its passes' mean score, once. The bootstrap still resamples sequences,
never passes: the passes of one sequence share its frames and its target, so they are not
independent samples, and counting them as such would narrow the interval falsely.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .perturb import format_offsets
from .saved import SavedRun, SavedRunError, check_same_passes, datasets_of, labels, load_saved_run
from .splits import GROUPS, dataset_group, two_way_split
from .stats import CONFIDENCE, RESAMPLES, SEED, TIE_POINTS, PairedSummary, paired_summary

BIG_CHANGE_POINTS = 10.0  # sequences B loses or wins by more than this many AUC points are listed
ADOPT, NEUTRAL, REJECT = "adopt", "neutral", "reject"


@dataclass(frozen=True)
class SequencePair:
    """One sequence's scores under A and B, in percentage points."""

    sequence: str
    dataset: str | None
    group: str
    half: int
    auc_a: float
    auc_b: float
    dp_a: float
    dp_b: float

    @property
    def d_auc(self) -> float:
        return self.auc_b - self.auc_a

    @property
    def d_dp(self) -> float:
        return self.dp_b - self.dp_a


@dataclass
class Comparison:
    a: str  # labels (tracker names, or selectors when the names are equal)
    b: str
    a_selector: str
    b_selector: str
    pairs: list[SequencePair]
    only_in_a: list[str] = field(default_factory=list)
    only_in_b: list[str] = field(default_factory=list)
    frames_differ: list[str] = field(default_factory=list)  # in both, but not the same frames
    subsets: dict[str, dict[str, PairedSummary]] = field(default_factory=dict)  # name -> auc/dp
    verdict: str = NEUTRAL
    reason: str = ""
    offsets: list[tuple[int, int]] = field(default_factory=lambda: [(0, 0)])  # both runs' passes

    @property
    def passes(self) -> int:
        return len(self.offsets)

    @property
    def big_losses(self) -> list[SequencePair]:
        return sorted((p for p in self.pairs if p.d_auc < -BIG_CHANGE_POINTS), key=lambda p: p.d_auc)

    @property
    def big_wins(self) -> list[SequencePair]:
        return sorted((p for p in self.pairs if p.d_auc > BIG_CHANGE_POINTS), key=lambda p: -p.d_auc)


def decide(overall: PairedSummary, halves: list[PairedSummary]) -> tuple[str, str]:
    """The verdict and a sentence that says why."""
    low, high = overall.interval
    ci = f"mean ΔAUC {overall.mean:+.2f}, {CONFIDENCE:.0%} CI [{low:+.2f}, {high:+.2f}]"
    half_means = ", ".join(f"half {i} {h.mean:+.2f}" for i, h in enumerate(halves, start=1))
    if len(halves) < 2:
        half_means = "too few sequences for two halves"
    if low > 0 and len(halves) == 2 and all(h.mean > 0 for h in halves):
        return ADOPT, f"{ci} lies above 0 and both halves gain ({half_means})"
    if low <= 0 <= high:
        return NEUTRAL, f"{ci} contains 0 ({half_means})"
    if low > 0:
        return REJECT, f"{ci} lies above 0, but not both halves gain ({half_means})"
    return REJECT, f"{ci} lies below 0 ({half_means})"


def compare_runs(a: SavedRun, b: SavedRun, manifest: str | Path | None = None) -> Comparison:
    """Pair the sequences both runs have and summarise B − A (SavedRunError if none are shared,
    or if the runs made different passes: :func:`core.eval.saved.check_same_passes`)."""
    check_same_passes(a, b)
    seq_a, seq_b = a.sequences, b.sequences
    common = [name for name in seq_a if name in seq_b]
    comparable = [name for name in common if seq_a[name]["frames"] == seq_b[name]["frames"]]
    if not comparable:
        raise SavedRunError(f"{a.selector} and {b.selector} have no sequence with the same frames in common")
    datasets = datasets_of(a, comparable, manifest)
    for name, dataset in datasets_of(b, comparable, manifest).items():
        datasets[name] = datasets[name] or dataset
    groups = {name: dataset_group(datasets[name]) for name in comparable}
    halves = two_way_split(groups)
    pairs = [
        SequencePair(
            sequence=name,
            dataset=datasets[name],
            group=groups[name],
            half=halves[name],
            auc_a=100.0 * seq_a[name]["auc"],
            auc_b=100.0 * seq_b[name]["auc"],
            dp_a=100.0 * seq_a[name]["dp"],
            dp_b=100.0 * seq_b[name]["dp"],
        )
        for name in sorted(comparable, key=str.lower)
    ]
    members = {"all": pairs}
    for half in (1, 2):
        members[f"half {half}"] = [p for p in pairs if p.half == half]
    for group in GROUPS:
        members[group] = [p for p in pairs if p.group == group]
    subsets = {
        name: {
            "auc": paired_summary([p.d_auc for p in chosen]),
            "dp": paired_summary([p.d_dp for p in chosen]),
        }
        for name, chosen in members.items()
        if chosen
    }
    half_summaries = [subsets[h]["auc"] for h in ("half 1", "half 2") if h in subsets]
    verdict, reason = decide(subsets["all"]["auc"], half_summaries)
    label_a, label_b = labels(a, b)
    return Comparison(
        a=label_a,
        b=label_b,
        a_selector=a.selector,
        b_selector=b.selector,
        pairs=pairs,
        only_in_a=sorted((n for n in seq_a if n not in seq_b), key=str.lower),
        only_in_b=sorted((n for n in seq_b if n not in seq_a), key=str.lower),
        frames_differ=sorted((n for n in common if n not in comparable), key=str.lower),
        subsets=subsets,
        verdict=verdict,
        reason=reason,
        offsets=a.offsets,
    )


# ---------------------------------------------------------------- output


def _names(names: list[str]) -> str:
    return ", ".join(names) if names else "none"


def _listed(pairs: list[SequencePair]) -> str:
    return ", ".join(f"{p.sequence} ({p.d_auc:+.1f})" for p in pairs) if pairs else "none"


def _passes_note(c: Comparison) -> list[str]:
    if c.passes == 1:
        return []
    return [
        f"Perturbed starts: both runs tracked every sequence {c.passes} times, from the first box "
        f"shifted by {format_offsets(c.offsets)} px, and each sequence's AUC and DP here are the "
        "mean of its passes. Every statistic below treats a sequence as one sample: the bootstrap "
        "resamples sequences, not passes, because the passes of one sequence share its frames and "
        "target and are not independent samples.",
        "",
    ]


def to_markdown(c: Comparison) -> str:
    pct = f"{CONFIDENCE:.0%}"
    lines = [
        f"# Paired comparison: B = {c.b} against A = {c.a} (B − A)",
        "",
        f"A: `{c.a_selector}`; B: `{c.b_selector}`  ",
        f"Compared: {len(c.pairs)} sequences present in both. Missing from A: {_names(c.only_in_b)}; "
        f"missing from B: {_names(c.only_in_a)}"
        + (
            f"; in both but with different frames (left out): {_names(c.frames_differ)}"
            if c.frames_differ
            else ""
        )
        + ".",
        "",
        f"**Verdict: {c.verdict}** — {c.reason}.",
        "",
        *_passes_note(c),
        f"| sequences | n | mean ΔAUC | median ΔAUC | {pct} CI of mean ΔAUC | W / L / T (AUC) "
        f"| mean ΔDP | median ΔDP | {pct} CI of mean ΔDP | W / L / T (DP) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, summary in c.subsets.items():
        auc, dp = summary["auc"], summary["dp"]
        lines.append(
            f"| {name} | {auc.sequences} | {auc.mean:+.2f} | {auc.median:+.2f} "
            f"| [{auc.interval[0]:+.2f}, {auc.interval[1]:+.2f}] | {auc.wins} / {auc.losses} / {auc.ties} "
            f"| {dp.mean:+.2f} | {dp.median:+.2f} | [{dp.interval[0]:+.2f}, {dp.interval[1]:+.2f}] "
            f"| {dp.wins} / {dp.losses} / {dp.ties} |"
        )
    lines += [
        "",
        f"B loses by more than {BIG_CHANGE_POINTS:.0f} AUC: {_listed(c.big_losses)}  ",
        f"B wins by more than {BIG_CHANGE_POINTS:.0f} AUC: {_listed(c.big_wins)}",
        "",
        "## Per sequence (worst ΔAUC first)",
        "",
        "| sequence | dataset (group) | half | A AUC | B AUC | ΔAUC | A DP | B DP | ΔDP |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in sorted(c.pairs, key=lambda p: (p.d_auc, p.sequence.lower())):
        lines.append(
            f"| {p.sequence} | {p.dataset or '—'} ({p.group}) | {p.half} | {p.auc_a:.1f} | {p.auc_b:.1f} "
            f"| {p.d_auc:+.1f} | {p.dp_a:.1f} | {p.dp_b:.1f} | {p.d_dp:+.1f} |"
        )
    halves = {h: [p.sequence for p in c.pairs if p.half == h] for h in (1, 2)}
    lines += [
        "",
        f"AUC and DP in percent, Δ in percentage points. A tie is |Δ| < {TIE_POINTS} points. The "
        f"interval is the percentile interval of the mean over {RESAMPLES} bootstrap resamples of "
        f"the sequences (seed {SEED}). Halves (core.eval.splits: by dataset group, then name, dealt "
        f"alternately): half 1 = {_names(halves[1])}; half 2 = {_names(halves[2])}.",
        "",
    ]
    return "\n".join(lines)


def to_json(c: Comparison) -> dict:
    return {
        "a": c.a_selector,
        "b": c.b_selector,
        "difference": "B - A, percentage points",
        "verdict": c.verdict,
        "reason": c.reason,
        "compared": len(c.pairs),
        "missing_from_a": c.only_in_b,
        "missing_from_b": c.only_in_a,
        "frames_differ": c.frames_differ,
        "subsets": {name: {k: v.to_dict() for k, v in s.items()} for name, s in c.subsets.items()},
        "b_loses_by_more_than_10_auc": [p.sequence for p in c.big_losses],
        "b_wins_by_more_than_10_auc": [p.sequence for p in c.big_wins],
        "bootstrap": {"resamples": RESAMPLES, "seed": SEED, "confidence": CONFIDENCE, "kind": "percentile"},
        "passes": c.passes,
        "offsets": [list(offset) for offset in c.offsets],
        "pass_scores": "each sequence's AUC and DP are the mean over its passes; the bootstrap "
        "resamples sequences, not passes (the passes of one sequence are not independent samples)",
        "tie_points": TIE_POINTS,
        "sequences": [
            {
                "sequence": p.sequence,
                "dataset": p.dataset,
                "group": p.group,
                "half": p.half,
                "auc_a": p.auc_a,
                "auc_b": p.auc_b,
                "d_auc": p.d_auc,
                "dp_a": p.dp_a,
                "dp_b": p.dp_b,
                "d_dp": p.d_dp,
            }
            for p in c.pairs
        ],
    }


def main(args: argparse.Namespace) -> int:
    try:
        comparison = compare_runs(load_saved_run(args.a), load_saved_run(args.b), args.manifest)
    except (SavedRunError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(to_markdown(comparison))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(to_json(comparison), indent=1) + "\n")
    return 0
