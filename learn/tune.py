"""Bayesian optimisation of the planner's reward parameters D_T, D_F and D_S (paper §3.5, §4.2.1).

Each trial trains adaptive PPO for every chosen task with the trial's parameters and a seed derived
from the study seed and the trial's iteration, evaluates the policies, and scores them with

    Y_BO = ω1·R_success + ω2·R_overtime + ω3·R_collide,   ω = (−1, 0.5, 5), averaged over the tasks

(lower is better). The first 7 iterations are a Latin-hypercube design spread evenly over the box
(each parameter takes 7 evenly spaced levels); after them Optuna's GPSampler (Gaussian process,
log expected improvement) proposes. The study stops when three successive BO iterations lie within
5 % of (max − min) of all values so far, or after ``trials`` iterations.

Multi-fidelity (``short_steps``): every trial first trains ``short_steps`` cell steps per task and is
evaluated; only a promising one — successive halving's rule: its short value ranks in the best
1/η of all short values so far — continues (warm-started from its short policies) to ``steps``. A trial
that is not promoted keeps its short value, which is pessimistic (more training only helps), so the
GP learns that region is bad without paying for the full run.

Determinism: the pure functions below (``y_bo``, ``initial_design``, ``converged``, ``promote``,
``derived_seed``) carry no state. ``DeterministicGPSampler`` reseeds its random state from (study seed,
iteration) before every proposal and fits the GP from scratch, so a proposal is a function of the
seed, the iteration and the finished trials only — which is what makes a killed study resume with the
parameters an unkilled run would have had (a fresh stock GPSampler does not: it carries its random
state and its last kernel fit from one proposal to the next). The study lives in an append-only Optuna
JournalStorage file; a trial left running by a kill is marked failed (``interrupted``) on resume and its
iteration is run again.
"""

from __future__ import annotations

import json
import math
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from learn.seeds import derived_seed
from twincell.errors import ConfigError, TwincellError, UnknownNameError, check_keys
from twincell.spec import TASK_NAMES, CellSpec, PlannerParams

__all__ = [
    "PARAMS", "ZONE", "TUNE_FORMAT", "SearchSpace", "Weights", "TuneConfig", "TrialSpec", "StudyMismatch",
    "y_bo", "mean_metrics", "initial_design", "converged", "promote", "derived_seed", "within_of_best",
    "DeterministicGPSampler", "distributions", "train_and_evaluate", "open_study", "tune", "study_summary", "load_summary", "replay_trial",
]

TUNE_FORMAT = 1  # version of the study record kept in the journal's study attributes
STUDY_NAME = "twincell-tune"
PARAMS = ("D_T", "D_F", "D_S")
ZONE = "task_zone"  # the optional fourth dimension (``SearchSpace.task_zone``)
METRICS = ("success_rate", "overtime_rate", "collision_rate")


# -- configuration ------------------------------------------------------------------------------
def _check_range(name: str, value: Any) -> tuple[float, float]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise ConfigError(f"range of {name} must be two finite numbers (low, high), got {value!r}")
    low, high = float(value[0]), float(value[1])
    if not low < high:
        raise ConfigError(f"range of {name} is inverted or empty: low {low} must be below high {high}")
    return low, high


