"""Gradient-based tuning of the observer gains (issues 6 and 18).

The whole simulation is differentiable, so the seven gain scales (R, omega, alpha, p, v, a,
s) are tuned by gradient over a batch of scenarios (motions x visible faces x initial errors
x noise keys): the default observer (variant "recursive") is differentiated as it is; the
thesis observer through a smooth relaxation of its discrete switches
(`jaxscan.observer.ObserverConfig.relaxation_temperature`). The result is compared on
held-out scenarios (new keys and initial errors, and motions the tuners never saw) with
random search, CMA-ES and Optuna's TPE at the same budget of simulations.

Modules:
    config: the tuning TOML (`TuningConfig`, `load_tuning_config`), validated with errors
        naming the key.
    problem: the scenario batches, the loss and the log-space parametrisation of the gains.
    search: the tuners: gradient (optimistix BFGS or an optax minimiser), random search,
        CMA-ES (evosax) and TPE (Optuna), each with a budget of simulations.
    shipping: whether the held-out winner's gains would become the defaults (only if they
        keep `jaxscan simulate`'s default scene's final errors).
    cli: `jaxscan tune` (`run_tune`): tunes, compares on held-out scenarios (over
        `--seeds N`), writes `tuned_gains.toml`, `tuning_report.json` and `loss.png`.
"""

from tuning.config import TuningConfig, default_config_path, load_tuning_config
from tuning.problem import Problem, build_problem

__all__ = [
    "Problem",
    "TuningConfig",
    "build_problem",
    "default_config_path",
    "load_tuning_config",
]
