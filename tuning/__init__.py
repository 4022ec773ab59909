"""Gradient-based tuning of the thesis observer's gains (issue 6).

The whole simulation is differentiable, so the seven gain scales (R, omega, alpha, p, v, a,
s) are tuned by gradient over a batch of scenarios (motions x initial errors x noise keys),
through a smooth relaxation of the observer's discrete switches
(`jaxscan.observer.ObserverConfig.relaxation_temperature`), and compared on held-out
scenarios with random search and CMA-ES at the same budget of simulations.

Modules:
    config: the tuning TOML (`TuningConfig`, `load_tuning_config`), validated with errors
        naming the key.
    problem: the scenario batches, the loss and the log-space parametrisation of the gains.
    search: the tuners: gradient (optimistix BFGS or an optax minimiser), random search and
        CMA-ES (evosax), each with a budget of simulations.
    cli: `jaxscan tune` (`run_tune`): tunes, compares on held-out scenarios, writes
        `tuned_gains.toml`, `tuning_report.json` and `loss.png`.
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