@dataclass(frozen=True)
class SearchSpace:
    """The box the tuner searches (the paper's §4.2.1 ranges). D_T, D_F in metres; D_S per step.

    ``task_zone`` (metres; None: not tuned) adds the radius of ``planning.adaptive``'s task zone as a fourth
    dimension: within it of the stage's manipulation point the switch distance is D_F rather than D_T, and 0
    is the paper's switch."""

    D_T: tuple[float, float] = (0.1, 0.4)
    D_F: tuple[float, float] = (0.1, 0.4)
    D_S: tuple[float, float] = (0.02, 0.05)
    task_zone: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        for name in self.names:
            object.__setattr__(self, name, _check_range(name, getattr(self, name)))
        if self.D_T[0] <= 0 or self.D_T[1] >= 2:
            raise ConfigError(f"D_T must lie in (0, 2) m, got range {self.D_T}")
        if self.D_F[0] <= 0:
            raise ConfigError(f"D_F must be a positive distance, got range {self.D_F}")
        if self.D_S[0] <= 0 or self.D_S[1] > 0.1:
            raise ConfigError(f"D_S must lie in (0, 0.1], got range {self.D_S}")
        if self.task_zone is not None and (self.task_zone[0] < 0 or self.task_zone[1] > 1):
            raise ConfigError(f"task_zone (a radius) must lie in [0, 1] m, got range {self.task_zone}")

    @property
    def names(self) -> tuple[str, ...]:
        """The dimensions searched: ``PARAMS``, and ``task_zone`` where a range is given for it."""
        return PARAMS + (ZONE,) if self.task_zone is not None else PARAMS

    @classmethod
    def parse(cls, overrides: Sequence[str]) -> "SearchSpace":
        """``["D_T=0.2:0.35", "task_zone=0:0.3", ...]`` → a space with those ranges replaced (or added)."""
        ranges: dict[str, tuple[float, float]] = {}
        for item in overrides:
            name, _, text = item.partition("=")
            if name not in PARAMS + (ZONE,):
                raise UnknownNameError("parameter", name, PARAMS + (ZONE,))
            low, sep, high = text.partition(":")
            try:
                ranges[name] = (float(low), float(high)) if sep else None  # type: ignore[assignment]
            except ValueError:
                ranges[name] = None  # type: ignore[assignment]
            if ranges[name] is None:
                raise ConfigError(f"range {item!r}: expected NAME=LOW:HIGH with numbers, e.g. D_T=0.1:0.4")
        return cls(**ranges)

    def bounds(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in self.names])

    def to_dict(self) -> dict:
        """The ranges (``task_zone`` only where searched, so a study from before it keeps its identity)."""
        return {n: list(getattr(self, n)) for n in self.names}


def _check_number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"weight {name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Weights:
    """ω1, ω2, ω3 of Eq. 19 (the paper's −1, 0.5, 5)."""

    success: float = -1.0
    overtime: float = 0.5
    collide: float = 5.0

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _check_number(f.name, getattr(self, f.name)))

    @classmethod
    def parse(cls, texts: Sequence[str]) -> "Weights":
        if len(texts) != 3:
            raise ConfigError(f"--weights takes three numbers (success overtime collide), got {len(texts)}")
        values = []
        for name, text in zip(("success", "overtime", "collide"), texts):
            try:
                values.append(float(text))
            except ValueError:
                raise ConfigError(f"weight {name} must be a number, got {text!r}") from None
        return cls(*values)


