"""Linear analysis of a session: multi-rate model, transparency, stability, gain design.

The thesis's method (Ch 3.3, 4, 5, 6, 8.2, Appendix A) as a tool: build the packet-rate
closed loop of any session, read its transparency measures f1–f3 and spectral radii, and
choose gains by goal programming. Public surface::

    from cohaptic.analysis import evaluate, spectral_radii, is_stable, optimize_gains
"""

from __future__ import annotations

from .evaluate import evaluate
from .measures import DEFAULT_BAND, Band, responses, transparency
from .model import (
    LinearModel,
    build_model,
    delay_packets,
    environment_impedance,
    predictor_damping,
    step_response,
)
from .optimize import Goals, OptimizationResult, optimize_gains
from .stability import DEFAULT_DELTA, is_stable, spectral_radii, spectral_radius

__all__ = [
    "Band",
    "DEFAULT_BAND",
    "DEFAULT_DELTA",
    "Goals",
    "LinearModel",
    "OptimizationResult",
    "build_model",
    "delay_packets",
    "environment_impedance",
    "evaluate",
    "is_stable",
    "optimize_gains",
    "predictor_damping",
    "responses",
    "spectral_radii",
    "spectral_radius",
    "step_response",
    "transparency",
]
