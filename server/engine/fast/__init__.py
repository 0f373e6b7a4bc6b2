"""The fast engine: the reference simulator's tick compiled with numba, batches of seeds.

Same Session, same answer (tick by tick, tested to 1e-9), two orders of magnitude faster;
when a session uses something the kernel does not model it says so and the reference
runs instead. Why and how it is built: ``docs/engine.md`` (Fast engine).
"""

from .run import ENGINES, fast_unavailable_reason, run_batch, run_scenario, warm_up

__all__ = ["ENGINES", "fast_unavailable_reason", "run_batch", "run_scenario", "warm_up"]
