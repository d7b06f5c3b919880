"""Online suffix OOD detection (paper Sec. "Online Suffix OOD Detection", Eq. 2).

``fit_bank`` builds a per-task calibration bank from successful episodes; ``Detector``
scores each policy query (Eq. 2) and runs the trigger rule (n_consec, plateau backup,
refractory period). See docs/detection.md.
"""

from corevla.detect.band import Band
from corevla.detect.bank import (
    Bank,
    BankMismatchError,
    ConformalInfo,
    TaskBank,
    fit_bank,
    load_bank,
    pool_latent,
    replace_tasks,
)
from corevla.detect.evaluate import (
    EpisodeTrace,
    LabelledEpisode,
    auroc,
    compare_thresholds,
    format_comparison,
    plot_scores,
    plot_tradeoff,
    run_episode,
    summarize,
    sweep_quantiles,
    with_quantile,
)
from corevla.detect.mahalanobis import TaskModel, TaskScorer, fit_task_model
from corevla.detect.trigger import Detector, QueryRecord, TriggerEvent, TriggerRule

__all__ = [
    "Band", "Bank", "BankMismatchError", "ConformalInfo", "Detector", "EpisodeTrace",
    "LabelledEpisode", "QueryRecord", "TaskBank", "TaskModel", "TaskScorer", "TriggerEvent",
    "TriggerRule", "auroc", "compare_thresholds", "fit_bank", "fit_task_model",
    "format_comparison", "load_bank", "plot_scores", "plot_tradeoff", "pool_latent", "replace_tasks",
    "run_episode", "summarize", "sweep_quantiles", "with_quantile",
]