@dataclass(frozen=True)
class TuneConfig:
    tasks: tuple[str, ...] = TASK_NAMES
    space: SearchSpace = field(default_factory=SearchSpace)
    weights: Weights = field(default_factory=Weights)
    trials: int = 20  # at most this many iterations (failed ones count)
    steps: int = 300_000  # cell steps per task of a fully trained trial
    short_steps: int | None = None  # multi-fidelity: cell steps per task of every trial's first stage
    eta: int = 3  # successive halving: a short trial continues when it ranks in the best 1/eta
    episodes: int = 200  # evaluation episodes per task
    eval_seed: int = 0  # the evaluation episodes (the same for every trial: common random numbers)
    seed: int = 0
    n_initial: int = 7
    window: int = 3
    tolerance: float = 0.05
    obstacle: str = "plate"
    motion: str = "1d"
    n_envs: int = 64
    # The switch trials train and score on: the paper's (0), as the BO of §3.5 tuned it; a positive
    # radius tunes D_T, D_F, D_S for the task zone of ``planning.adaptive`` instead (``space.task_zone``:
    # the radius is tuned too).
    task_zone: float = 0.0
    # Tuning on recorded worlds (``learn.tune_worlds``): the LOG#EPISODE names every trial re-runs, with the
    # shipped policies (or ``policy``), instead of training; empty: the training study of §3.5.
    worlds: tuple[str, ...] = ()
    policy: str | None = None

    def __post_init__(self) -> None:
        tasks = tuple(self.tasks)
        if not tasks:
            raise ConfigError("tune needs at least one task")
        for t in tasks:
            if t not in TASK_NAMES:
                raise UnknownNameError("task", t, TASK_NAMES)
        if len(set(tasks)) != len(tasks):
            raise ConfigError(f"a task is named twice in {list(tasks)}")
        object.__setattr__(self, "tasks", tasks)
        object.__setattr__(self, "worlds", tuple(self.worlds))
        if self.policy is not None and (not self.worlds or len(tasks) != 1):
            raise ConfigError("--policy FILE tunes one task's given policy on recorded worlds (--worlds): name one "
                              "task, or leave --policy out for the shipped policies")
        if self.trials < 1:
            raise ConfigError(f"--trials must be at least 1, got {self.trials}")
        if self.steps < 1000:
            raise ConfigError(f"--steps-per-trial must be at least 1,000 cell steps, got {self.steps}")
        if self.short_steps is not None and not 1000 <= self.short_steps < self.steps:
            raise ConfigError(f"--short-steps must be at least 1,000 and below --steps-per-trial ({self.steps}), "
                              f"got {self.short_steps}")
        if self.eta < 2:
            raise ConfigError(f"eta must be at least 2, got {self.eta}")
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be at least 1, got {self.episodes}")
        if self.n_initial < 1 or self.window < 2:
            raise ConfigError(f"n_initial must be ≥ 1 and window ≥ 2, got {self.n_initial}, {self.window}")
        if not 0 < self.tolerance < 1:
            raise ConfigError(f"tolerance must lie in (0, 1), got {self.tolerance}")
        if self.space.task_zone is not None and self.task_zone:
            raise ConfigError(f"--task-zone {self.task_zone} fixes the zone's radius and --range task_zone=... tunes it; "
                              "give one of them")

    def to_dict(self) -> dict:
        out = asdict(self)
        out["tasks"] = list(self.tasks)
        out["space"] = self.space.to_dict()
        out["worlds"] = list(self.worlds)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "TuneConfig":
        check_keys(cls, data, "tune")
        data = dict(data)
        if "space" in data:
            check_keys(SearchSpace, data["space"], "search space")
            data["space"] = SearchSpace(**{k: tuple(v) for k, v in data["space"].items()})
        if "weights" in data:
            check_keys(Weights, data["weights"], "weights")
            data["weights"] = Weights(**data["weights"])
        if "tasks" in data:
            data["tasks"] = tuple(data["tasks"])
        if "worlds" in data:
            data["worlds"] = tuple(data["worlds"])
        return cls(**data)

    def identity(self) -> dict:
        """What a resumed study must share with the stored one (``trials`` may grow)."""
        out = self.to_dict()
        out.pop("trials")
        return out


# -- the pure core ------------------------------------------------------------------------------
def mean_metrics(per_task: dict[str, dict]) -> dict[str, float]:
    """Success, overtime and collision rates averaged over the tasks (the paper averages over five)."""
    return {m: float(np.mean([row[m] for row in per_task.values()])) for m in METRICS}


def y_bo(metrics: dict, weights: Weights = Weights()) -> float:
    """Eq. 19 on one set of rates: lower is better."""
    return (weights.success * metrics["success_rate"] + weights.overtime * metrics["overtime_rate"]
            + weights.collide * metrics["collision_rate"])


def initial_design(space: SearchSpace, n: int = 7, seed: int = 0) -> list[dict[str, float]]:
    """``n`` points spread evenly over the box: a centred Latin hypercube (each parameter's range cut
    into n equal strata, one point at the centre of each), its permutations chosen by centred-discrepancy
    optimisation from a generator seeded by ``seed``."""
    from scipy.stats import qmc

    unit = qmc.LatinHypercube(d=len(space.names), scramble=False, optimization="random-cd",
                              rng=np.random.default_rng(seed)).random(n)
    points = qmc.scale(unit, *space.bounds().T)
    return [{name: float(round(v, 6)) for name, v in zip(space.names, row)} for row in points]


def converged(values: Sequence[float], n_initial: int = 7, window: int = 3, tolerance: float = 0.05) -> bool:
    """The paper's rule: the last ``window`` values (all BO iterations, after the initial design) lie
    within ``tolerance`` × (max − min) of every value so far."""
    if len(values) < n_initial + window:
        return False
    last = values[-window:]
    spread = max(values) - min(values)
    return max(last) - min(last) <= tolerance * spread


