"""Closing the loop with measured data: residuals of the gateway's nominal model, traced to physical effects.

``analyze(input_log, report_dir, ...)`` (``run.py``) is the whole job; the parts:
``io`` (bulk log reading and vectorised decoding), ``common`` (zero-phase motion
reference, split, statistics), ``effects`` (the catalogue, a registry of Effect
classes), ``model`` (Sin-Cos and tone-wheel sensor analyses), ``vehicle``
(between-wheel analysis), ``selection`` (greedy forward selection on held-out
gain), ``structure`` (what is left: lines, dependences), ``mapping`` (``--map``
for foreign logs), ``report`` (report.md, report.json, plots, calibration.toml).
See docs/analysis.md.
"""
from .effects import REGISTRY, Effect, effects_for, register
from .run import analyze

__all__ = ["analyze", "REGISTRY", "Effect", "effects_for", "register"]
