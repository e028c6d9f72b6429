"""OTB one-pass evaluation harness (``python -m core.eval``).

Reusable pieces: :mod:`core.eval.otb` (sequences, ground truth, result files),
:mod:`core.eval.metrics` (CLE, IoU, precision/success curves, DP/AUC/OP),
:mod:`core.eval.peers` (OpenCV CSRT/KCF), :mod:`core.eval.runner` (timed one-pass runs),
:mod:`core.eval.plots` and :mod:`core.eval.report`. Nothing heavy is imported here, so
``python -m core.eval`` can pin thread counts first.
"""