def promote(value: float, competing: Sequence[float], eta: int = 3) -> bool:
    """Successive halving's promotion rule (as Optuna's SuccessiveHalvingPruner applies it, lower is
    better): ``value`` goes on when it ranks in the best ``len(competing) // eta`` of ``competing``
    (which includes ``value``), or is the best while there are fewer than ``eta``."""
    ranked = sorted(competing)
    k = max(len(ranked) // eta - 1, 0)
    return value <= ranked[k]


def within_of_best(values: Sequence[float], best: float, fraction: float = 0.05) -> int | None:
    """How many evaluations until the best-so-far is within ``fraction`` of ``best`` (1-based)."""
    running = math.inf
    for i, v in enumerate(values):
        running = min(running, v)
        if abs(running - best) <= fraction * abs(best):
            return i + 1
    return None


# -- the sampler --------------------------------------------------------------------------------
def DeterministicGPSampler(seed: int, n_startup_trials: int = 7):
    """Optuna's GPSampler, reseeded from (seed, iteration) before each proposal, no kernel cache."""
    from learn.tune_sampler import DeterministicGPSampler as cls

    return cls(seed, n_startup_trials)


def distributions(space: SearchSpace) -> dict:
    from optuna.distributions import FloatDistribution

    return {n: FloatDistribution(*getattr(space, n)) for n in space.names}


# -- one trial ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrialSpec:
    """One stage of one trial: what to train and evaluate. ``init`` maps a task to the policy to
    continue from (the trial's short stage), ``steps`` counts cell steps per task of this stage."""

    params: dict[str, float]
    iteration: int
    stage: str  # "short" or "full"
    seed: int
    steps: int
    tasks: tuple[str, ...]
    episodes: int
    eval_seed: int
    out_dir: str
    obstacle: str = "plate"
    motion: str = "1d"
    n_envs: int = 64
    task_zone: float = 0.0
    init: dict[str, str] = field(default_factory=dict)
    progress: bool = False  # a training bar per task: how it looks, not what it computes
    worlds: tuple[str, ...] = ()  # recorded worlds to re-run instead of training (``learn.tune_worlds``)
    policy: str | None = None


TrialFn = Callable[[TrialSpec], dict]


def zone_of(spec: TrialSpec) -> float:
    """The task zone's radius a trial runs: its tuned one where the study searches it, else the study's own."""
    return float(spec.params.get(ZONE, spec.task_zone))


def train_and_evaluate(spec: TrialSpec) -> dict:
    """Train adaptive PPO in the kinematic cell for each task, evaluate it in the kinematic cell.

    Returns ``{"tasks": {task: metrics}, "policies": {task: path}, "train_steps": n, "eval_steps": n,
    "wall_s": s}``."""
    import torch

    from learn.envs import EnvConfig
    from learn.evaluate import evaluate_kinematic
    from learn.train import TrainConfig, train

    torch.set_num_threads(1)
    per_task, policies, train_steps, eval_steps, wall = {}, {}, 0, 0, 0.0
    for task in spec.tasks:
        env = EnvConfig(spec=CellSpec(task=task, obstacle=spec.obstacle, motion=spec.motion),
                        planner=PlannerParams(d_t=spec.params["D_T"], d_f=spec.params["D_F"], d_s=spec.params["D_S"],
                                              task_zone=zone_of(spec), zone_floor=spec.params["D_F"]))
        config = TrainConfig(env=env, steps=spec.steps, seed=spec.seed, n_envs=spec.n_envs,
                             checkpoint_every=spec.steps + 1, init=spec.init.get(task))
        summary = train(config, Path(spec.out_dir) / task, progress=spec.progress, command="twincell tune")
        evaluation = evaluate_kinematic(summary["policy"], env, episodes=spec.episodes, seed=spec.eval_seed)
        per_task[task] = {k: evaluation[k] for k in ("episodes", *METRICS, "mean_steps")}
        policies[task] = summary["policy"]
        train_steps += summary["cell_steps"]
        eval_steps += int(evaluation.get("cell_steps", 0))
        wall += summary["wall_clock_s"]
    return {"tasks": per_task, "policies": policies, "train_steps": train_steps, "eval_steps": eval_steps,
            "wall_s": round(wall, 1)}


def _specs(config: TuneConfig, params: dict, iteration: int, root: Path) -> tuple[TrialSpec, TrialSpec | None]:
    """The trial's first stage and, for multi-fidelity, the continuation (``init`` filled in later)."""
    base = dict(params=params, iteration=iteration, tasks=config.tasks, episodes=config.episodes,
                eval_seed=config.eval_seed, obstacle=config.obstacle, motion=config.motion, n_envs=config.n_envs,
                task_zone=config.task_zone, worlds=config.worlds, policy=config.policy)
    folder = root / f"iter_{iteration:03d}"
    if config.short_steps is None:
        return TrialSpec(stage="full", seed=derived_seed(config.seed, iteration, 0), steps=config.steps,
                         out_dir=str(folder / "full"), **base), None
    short = TrialSpec(stage="short", seed=derived_seed(config.seed, iteration, 0), steps=config.short_steps,
                      out_dir=str(folder / "short"), **base)
    full = TrialSpec(stage="full", seed=derived_seed(config.seed, iteration, 1),
                     steps=config.steps - config.short_steps, out_dir=str(folder / "full"), **base)
    return short, full


def _check_result(result: Any, spec: TrialSpec) -> dict:
    if not isinstance(result, dict) or not isinstance(result.get("tasks"), dict):
        raise TwincellError(f"trial function returned {type(result).__name__}, expected a dict with 'tasks'")
    missing = [t for t in spec.tasks if t not in result["tasks"]]
    if missing:
        raise TwincellError(f"trial function returned no metrics for {missing}")
    return result


def run_trial(config: TuneConfig, params: dict, iteration: int, root: Path, trial_fn: TrialFn,
              short_values: Sequence[float], fidelity: str | None = None, progress: bool = False) -> dict:
    """Run one trial, both stages where it is promoted. ``short_values``: the short-stage values of the
    earlier trials (the competitors for promotion). ``fidelity`` forces the logged decision (replay);
    ``progress`` shows each training's bar."""
    short, full = _specs(config, params, iteration, root)
    short, full = replace(short, progress=progress), full and replace(full, progress=progress)
    first = _check_result(trial_fn(short), short)
    record = {"iteration": iteration, "params": params, "seed": short.seed,
              "train_steps": int(first.get("train_steps", 0)), "eval_steps": int(first.get("eval_steps", 0)),
              "wall_s": float(first.get("wall_s", 0.0))}
    metrics = {"tasks": first["tasks"], **mean_metrics(first["tasks"])}
    value = y_bo(metrics, config.weights)
    if full is None:
        return {**record, "fidelity": "full", "metrics": metrics, "value": value}
    record.update(short_metrics=metrics, short_value=value)
    go_on = promote(value, [*short_values, value], config.eta) if fidelity is None else fidelity == "full"
    if not go_on:
        return {**record, "fidelity": "short", "metrics": metrics, "value": value}
    full = replace(full, init=dict(first.get("policies", {})))
    second = _check_result(trial_fn(full), full)
    metrics = {"tasks": second["tasks"], **mean_metrics(second["tasks"])}
    record["train_steps"] += int(second.get("train_steps", 0))
    record["eval_steps"] += int(second.get("eval_steps", 0))
    record["wall_s"] += float(second.get("wall_s", 0.0))
    return {**record, "full_seed": full.seed, "fidelity": "full", "metrics": metrics,
            "value": y_bo(metrics, config.weights)}


# -- the study ----------------------------------------------------------------------------------
class StudyMismatch(ConfigError):
    """The storage file holds another study than the one asked for."""

    def __init__(self, path: str, what: str, stored: Any, asked: Any) -> None:
        super().__init__(f"storage {path} holds a tune study with {what} {stored!r}, but this run asks for {asked!r}; "
                         "pass the same options to resume it, or another --storage for a new study")


def _journal(path: Path):
    import optuna
    from optuna.storages.journal import JournalFileBackend

    if path.exists() and path.stat().st_size:
        with open(path, "rb") as f:
            head = f.readline()
        try:
            json.loads(head)
        except ValueError:
            raise ConfigError(f"{path} is not an Optuna journal file (first line is not JSON); "
                              "pass another --storage") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    except Exception as e:  # a journal whose records Optuna cannot apply
        raise ConfigError(f"{path} could not be read as an Optuna journal ({e}); pass another --storage") from None


def open_study(config: TuneConfig, storage: str | Path, create: bool = True):
    """Open (or create) the study in ``storage``; refuse a file that holds another study."""
    import optuna

    path = Path(storage)
    journal = _journal(path)
    names = [s.study_name for s in optuna.study.get_all_study_summaries(journal)]
    if names and STUDY_NAME not in names:
        raise ConfigError(f"storage {path} holds studies {names}, not a twincell tune study; pass another --storage")
    sampler = DeterministicGPSampler(config.seed, n_startup_trials=config.n_initial)
    if STUDY_NAME in names:
        study = optuna.load_study(study_name=STUDY_NAME, storage=journal, sampler=sampler)
        stored = study.user_attrs.get("twincell_tune")
        if not isinstance(stored, dict) or "format" not in stored:
            raise ConfigError(f"storage {path} has a study named {STUDY_NAME!r} without twincell's record")
        if stored["format"] != TUNE_FORMAT:
            raise ConfigError(f"storage {path} was written in tune format {stored['format']}; this twincell reads "
                              f"format {TUNE_FORMAT}")
        asked = config.identity()
        for key, value in stored["config"].items():
            if asked.get(key) != value:
                raise StudyMismatch(str(path), key, value, asked.get(key))
        return study
    if not create:
        raise ConfigError(f"storage {path} holds no tune study")
    study = optuna.create_study(study_name=STUDY_NAME, storage=journal, sampler=sampler, direction="minimize")
    study.set_user_attr("twincell_tune", {"format": TUNE_FORMAT, "config": config.identity()})
    return study


def config_of_study(storage: str | Path) -> TuneConfig:
    """The configuration a stored study was run with (``trials`` set to its iterations so far)."""
    import optuna

    path = Path(storage)
    if not path.exists():
        raise ConfigError(f"no study file {path}")
    journal = _journal(path)
    try:
        study = optuna.load_study(study_name=STUDY_NAME, storage=journal)
    except KeyError:
        raise ConfigError(f"storage {path} holds no twincell tune study") from None
    stored = study.user_attrs.get("twincell_tune") or {}
    if stored.get("format") != TUNE_FORMAT:
        raise ConfigError(f"storage {path}: tune format {stored.get('format')!r}, expected {TUNE_FORMAT}")
    return TuneConfig.from_dict({**stored["config"], "trials": max(1, len(study.trials))})


def _mark_interrupted(study) -> list[int]:
    from optuna.trial import TrialState

    marked = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study._storage.set_trial_user_attr(t._trial_id, "interrupted", True)
        study.tell(t.number, state=TrialState.FAIL)
        marked.append(t.number)
    return marked


def _finished(study) -> list:
    """Finished, non-interrupted trials in iteration order."""
    from optuna.trial import TrialState

    return [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.FAIL))
            if not t.user_attrs.get("interrupted")]


