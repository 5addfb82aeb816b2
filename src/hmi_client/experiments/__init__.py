"""Experiments: what one is (``schema``), the paper's schedules (``presets``), the safe-gain
supervisor (``supervisor``, pure), the runner that runs one in a session on the PLC
(``runner``) and the study's procedures built on it (``procedures``). The sample clock both
the runner and the recorder take their time from is ``hmi_client.clock``; the episode protocol
with an agent is ``hmi_client.episodes``.

Against the emulator the runner steps the plant in lockstep (``lab.hold_at_scan``): the PLC
advances one level-loop sample at a time and waits, so runs are identical at any speed and no
sample is lost. Against a PLC without that register it follows the plant as it runs.
"""

from __future__ import annotations

from hmi_client.experiments.presets import (
    CONDITIONS,
    EVALUATION,
    LOAD_HOLD_S,
    PERTURBED_SETTLE_S,
    PRESETS,
    exactly,
    preset,
)
from hmi_client.experiments.procedures import (
    RobustBest,
    Sensitivity,
    evaluate,
    find_best,
    find_best_robust,
    load_step,
    relay_test,
    robust_score,
    run_schedule,
    run_step_test,
    search_gains,
    sensitivity_test,
    trial_history,
)
from hmi_client.experiments.runner import (
    EpisodeResult,
    ExperimentRunner,
    Progress,
    RunSummary,
    SineAborted,
)
from hmi_client.experiments.schema import (
    Experiment,
    ExperimentError,
    Perturbation,
    Phase,
    Relay,
    Sine,
    Supervisor,
    load_experiment,
)

__all__ = [
    "CONDITIONS",
    "EVALUATION",
    "LOAD_HOLD_S",
    "PERTURBED_SETTLE_S",
    "PRESETS",
    "EpisodeResult",
    "Experiment",
    "ExperimentError",
    "ExperimentRunner",
    "Perturbation",
    "Phase",
    "Progress",
    "Relay",
    "RobustBest",
    "RunSummary",
    "Sensitivity",
    "Sine",
    "SineAborted",
    "Supervisor",
    "evaluate",
    "exactly",
    "find_best",
    "find_best_robust",
    "load_experiment",
    "load_step",
    "preset",
    "relay_test",
    "robust_score",
    "run_schedule",
    "run_step_test",
    "search_gains",
    "sensitivity_test",
    "trial_history",
]
