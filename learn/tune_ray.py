"""``twincell tune --ray ADDRESS``: the same study, its trials run in parallel on a Ray cluster.

Ray Tune drives the trials; Optuna's GPSampler (the same deterministic wrapper as the serial study)
proposes through ``OptunaSearch``, which also evaluates the 7 initial points first
(``points_to_evaluate``). Each trial is one training per task after another, and declares
``cpus_per_trial`` CPUs. Multi-fidelity is Ray's ASHA scheduler with one rung: every trial reports its
short-stage value, ASHA stops those outside the best 1/η, the others go on to the full stage. The
paper's convergence rule stops the experiment (checked on the trials in the order they complete).
When it is done, every trial is written to the study's journal file in iteration order, with the same
records as a serial study, so ``--json``, the report and ``--replay`` read it alike.

What is reproducible: each trial's result, given its parameters and iteration (the seed is derived
from both), so ``--replay`` reproduces any trial exactly. What is not: which parameters the GP
proposes after the first ``concurrency`` trials, because they depend on which trials finished first;
nor, therefore, the sequence, the stopping point or the best. Use the serial mode for a study that
must re-run identically.
"""

from __future__ import annotations

import os
from pathlib import Path

from learn.tune import (STUDY_NAME, DeterministicGPSampler, TrialFn, TuneConfig, _check_result, _specs,
                        converged, distributions, initial_design, mean_metrics, open_study, study_summary,
                        train_and_evaluate, y_bo)
from twincell.errors import DependencyNotInstalled, TwincellError

__all__ = ["tune_ray"]

ITERATION_KEY = "_iteration"


def _import_ray():
    try:
        import ray
        from ray import tune
    except ImportError as e:
        raise DependencyNotInstalled(f"--ray needs Ray Tune ({e}): pip install 'ray[tune]==2.60.*'") from None
    return ray, tune


def _trainable(params: dict, *, config_dict: dict, root: str, trial_fn: TrialFn) -> None:
    """One Ray trial: the short stage (reported as rung 1), then, unless ASHA stops it, the full one."""
    import dataclasses

    from ray import tune

    config = TuneConfig.from_dict(config_dict)
    k = int(params[ITERATION_KEY])
    values = {n: float(params[n]) for n in config.space.names}
    first_spec, full_spec = _specs(config, values, k, Path(root))
    first = _check_result(trial_fn(first_spec), first_spec)
    metrics = {"tasks": first["tasks"], **mean_metrics(first["tasks"])}
    value = y_bo(metrics, config.weights)
    record = {"iteration": k, "seed": first_spec.seed, "train_steps": int(first.get("train_steps", 0)),
              "eval_steps": int(first.get("eval_steps", 0)), "wall_s": float(first.get("wall_s", 0.0))}
    if full_spec is None:
        tune.report({"y_bo": value, "fidelity": "full", "metrics": metrics, **record})
        return
    record.update(short_value=value, short_metrics=metrics)
    tune.report({"y_bo": value, "fidelity": "short", "metrics": metrics, **record})
    full_spec = dataclasses.replace(full_spec, init=dict(first.get("policies", {})))
    second = _check_result(trial_fn(full_spec), full_spec)
    metrics = {"tasks": second["tasks"], **mean_metrics(second["tasks"])}
    record["train_steps"] += int(second.get("train_steps", 0))
    record["eval_steps"] += int(second.get("eval_steps", 0))
    record["wall_s"] += float(second.get("wall_s", 0.0))
    tune.report({"y_bo": y_bo(metrics, config.weights), "fidelity": "full", "metrics": metrics,
                 "full_seed": full_spec.seed, **record})