def _values(trials) -> list[float]:
    from optuna.trial import TrialState

    return [t.value for t in trials if t.state == TrialState.COMPLETE]


def tune(config: TuneConfig, storage: str | Path, trial_fn: TrialFn = train_and_evaluate,
         progress: Callable[[dict], None] | None = None, bars: bool = False) -> dict:
    """Run (or resume) the study serially; returns ``study_summary``. ``progress`` gets each trial's
    record; ``bars`` shows a bar over the trials and one inside each training."""
    from optuna.trial import TrialState
    from tqdm import tqdm

    study = open_study(config, storage)
    _mark_interrupted(study)
    root = Path(str(storage) + ".trials")
    design = initial_design(config.space, config.n_initial, config.seed)
    dists = distributions(config.space)
    bar = tqdm(total=config.trials, initial=len(_finished(study)), desc="tune", unit="trial", disable=not bars)
    while True:
        done = _finished(study)
        values = _values(done)
        k = len(done)
        bar.n = k
        bar.refresh()
        if k >= config.trials or converged(values, config.n_initial, config.window, config.tolerance):
            break
        # a run killed between enqueueing and asking left its point waiting: that is this iteration's point
        waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
        if k < config.n_initial and not waiting:
            study.enqueue_trial(design[k], user_attrs={"design": "initial"})
        trial = study.ask()
        trial.set_user_attr("iteration", k)
        params = {n: trial.suggest_float(n, d.low, d.high) for n, d in dists.items()}
        short_values = [t.user_attrs["short_value"] for t in done if "short_value" in t.user_attrs]
        try:
            record = run_trial(config, params, k, root, trial_fn, short_values, progress=bars)
        except Exception as e:  # a crashed trial is logged as failed, with its error, and the study goes on
            trial.set_user_attr("error", f"{type(e).__name__}: {e}")
            trial.set_user_attr("traceback", traceback.format_exc()[-4000:])
            study.tell(trial, state=TrialState.FAIL)
            if progress:
                progress({"iteration": k, "params": params, "error": f"{type(e).__name__}: {e}"})
            continue
        for key, value in record.items():
            if key not in ("params", "value"):
                trial.set_user_attr(key, value)
        study.tell(trial, record["value"])
        if progress:
            progress(record)
    bar.close()
    return study_summary(study, config)


