"""Optuna's GPSampler made a function of (seed, iteration, finished trials).

The stock sampler carries two pieces of state from one proposal to the next: its random generator
(acquisition optimisation's starting points, QMC seeds) and the last kernel fit (the next fit's initial
value). A fresh sampler loaded with the same history therefore proposes something else than the
sampler that lived through the study. This one reseeds both generators from (study seed, iteration)
before every proposal and fits the kernel from its default start, so a resumed, replayed or re-run
study proposes exactly what an unkilled one would have. The iteration is the count of earlier trials
that were not interrupted (a trial killed mid-way is marked ``interrupted`` and its iteration rerun).
"""

from __future__ import annotations

import optuna
from optuna.samplers import GPSampler

from learn.seeds import derived_seed
from twincell.errors import TwincellError


__all__ = ["DeterministicGPSampler", "iteration_of"]


def iteration_of(study, trial) -> int:
    """Trials before this one that were not interrupted: the iteration this trial runs."""
    return sum(1 for t in study.get_trials(deepcopy=False)
               if t.number < trial.number and not t.user_attrs.get("interrupted"))


class DeterministicGPSampler(GPSampler):
    """GPSampler (log-EI) whose proposal depends only on (seed, iteration, finished trials)."""

    def __init__(self, seed: int, n_startup_trials: int = 7) -> None:
        super().__init__(seed=seed, n_startup_trials=n_startup_trials)
        for attr in ("_rng", "_gprs_cache_list", "_independent_sampler"):
            if not hasattr(self, attr):
                raise TwincellError(f"optuna {optuna.__version__}'s GPSampler has no {attr}; the deterministic tuner "
                                    "was written against optuna 5.1: pip install 'optuna==5.1.*'")
        self._base_seed = seed

    def _reset(self, study, trial, salt: int) -> None:
        k = iteration_of(study, trial)
        self._rng.rng.seed(derived_seed(self._base_seed, k, salt))
        self._gprs_cache_list = None  # fit the kernel from its default start, not from the last fit
        self._constraints_gprs_cache_list = None
        independent = getattr(self._independent_sampler, "_rng", None)
        if independent is not None:
            independent.rng.seed(derived_seed(self._base_seed, k, salt, 1))

    def sample_relative(self, study, trial, search_space):
        self._reset(study, trial, 0)
        return super().sample_relative(study, trial, search_space)

    def sample_independent(self, study, trial, param_name, param_distribution):
        self._reset(study, trial, 1 + sum(map(ord, param_name)))
        return super().sample_independent(study, trial, param_name, param_distribution)