def tune_ray(config: TuneConfig, address: str, storage: str | Path, trial_fn: TrialFn = train_and_evaluate,
             cpus_per_trial: float = 1, concurrency: int | None = None, timeout_s: float | None = None) -> dict:
    """Run the study's trials on the Ray cluster at ``address``; log them to ``storage``; return the summary."""
    import optuna

    ray, tune = _import_ray()
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    study = open_study(config, storage)
    if study.trials:
        raise TwincellError(f"storage {storage} already holds {len(study.trials)} trials; a Ray study starts from an "
                            "empty file (resume it serially, without --ray, or pass another --storage)")

    class _NumberedSearch(OptunaSearch):
        """OptunaSearch that tells each trial its iteration (the Optuna trial number)."""

        def suggest(self, trial_id: str):
            suggestion = super().suggest(trial_id)
            if isinstance(suggestion, dict):
                suggestion = {**suggestion, ITERATION_KEY: self._ot_trials[trial_id].number}
            return suggestion

    finished: list[float] = []

    class _Convergence(tune.Callback):
        def on_trial_complete(self, iteration, trials, trial, **info):
            if trial.last_result and "y_bo" in trial.last_result:
                finished.append(float(trial.last_result["y_bo"]))

    class _Stop(tune.Stopper):
        def __call__(self, trial_id, result):
            return False

        def stop_all(self):
            return converged(finished, config.n_initial, config.window, config.tolerance)

    root = str(Path(str(storage) + ".trials").resolve())
    # Ray Tune keeps one trial pending at a time when a search algorithm proposes; as many as run at once
    # lets every free CPU start a trial without waiting for the previous one to have started.
    os.environ.setdefault("TUNE_MAX_PENDING_TRIALS_PG", str(concurrency or 64))
    ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": {
        k: v for k, v in os.environ.items() if k.startswith("TWINCELL_")}})
    try:
        searcher = _NumberedSearch(space=distributions(config.space), metric="y_bo", mode="min",
                                   sampler=DeterministicGPSampler(config.seed, config.n_initial),
                                   points_to_evaluate=initial_design(config.space, config.n_initial, config.seed))
        if concurrency:
            searcher = ConcurrencyLimiter(searcher, max_concurrent=concurrency)
        scheduler = (ASHAScheduler(time_attr="training_iteration", max_t=2, grace_period=1, reduction_factor=config.eta)
                     if config.short_steps is not None else None)
        trainable = tune.with_resources(
            tune.with_parameters(_trainable, config_dict=config.to_dict(), root=root, trial_fn=trial_fn),
            {"cpu": cpus_per_trial})
        tuner = tune.Tuner(
            trainable,
            tune_config=tune.TuneConfig(search_alg=searcher, scheduler=scheduler, metric="y_bo", mode="min",
                                        num_samples=config.trials, time_budget_s=timeout_s),
            run_config=tune.RunConfig(name="study", storage_path=str(Path(str(storage) + ".ray").resolve()),
                                      stop=_Stop(), callbacks=[_Convergence()], verbose=0,
                                      failure_config=tune.FailureConfig(max_failures=0)))
        results = tuner.fit()
    finally:
        ray.shutdown()
    dists = distributions(config.space)
    rows = []
    for result in results:
        params = {n: float(result.config[n]) for n in config.space.names}
        rows.append((int(result.config[ITERATION_KEY]), params, result))
    for k, params, result in sorted(rows, key=lambda r: r[0]):
        metrics = result.metrics or {}
        if result.error is not None or "y_bo" not in metrics:
            error = result.error
            attrs = {"iteration": k, "error": f"{type(error).__name__}: {error}"[:2000] if error else "no result"}
            study.add_trial(optuna.trial.create_trial(params=params, distributions=dists, user_attrs=attrs,
                                                      state=optuna.trial.TrialState.FAIL))
            continue
        attrs = {key: metrics[key] for key in ("iteration", "seed", "full_seed", "fidelity", "metrics", "short_value",
                                               "short_metrics", "train_steps", "eval_steps", "wall_s") if key in metrics}
        if k < config.n_initial:
            attrs["design"] = "initial"
        study.add_trial(optuna.trial.create_trial(params=params, distributions=dists, value=float(metrics["y_bo"]),
                                                  user_attrs=attrs))
    study.set_user_attr("mode", "ray")
    assert study.study_name == STUDY_NAME
    return study_summary(study, config)