def _trial_row(t) -> dict:
    from optuna.trial import TrialState

    row = {"number": t.user_attrs.get("iteration", t.number), "optuna_number": t.number,
           "params": {n: t.params[n] for n in PARAMS + (ZONE,) if n in t.params}, "state": t.state.name,
           "value": t.value if t.state == TrialState.COMPLETE else None}
    for key in ("fidelity", "metrics", "short_value", "short_metrics", "seed", "full_seed", "train_steps",
                "eval_steps", "wall_s", "error", "design"):
        if key in t.user_attrs:
            row[key] = t.user_attrs[key]
    return row


def study_summary(study, config: TuneConfig) -> dict:
    """The ``--json`` answer: every iteration, the best full-fidelity trial, and the study's figures."""
    trials = [_trial_row(t) for t in _finished(study)]
    complete = [r for r in trials if r["value"] is not None]
    values = [r["value"] for r in complete]
    candidates = [r for r in complete if r.get("fidelity", "full") == "full"] or complete
    best = min(candidates, key=lambda r: r["value"]) if candidates else None
    return {
        "trials": trials,
        "best": best,
        "converged": converged(values, config.n_initial, config.window, config.tolerance),
        "evaluations": len(trials),
        "evaluations_to_within_5pct": within_of_best(values, best["value"]) if best else None,
        "train_steps": sum(r.get("train_steps", 0) for r in trials),
        "eval_steps": sum(r.get("eval_steps", 0) for r in trials),
        "config": config.to_dict(),
    }


