"""Robustness sweeps (``kardan robust``): a test file run over varied plants and gain sets.

* :mod:`app.core.robust.variations`: what varies (:data:`VARIABLES`), ``--vary`` parsing, grid
  and Latin hypercube cases, :func:`build_case`;
* :mod:`app.core.robust.engine`: one case (:func:`run_case`), the evaluation API for a tuner
  (:func:`evaluate`), the Dask runner (:class:`SweepRunner`);
* :mod:`app.core.robust.report`: the table (Parquet, CSV), the JSON summary and the PNGs.
"""

from app.core.robust.engine import CaseJob, SweepOutcome, SweepRunner, evaluate, run_case, sweep_jobs
from app.core.robust.variations import VARIABLES, Vary, build_case, grid_cases, lhs_cases, parse_vary

__all__ = ["VARIABLES", "CaseJob", "SweepOutcome", "SweepRunner", "Vary", "build_case", "evaluate", "grid_cases",
           "lhs_cases", "parse_vary", "run_case", "sweep_jobs"]
