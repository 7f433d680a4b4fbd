"""The commands as library functions that return results; nothing here prints or writes a
report (the commands in :mod:`deflect_cli.commands` do, through :mod:`deflect_cli.report`).

* :mod:`.inputs` — a recording prepared for the filter (:func:`prepare`, in named steps);
* :mod:`.run` — the filter over it (:func:`run`, :func:`run_filter`);
* :mod:`.compare` — naive FK, direct fusion and filter variants scored against truth;
* :mod:`.sweep` — a sweep cell's objective, and the sweep;
* :mod:`.simulate` — a simulated recording.
"""

from deflect_cli.pipeline.compare import CompareResult, MethodResult, compare, score
from deflect_cli.pipeline.inputs import GROUND_TRUTH_JOINTS, Inputs, load_robot, prepare
from deflect_cli.pipeline.run import RunResult, build_terms, estimate_frame, run, run_filter

__all__ = ["GROUND_TRUTH_JOINTS", "CompareResult", "Inputs", "MethodResult", "RunResult",
           "build_terms", "compare", "estimate_frame", "load_robot", "prepare", "run",
           "run_filter", "score"]