# -- replay -------------------------------------------------------------------------------------
def load_summary(storage: str | Path) -> dict:
    """``study_summary`` of a stored study, without running anything (serial or Ray)."""
    import optuna

    config = config_of_study(storage)
    study = optuna.load_study(study_name=STUDY_NAME, storage=_journal(Path(storage)))
    return study_summary(study, config)


def replay_trial(storage: str | Path, iteration: int, trial_fn: TrialFn = train_and_evaluate,
                 out_dir: str | Path | None = None) -> dict:
    """Re-train and re-evaluate logged iteration ``iteration`` with its logged parameters, seed and
    fidelity, and compare its metrics with the logged ones."""
    import optuna

    config = config_of_study(storage)
    study = optuna.load_study(study_name=STUDY_NAME, storage=_journal(Path(storage)))
    rows = {t.user_attrs.get("iteration", t.number): t for t in _finished(study)}
    if iteration not in rows:
        raise ConfigError(f"study {storage} has no finished iteration {iteration}; it has {sorted(rows)}")
    logged = rows[iteration]
    if logged.state.name != "COMPLETE":
        raise ConfigError(f"iteration {iteration} of {storage} failed ({logged.user_attrs.get('error')}); "
                          "nothing to compare")
    params = {n: logged.params[n] for n in config.space.names}
    root = Path(out_dir) if out_dir else Path(str(storage) + ".replay")
    record = run_trial(config, params, iteration, root, trial_fn, [], fidelity=logged.user_attrs.get("fidelity"))
    logged_metrics = logged.user_attrs["metrics"]
    diffs = {}
    for task, row in logged_metrics["tasks"].items():
        for m in METRICS:
            if row[m] != record["metrics"]["tasks"][task][m]:
                diffs[f"{task}.{m}"] = {"logged": row[m], "replayed": record["metrics"]["tasks"][task][m]}
    return {"iteration": iteration, "params": params, "match": not diffs and logged.value == record["value"],
            "logged_value": logged.value, "replayed_value": record["value"], "differences": diffs,
            "logged_metrics": logged_metrics, "replayed_metrics": record["metrics"]}
