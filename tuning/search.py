"""The tuners, each with a budget counted in simulations of the training batch.

One *simulation* is one evaluation of the loss over the whole training batch (each of its
scenarios simulated once); a gradient evaluation counts as 3 (the convention of issue 6; in
wall time a relaxed gradient costs more, see `wall_time_by_method_s` in the report). All
four tuners spend at most `[method] budget`:

- `tune_gradient`: the relaxed loss (`ObserverConfig.relaxation_temperature`) minimised by
  an optimistix minimiser (`optimistix.BFGS`, or `optimistix.OptaxMinimiser(optax.adam)`
  for noisy losses) on theta = logit(u) (`tuning.problem`), one stage per temperature of
  the schedule, each warm-started from the previous one's best point. Every solver step
  evaluates the loss and its gradient once (3). A stage ends when the solver converges, when
  8 steps in a row fail to improve its best loss (the budget left goes to the later
  stages), or when its share of the budget is spent. The exact (unrelaxed) loss of the
  start and of each stage's best point is evaluated (1 each) and the best of them under
  the *exact* loss is the result, so it is never worse on the training batch than the
  start. The loss and its gradient are one compiled program (`value_and_gradient`) that
  every seed, stage and solver step and `gradient_check` share; the solver's own steps run
  eagerly around it (`_host_loss` says why).
- `tune_random`: u uniform in the box, evaluated in batches of `[method] population`.
- `tune_cmaes`: CMA-ES (evosax) on u, mean starting at the initial gains, one batched
  simulation of the population a generation; candidates are clipped into the box.
- `tune_tpe`: Optuna's TPE sampler (what an ML user reaches for) on u, asked for
  `[method] population` points at a time (constant liar, so a batch spreads out) and
  told their losses; a diverged point is told as failed.

`seed` (default `[method] seed`) seeds the draws of random search, CMA-ES and TPE; the
gradient tuner has none of its own, so seed k > 0 starts it from the initial point moved
uniformly by up to 0.1 in every u (a multi-start), seed 0 from the initial point itself.

Each returns a `TuneResult` with the best u, its exact training loss, the simulations used
and a history for the loss plot.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jaxtyping import Array, Float

from tuning.config import TuningConfig
from tuning.problem import (
    Batch,
    Parametrisation,
    Problem,
    logit,
    loss,
    losses_from_summaries,
    population_summaries,
)


@dataclass
class TuneResult:
    """The outcome of one tuner.

    Arguments:
        method: "gradient", "random", "cmaes" or "tpe".
        unit: (k,) the best point u of the box.
        training_loss: its exact loss on the training batch.
        simulations: training-batch simulations used (a gradient counts 3).
        wall_time_s: seconds spent, compilation included.
        history: dicts with `simulations` (used so far), `loss`, `kind` ("relaxed",
            "exact", "candidate", "best") and, for the gradient tuner, `temperature`.
    """

    method: str
    unit: np.ndarray
    training_loss: float
    simulations: int
    wall_time_s: float
    history: list[dict] = field(default_factory=list)


def _finite_or_inf(values) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    return np.where(np.isfinite(values), values, np.inf)


def exact_losses(problem: Problem, units, batch=None) -> np.ndarray:
    """Exact losses at the points u (P, k) on `batch` (default the training batch), as one
    batched simulation of P x N scenarios; NaN and inf read as inf."""
    batch = (problem.training if batch is None else batch).with_temperature(None)
    units = jnp.asarray(np.atleast_2d(units), problem.dtype)
    gains = jax.vmap(problem.parametrisation.tunables_from_unit)(units)
    summary = population_summaries(gains, batch)
    return _finite_or_inf(losses_from_summaries(summary, batch, problem.weights))


# Solver steps without a 1e-4 relative improvement of the stage's best loss that end it.
_PATIENCE = 8


def _solver(config: TuningConfig):
    method = config.method
    if method.optimiser == "bfgs":
        return optx.BFGS(rtol=1e-5, atol=1e-7)
    return optx.OptaxMinimiser(optax.adam(method.learning_rate), rtol=1e-7, atol=1e-9)


def _seed(config: TuningConfig, seed: int | None) -> int:
    return config.method.seed if seed is None else seed


@eqx.filter_jit
def value_and_gradient(
    theta: Float[Array, " k"], batch: Batch, parametrisation: Parametrisation, weights
) -> tuple[Float[Array, ""], Float[Array, " k"]]:
    """The loss on `batch` (relaxed or exact as its observers say) and its gradient with
    respect to theta = logit(u), each update checkpointed (memory O(carry) a scan step).

    One compiled program per batch structure and temperature, whoever calls it: every seed
    of the gradient tuner, every step of its solver and `gradient_check` reuse it."""
    return jax.value_and_grad(
        lambda t: loss(parametrisation.tunables(t), batch, weights, checkpoint=True)
    )(theta)


def _host_loss(problem: Problem, batch: Batch, evaluations: list):
    """The solver's objective fn(theta, args) -> (loss, None), for solver steps run eagerly.

    Why eagerly: a `jit`-compiled solver step would compile the simulation into its own
    program (again for every seed, and once more for `gradient_check`), at 10-60 s each.
    Here the loss is a `custom_vjp` whose forward pass calls the one compiled
    `value_and_gradient` program and keeps the gradient as its residual, so that
    `jax.linearize` and the transpose inside the solver's step read it back; the step's
    own arithmetic (a k-vector line search and a k x k inverse Hessian) runs op by op.
    Every evaluation is appended to `evaluations` as (loss, theta)."""

    @jax.custom_vjp
    def value(theta):
        return value_and_gradient(theta, batch, problem.parametrisation, problem.weights)[0]

    def forward(theta):
        loss_value, gradient = value_and_gradient(
            theta, batch, problem.parametrisation, problem.weights
        )
        evaluations.append((float(loss_value), np.asarray(theta)))
        return loss_value, gradient

    def backward(gradient, cotangent):
        return (gradient * cotangent,)

    value.defvjp(forward, backward)
    return lambda theta, args: (value(theta), None)


def tune_gradient(
    problem: Problem, config: TuningConfig, log=print, seed: int | None = None
) -> TuneResult:
    """The gradient tuner (module doc)."""
    start = time.perf_counter()
    method = config.method
    parametrisation = problem.parametrisation
    budget = method.budget
    theta = jnp.asarray(parametrisation.theta_of(config.initial), problem.dtype)
    if _seed(config, seed) != config.method.seed:
        rng = np.random.default_rng(_seed(config, seed))
        unit = np.clip(
            parametrisation.unit_of(config.initial) + rng.uniform(-0.1, 0.1, theta.shape),
            0.02,
            0.98,
        )
        theta = jnp.asarray(logit(unit), problem.dtype)
    history: list[dict] = []
    used = 1
    start_loss = float(exact_losses(problem, jax.nn.sigmoid(theta))[0])
    history.append({"simulations": used, "loss": start_loss, "kind": "exact"})
    candidates = [(start_loss, np.asarray(jax.nn.sigmoid(theta)))]
    log(f"gradient: start, exact training loss {start_loss:.4f}")
    stages = method.temperatures or (None,)
    solver = _solver(config)
    f_struct = jax.ShapeDtypeStruct((), problem.dtype)
    for index, temperature in enumerate(stages):
        steps = ((budget - used) // (len(stages) - index) - 1) // 3
        if steps < 1:
            break
        batch = problem.training.with_temperature(temperature)
        evaluations: list[tuple[float, np.ndarray]] = []
        fn = _host_loss(problem, batch, evaluations)
        state = solver.init(fn, theta, None, {}, f_struct, None, frozenset())
        stage_start = time.perf_counter()
        stage_best, stale = np.inf, 0
        for _ in range(steps):
            theta, state, _ = solver.step(fn, theta, None, {}, state, frozenset())
            used += 3
            value = evaluations[-1][0] if evaluations else float("nan")
            if value < stage_best * (1 - 1e-4):
                stage_best, stale = value, 0
            else:
                stale += 1
            history.append(
                {
                    "simulations": used,
                    "loss": value,
                    "kind": "relaxed" if temperature is not None else "gradient",
                    "temperature": temperature,
                }
            )
            # Converged, or stuck (the line search finds no descent: on these losses the
            # local gradient can be dominated by fine-scale structure): the rest of the
            # budget goes to the next stages.
            terminate = solver.terminate(fn, theta, None, {}, state, frozenset())[0]
            if bool(terminate) or stale >= _PATIENCE:
                break
        finite = [(v, t) for v, t in evaluations if np.isfinite(v)]
        best_theta = min(finite, key=lambda e: e[0])[1] if finite else np.asarray(theta)
        unit = np.asarray(jax.nn.sigmoid(jnp.asarray(best_theta)))
        exact = float(exact_losses(problem, unit)[0])
        used += 1
        history.append(
            {"simulations": used, "loss": exact, "kind": "exact", "temperature": temperature}
        )
        candidates.append((exact, unit))
        log(
            f"gradient: temperature {temperature}, {len(evaluations)} gradients in "
            f"{time.perf_counter() - stage_start:.1f} s, best relaxed loss "
            f"{min((v for v, _ in finite), default=float('nan')):.4f}, exact {exact:.4f}"
        )
        # The next stage starts from this stage's best point.
        theta = jnp.asarray(best_theta, problem.dtype)
    best_loss, best_unit = min(candidates, key=lambda c: c[0])
    return TuneResult(
        method="gradient",
        unit=best_unit,
        training_loss=best_loss,
        simulations=used,
        wall_time_s=time.perf_counter() - start,
        history=history,
    )


def _padded_losses(problem: Problem, units: np.ndarray, population: int) -> np.ndarray:
    """`exact_losses` of up to `population` points, padded to `population` (one compiled
    shape for every batch of points; the padding's losses are dropped)."""
    n = len(units)
    padded = np.concatenate([units, np.repeat(units[-1:], population - n, axis=0)])
    return exact_losses(problem, padded)[:n]


def tune_random(
    problem: Problem, config: TuningConfig, log=print, seed: int | None = None
) -> TuneResult:
    """Random search: `budget` points uniform in the log-space box (module doc)."""
    start = time.perf_counter()
    method = config.method
    k = len(config.tuned)
    rng = np.random.default_rng(_seed(config, seed))
    units = rng.uniform(size=(method.budget, k))
    losses, history = [], []
    best = np.inf
    for first in range(0, method.budget, method.population):
        chunk = units[first : first + method.population]
        values = _padded_losses(problem, chunk, method.population)
        for offset, value in enumerate(values):
            best = min(best, float(value))
            history.append(
                {"simulations": first + offset + 1, "loss": float(value), "kind": "candidate"}
            )
            history.append({"simulations": first + offset + 1, "loss": best, "kind": "best"})
        losses.extend(values.tolist())
    index = int(np.argmin(losses))
    log(f"random search: {method.budget} points, best training loss {losses[index]:.4f}")
    return TuneResult(
        method="random",
        unit=units[index],
        training_loss=float(losses[index]),
        simulations=method.budget,
        wall_time_s=time.perf_counter() - start,
        history=history,
    )


def tune_cmaes(
    problem: Problem, config: TuningConfig, log=print, seed: int | None = None
) -> TuneResult:
    """CMA-ES (evosax) on the log-space box (module doc)."""
    from evosax.algorithms import CMA_ES

    start = time.perf_counter()
    method = config.method
    k = len(config.tuned)
    population = method.population
    mean = jnp.asarray(problem.parametrisation.unit_of(config.initial), jnp.float32)
    strategy = CMA_ES(population_size=population, solution=jnp.zeros(k, jnp.float32))
    params = strategy.default_params.replace(std_init=jnp.asarray(method.cmaes_sigma))
    key = jax.random.key(_seed(config, seed))
    key, init_key = jax.random.split(key)
    state = strategy.init(init_key, mean, params)
    best_loss, best_unit, used, history = np.inf, np.asarray(mean), 0, []
    for _ in range(method.budget // population):
        key, ask_key, tell_key = jax.random.split(key, 3)
        candidates, state = strategy.ask(ask_key, state, params)
        clipped = np.clip(np.asarray(candidates, dtype=np.float64), 0.0, 1.0)
        values = exact_losses(problem, clipped)
        for offset, value in enumerate(values):
            history.append(
                {"simulations": used + offset + 1, "loss": float(value), "kind": "candidate"}
            )
        used += population
        index = int(np.argmin(values))
        if values[index] < best_loss:
            best_loss, best_unit = float(values[index]), clipped[index]
        history.append({"simulations": used, "loss": best_loss, "kind": "best"})
        # evosax minimises; a diverged candidate (inf) is ranked last.
        fitness = jnp.asarray(np.minimum(values, 1e30), jnp.float32)
        state, _ = strategy.tell(tell_key, candidates, fitness, state, params)
    log(f"CMA-ES: {used // population} generations of {population}, best {best_loss:.4f}")
    return TuneResult(
        method="cmaes",
        unit=best_unit,
        training_loss=best_loss,
        simulations=used,
        wall_time_s=time.perf_counter() - start,
        history=history,
    )


def tune_tpe(
    problem: Problem, config: TuningConfig, log=print, seed: int | None = None
) -> TuneResult:
    """Optuna's TPE sampler on the log-space box (module doc)."""
    import optuna

    start = time.perf_counter()
    method = config.method
    k = len(config.tuned)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(
        seed=_seed(config, seed), constant_liar=True, n_startup_trials=min(16, method.budget)
    )
    study = optuna.create_study(direction="minimize", sampler=sampler)
    space = {f"u{i}": optuna.distributions.FloatDistribution(0.0, 1.0) for i in range(k)}
    # The first point is the initial gains (as CMA-ES's mean and the gradient's start).
    study.enqueue_trial(
        {f"u{i}": float(u) for i, u in enumerate(problem.parametrisation.unit_of(config.initial))}
    )
    best_loss, best_unit, used, history = np.inf, None, 0, []
    while used < method.budget:
        n = min(method.population, method.budget - used)
        trials = [study.ask(space) for _ in range(n)]
        units = np.asarray([[t.params[f"u{i}"] for i in range(k)] for t in trials])
        values = _padded_losses(problem, units, method.population)
        for offset, (trial, value) in enumerate(zip(trials, values, strict=True)):
            if np.isfinite(value):
                study.tell(trial, float(value))
            else:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
            if value < best_loss:
                best_loss, best_unit = float(value), units[offset]
            history.append(
                {"simulations": used + offset + 1, "loss": float(value), "kind": "candidate"}
            )
            history.append({"simulations": used + offset + 1, "loss": best_loss, "kind": "best"})
        used += n
    if best_unit is None:
        best_unit = problem.parametrisation.unit_of(config.initial)
    log(f"TPE: {used} points, best training loss {best_loss:.4f}")
    return TuneResult(
        method="tpe",
        unit=np.asarray(best_unit),
        training_loss=best_loss,
        simulations=used,
        wall_time_s=time.perf_counter() - start,
        history=history,
    )


def gradient_check(problem: Problem, config: TuningConfig, unit, steps=(1e-2, 1e-3)) -> list[dict]:
    """The gradient tuner's gradient at the point u against central differences of the
    exact training loss, per tuned gain, in the tuner's own coordinates theta = logit(u).

    The gradient is that of the loss the tuner descends (relaxed at the schedule's last
    temperature, exact without one); each difference (L(theta + h e_i) - L(theta - h e_i))
    / 2h is of the exact loss, for every h in `steps`. Returns, per gain: `gain`,
    `gradient`, `central_difference` {h: value}, `relative_error` {h: |g - d| / |d|} and
    `flat` (|d| below 1e-3 of the largest: the loss does not depend on the gain there, so
    no relative error is meaningful).
    """
    parametrisation = problem.parametrisation
    unit = np.clip(np.asarray(unit, np.float64), 1e-6, 1 - 1e-6)
    theta = jnp.asarray(logit(unit), problem.dtype)
    temperatures = config.method.temperatures
    batch = problem.training.with_temperature(temperatures[-1] if temperatures else None)

    # The tuner's own compiled program (no new compile when the tuner ran on this batch).
    value = np.asarray(value_and_gradient(theta, batch, parametrisation, problem.weights)[1])
    k = len(config.tuned)
    differences = {}
    for h in steps:
        shifts = np.concatenate([np.eye(k), -np.eye(k)]) * h
        thetas = np.asarray(theta)[None, :] + shifts
        units = 1 / (1 + np.exp(-thetas))
        losses = np.concatenate(
            [
                _padded_losses(
                    problem, units[i : i + config.method.population], config.method.population
                )
                for i in range(0, len(units), config.method.population)
            ]
        )
        differences[h] = (losses[:k] - losses[k:]) / (2 * h)
    largest = max(float(np.max(np.abs(d))) for d in differences.values())
    out = []
    for i, name in enumerate(config.tuned):
        central = {str(h): float(d[i]) for h, d in differences.items()}
        out.append(
            {
                "gain": name,
                "gradient": float(value[i]),
                "central_difference": central,
                "relative_error": {
                    str(h): float(abs(value[i] - d[i]) / abs(d[i])) if d[i] != 0 else None
                    for h, d in differences.items()
                },
                "flat": all(abs(v) < 1e-3 * largest for v in central.values()),
            }
        )
    return out


TUNERS = {
    "gradient": tune_gradient,
    "random": tune_random,
    "cmaes": tune_cmaes,
    "tpe": tune_tpe,
}
