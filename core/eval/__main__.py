"""``python -m core.eval [run|compare|diverge|speed|inspect] ...``: see :mod:`core.eval.cli` for the commands.

    python -m core.eval --sequences DIR --preset full [--preset baseline ...]
                        [--variant NAME=JSON ...] [--peer cv-CSRT --peer cv-KCF] --out DIR
                        [--sequence NAME ...] [--max-frames N] [--threads 1] [--jobs N] [--perturb N]
    python -m core.eval compare A B [--json FILE]
    python -m core.eval diverge A B [--images DIR] [--sequence NAME ...] [--pass K]
    python -m core.eval speed --sequences DIR --preset P ... [--peer cv-CSRT] [--max-frames N]

The commands that run trackers (``run``, ``speed``) pin the thread pools first.
"""

from __future__ import annotations

import os
import sys

from .cli import parse_args

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
_REEXEC_MARK = "CORE_EVAL_THREADS_SET"
_HEAVY_MODULES = ("numpy", "cv2", "numba", "scipy", "onnxruntime")


def pin_threads(threads: int, argv: list[str]) -> None:
    """Fix the thread pools before numpy/OpenCV/numba start them.

    The variables only work if they are set before those libraries load. ``python -m core.eval``
    imports the ``core`` package first, which may already have loaded them; then the process
    re-executes itself once with the variables set, so the pin holds whatever ``core`` imports.
    Worker processes (``--jobs``) inherit the variables.
    """
    wanted = str(threads)
    if all(os.environ.get(name) == wanted for name in THREAD_VARIABLES):
        return
    for name in THREAD_VARIABLES:
        os.environ[name] = wanted
    already_loaded = [m for m in _HEAVY_MODULES if m in sys.modules]
    if already_loaded and os.environ.get(_REEXEC_MARK) != wanted:
        os.environ[_REEXEC_MARK] = wanted
        sys.stdout.flush()
        sys.stderr.flush()
        os.execv(sys.executable, [sys.executable, "-m", "core.eval", *argv])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.command in ("run", "speed", "inspect"):
        pin_threads(args.threads, argv)
        import cv2

        cv2.setNumThreads(args.threads)

    if args.command == "run":
        from . import evaluate

        return evaluate.main(args, argv)
    if args.command == "compare":
        from . import compare

        return compare.main(args)
    if args.command == "diverge":
        from . import diverge

        return diverge.main(args)
    if args.command == "inspect":
        from . import inspect

        return inspect.main(args)
    from . import speed

    return speed.main(args, argv)


if __name__ == "__main__":
    sys.exit(main())
