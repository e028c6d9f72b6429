"""OTB one-pass evaluation harness and the tools that decide with it (``python -m core.eval``).

Commands (:mod:`core.eval.cli`): ``run`` (the default; :mod:`core.eval.evaluate`), ``compare``,
``diverge`` and ``speed``, each in the module of that name.

Reusable pieces: :mod:`core.eval.otb` (sequences, ground truth, result files),
:mod:`core.eval.metrics` (CLE, IoU, precision/success curves, DP/AUC/OP),
:mod:`core.eval.specs` (which trackers: presets, ``--variant`` configs, peers),
:mod:`core.eval.ours` (``core.Tracker`` from a config), :mod:`core.eval.peers` (OpenCV CSRT/KCF),
:mod:`core.eval.runner` (timed one-pass runs), :mod:`core.eval.perturb` (``--perturb``: passes
from shifted first boxes), :mod:`core.eval.parallel` (``--jobs``),
:mod:`core.eval.saved` (reading earlier runs back), :mod:`core.eval.stats` (paired bootstrap),
:mod:`core.eval.splits` (dataset groups, the fixed two-way split), :mod:`core.eval.strips`
(divergence images), :mod:`core.eval.plots` and :mod:`core.eval.report`. Nothing heavy is imported
here, so ``python -m core.eval`` can pin thread counts first.
"""
