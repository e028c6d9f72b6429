"""The command line of ``python -m core.eval``: one sub-command per job, ``run`` by default.

    python -m core.eval [run] --sequences DIR --preset P ... --out DIR      one-pass evaluation
                        [--perturb N]                                      N passes, shifted starts
    python -m core.eval compare A B [--json FILE]                          paired statistics
    python -m core.eval diverge A B [--images DIR]                         where one loses the target
    python -m core.eval speed --sequences DIR --preset P ... --peer cv-CSRT  interleaved timing
    python -m core.eval inspect --sequences DIR --sequence S --preset P --frames A:B [--out DIR]
                                                                            the tracker's internals

A bare invocation (``python -m core.eval --sequences ...``) is the ``run`` command, as it always
was. A and B name earlier ``run`` outputs: ``DIR`` (a folder holding one tracker) or
``DIR:TRACKER`` (one tracker of a folder that holds several).
"""

from __future__ import annotations

import argparse

from .perturb import MAX_PASSES, OFFSETS, format_offsets

COMMANDS = ("run", "compare", "diverge", "speed", "inspect")
_HELP_FLAGS = ("-h", "--help")


def _add_tracker_options(parser: argparse.ArgumentParser, default_peers: list[str] | None = None) -> None:
    parser.add_argument(
        "--sequences", required=True, help="OTB-layout folder: <seq>/img/*.jpg, <seq>/groundtruth_rect.txt"
    )
    parser.add_argument(
        "--preset", action="append", default=[], help="one of our tracker presets (repeatable)"
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="our tracker built from TrackerConfig(**JSON), its results named NAME (repeatable), "
        """e.g. full-k0='{"preset":"full","kappa":0}'""",
    )
    peer_help = "cv-CSRT or cv-KCF (repeatable)"
    if default_peers:
        peer_help += f"; default {' '.join(default_peers)}"
    parser.add_argument("--peer", action="append", default=None, help=peer_help)
    parser.set_defaults(default_peers=default_peers or [])
    parser.add_argument("--sequence", action="append", default=[], help="only these sequences (repeatable)")
    parser.add_argument(
        "--max-frames", type=int, default=None, help="truncate every sequence to its first N frames"
    )
    parser.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP/numba/OpenCV threads (default 1)")
    parser.add_argument(
        "--manifest", default=None, help="manifest.json (default: inside or next to --sequences)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_pair_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", metavar="A", help="the reference: DIR or DIR:TRACKER of an earlier run")
    parser.add_argument("b", metavar="B", help="the candidate, compared as B − A: DIR or DIR:TRACKER")
    parser.add_argument(
        "--manifest",
        default=None,
        help="manifest.json for the dataset of each sequence, when the reports do not record it",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m core.eval",
        description="OTB one-pass evaluation of our trackers and the OpenCV peers, and the tools "
        "that compare two runs. Without a command, the arguments are those of `run`.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = commands.add_parser(
        "run", help="one-pass evaluation (the default command)", description="One-pass evaluation."
    )
    _add_tracker_options(run)
    run.add_argument("--out", required=True, help="output folder")
    run.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="worker processes, one sequence each at a time (default 1); results are identical, "
        "but with more than one the timings are not comparable",
    )
    run.add_argument(
        "--perturb",
        type=int,
        default=1,
        metavar="N",
        help=f"track every sequence N times (1 to {MAX_PASSES}, default 1), pass k from the first "
        f"ground-truth box shifted by offset k (x, y px): {format_offsets(list(OFFSETS))}; "
        "a sequence scores the mean of its passes",
    )

    run.add_argument(
        "--failover-every",
        type=int,
        default=None,
        metavar="N",
        help="our trackers fail over every N-th frame as a `checkpoint` session of the service "
        "does: restored from the last checkpoint and re-centred on the last box (core/eval/failover.py)",
    )
    run.add_argument(
        "--checkpoint-frames",
        type=int,
        default=30,
        metavar="K",
        help="with --failover-every: a checkpoint every K frames (default 30, the service's)",
    )

    compare = commands.add_parser(
        "compare",
        help="paired per-sequence statistics of B − A",
        description="Paired comparison of two runs: per-sequence ΔAUC and ΔDP (B − A), wins and "
        "losses, a bootstrap 90 % confidence interval of the mean ΔAUC, the same on a fixed two-way "
        "split and per dataset group, and a verdict.",
    )
    _add_pair_arguments(compare)
    compare.add_argument("--json", default=None, metavar="FILE", help="also write the comparison as JSON")

    diverge = commands.add_parser(
        "diverge",
        help="the first frame where one tracker keeps the target and the other loses it",
        description="For each sequence, the first frame where one tracker keeps the target "
        "(IoU >= 0.1) while the other has lost it (IoU < 0.1 there and for at least 5 frames).",
    )
    _add_pair_arguments(diverge)
    diverge.add_argument(
        "--sequences", default=None, help="the sequences folder (default: the one A's run used)"
    )
    diverge.add_argument("--sequence", action="append", default=[], help="only these sequences (repeatable)")
    diverge.add_argument(
        "--images", default=None, metavar="DIR", help="write a PNG strip per divergence here"
    )
    diverge.add_argument("--json", default=None, metavar="FILE", help="also write the events as JSON")
    diverge.add_argument(
        "--pass",
        dest="pass_index",
        type=int,
        default=0,
        metavar="K",
        help="with runs made with --perturb, compare pass K (default 0, the unshifted start)",
    )

    speed = commands.add_parser(
        "speed",
        help="update-only CPU time of our trackers against cv-CSRT, interleaved frame by frame",
        description="Speed protocol of issue 9: per sequence, every tracker is updated on the same "
        "frame, one after another in an order that rotates every frame, timing each update call "
        "(process CPU time and wall clock). Prints each tracker's speed ratio to cv-CSRT.",
    )
    _add_tracker_options(speed, default_peers=["cv-CSRT"])
    speed.add_argument("--json", default=None, metavar="FILE", help="also write the timings as JSON")

    inspect = commands.add_parser(
        "inspect",
        help="one tracker's per-frame internals: PSR, quality, state, learning, maps",
        description="Run one of our trackers with diagnostics on one sequence and print, for the "
        "chosen frames, IoU, PSR, quality, confidence, state, learning and re-detection; with --out "
        "one PNG per frame with the search region, the response map and each block's spatial "
        "weight, saliency mask and attention support.",
    )
    inspect.add_argument("--sequences", required=True, help="OTB-layout folder")
    inspect.add_argument("--sequence", required=True, help="the sequence to inspect")
    inspect.add_argument("--preset", action="append", default=[], help="one of our presets")
    inspect.add_argument(
        "--variant", action="append", default=[], metavar="NAME=JSON", help="or a config variant"
    )
    inspect.add_argument("--frames", default=None, metavar="A:B", help="0-based, inclusive (default: all)")
    inspect.add_argument("--out", default=None, metavar="DIR", help="write one PNG per frame here")
    inspect.add_argument(
        "--manifest", default=None, help="manifest.json (default: inside or next to --sequences)"
    )
    inspect.add_argument(
        "--threads", type=int, default=1, help="BLAS/OpenMP/numba/OpenCV threads (default 1)"
    )
    return parser


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    if argv and argv[0] not in COMMANDS and argv[0] not in _HELP_FLAGS:
        argv = ["run", *argv]
    args = parser.parse_args(argv)
    if args.command is None:
        parser.error(f"give a command ({', '.join(COMMANDS)}) or the run options (--sequences ...)")
    if args.command in ("run", "speed"):
        if args.peer is None:
            args.peer = list(args.default_peers)
        if not args.preset and not args.variant and not args.peer:
            parser.error("nothing to evaluate: give at least one --preset, --variant or --peer")
        if args.threads < 1:
            parser.error("--threads must be at least 1")
        if args.max_frames is not None and args.max_frames < 2:
            parser.error("--max-frames must be at least 2 (one init frame and one update)")
    if args.command == "run" and args.jobs < 1:
        parser.error("--jobs must be at least 1")
    if args.command == "run" and not 1 <= args.perturb <= MAX_PASSES:
        parser.error(f"--perturb must be 1 to {MAX_PASSES} (the offsets core.eval.perturb defines)")
    if args.command == "diverge" and args.pass_index < 0:
        parser.error("--pass must be at least 0")
    if args.command == "speed" and not args.preset and not args.variant:
        parser.error("speed: give at least one --preset or --variant to time against the peer")
    return args
