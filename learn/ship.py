"""Re-create the shipped policies: for each task, pre-train adaptive PPO in the kinematic cell, fine-tune
it in the SAPIEN twin, evaluate 200 fresh-seed episodes in the twin, and write ``learn/policies/``
with its manifest (the exact commands, cell steps, wall-clock and evaluation of each).

    python -m learn.ship --tasks all            # about 10-15 minutes a task on 2 cores
    python -m learn.ship --tasks pick_place --kinematic-steps 300000 --twin-steps 100000

The paper's baselines (Table 2) ship the same way under ``learn/policies/baselines/METHOD/``, trained in the
kinematic cell on both cores, with their learning curves beside them:

    python -m learn.ship --method ppo --tasks cube_push --kinematic-steps 2000000 --twin-steps 0
    python -m learn.ship --method ppo --tasks cube_push --from runs/cube_push_pure    # package a finished run

A finished run that started from the shipped file (``twincell train --init learn/policies/...``, a twin fine-tune)
ships as that file's recipe followed by the run's command.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from learn.fidelity import CellFidelity, add_fidelity_options, fidelity_from
from learn.policy import file_sha256
from learn.shipped import METHODS, method_dir, read_manifest, scenario_name
from twincell.spec import TASK_NAMES



def twincell_json(args: list[str], cwd: Path | None = None) -> dict:
    """``twincell ARGS`` (ARGS ending in ``--json``) in a subprocess of this interpreter: the JSON of its last output
    line; a failure exits with the command and the end of its stderr."""
    proc = subprocess.run([sys.executable, "-m", "twincell.cli", *args], capture_output=True, text=True, cwd=cwd)
    if proc.returncode != 0:
        sys.exit(f"`twincell {' '.join(args)}` failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def thin_curve(source: Path, target: Path, rows: int = 400) -> Path:
    """A learning curve kept to at most ``rows`` evenly spaced rows, its first and last among them (SAC logs a row per
    vector step: a million steps are 12,000 rows, 800 kB, where a plot needs a few hundred)."""
    import csv

    with open(source, newline="") as f:
        reader = csv.DictReader(f)
        fields, data = reader.fieldnames, list(reader)
    if len(data) > rows:
        keep = sorted({round(i * (len(data) - 1) / (rows - 1)) for i in range(rows)})
        data = [data[i] for i in keep]
    with open(target, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(data)
    return target


def _evaluation_of(path: Path, policy: Path, task: str, episodes: int) -> dict:
    """A run's own evaluation (``twincell eval --task T --policy RUN/policy.policy --episodes N ... --json`` saved
    to ``path``), taken instead of evaluating again: it must be of this task and size, and newer than the policy."""
    evaluation = json.loads(path.read_text())
    if evaluation.get("task") != task or evaluation.get("episodes") != episodes:
        raise SystemExit(f"ship: {path} evaluates {evaluation.get('task')} over {evaluation.get('episodes')} episodes, "
                         f"not {task} over {episodes}")
    if path.stat().st_mtime < policy.stat().st_mtime:
        raise SystemExit(f"ship: {path} is older than {policy}: evaluate the policy again")
    return evaluation


def shard_flags(method: str) -> list[str]:
    """A PPO baseline trains its kinematic cells in 2 processes (its budgets are millions of steps); adaptive PPO keeps
    the one process its manifests' commands name, and SAC's learner, not its cells, is what takes the time."""
    return ["--shards", "2"] if method != "adaptive_ppo" and "--algo" not in METHODS[method] else []


def eval_flags(method: str) -> list[str]:
    """The ``twincell eval`` flags that run a method's policy as it was trained: its flags but the algorithm."""
    flags = list(METHODS[method])
    if "--algo" in flags:
        del flags[flags.index("--algo"):flags.index("--algo") + 2]
    return flags


def evaluate_shipped(task: str, policy: Path, episodes: int, method: str, cell: list[str]) -> dict:
    """``twincell eval`` of a shipped file as its method runs, with the planner's defaults; the task zone and its
    floor in force are recorded beside the figures, since they set when an adaptive method's policy is asked
    (``planning.adaptive``)."""
    from planning.adaptive import TASK_ZONE, ZONE_FLOOR

    evaluation = twincell_json(["eval", "--task", task, "--policy", str(policy), "--episodes", str(episodes),
                                *eval_flags(method), *cell, "--json"])
    return {**evaluation, "task_zone": TASK_ZONE, "zone_floor": ZONE_FLOOR}


def _package(task: str, method: str, stages: list[dict], commands: list[str], command: str, final: Path,
             episodes: int, twin_stage: bool, cell: list[str] = (), evaluated: Path | None = None,
             curve: Path | None = None) -> dict:
    """Copy a trained policy (and its learning curve) into the method's folder, evaluate it in the twin (in the
    cell ``cell`` names: ``--obstacle``, ``--motion``), and return its manifest entry."""
    folder = method_dir(method, _scenario(cell))
    folder.mkdir(parents=True, exist_ok=True)
    shipped = folder / f"{task}.policy"
    shutil.copyfile(final, shipped)
    curve = curve or final.parent / "learning_curve.csv"
    if curve.is_file():  # Fig. 9 and Fig. 13 plot these
        thin_curve(curve, folder / f"{task}_learning_curve.csv")
    if evaluated is None:
        evaluation = evaluate_shipped(task, shipped, episodes, method, cell)
    else:
        evaluation = _evaluation_of(evaluated, final, task, episodes)
    first = stages[0]
    by_stage = {"kinematic": 0, "twin": 0}
    for k, stage in enumerate(stages):  # a stage says its backend, or is the kinematic pre-training and the twin after
        for backend, steps in stage.get("by_stage", {("kinematic" if k == 0 else "twin"): stage["cell_steps"]}).items():
            by_stage[backend] += steps
    return {
        "file": shipped.name, "sha256": file_sha256(shipped), "method": method, "commands": commands,
        "command": command, "cell_steps": sum(s["cell_steps"] for s in stages), "cell_steps_by_stage": by_stage,
        "wall_clock_s": round(sum(s["wall_clock_s"] for s in stages), 1),
        "env": first["env"], "evaluation": evaluation, "reproducible": reproducibility(twin_stage),
    }


def _cell(obstacle: str, motion: str) -> list[str]:
    """The ``train``/``eval`` flags of a Table 3 scenario (none for the 1D plate)."""
    return [] if scenario_name(obstacle, motion) is None else ["--obstacle", obstacle, "--motion", motion]


def _scenario(cell: list[str]) -> str | None:
    return None if not cell else scenario_name(cell[1], cell[3])


def ship(task: str, runs: Path, kinematic_steps: int, twin_steps: int, episodes: int, seed: int,
         method: str = "adaptive_ppo", obstacle: str = "plate", motion: str = "1d",
         fidelity: CellFidelity = CellFidelity(), task_zone: float = 0.0, hyper: tuple[str, ...] = ()) -> dict:
    """``hyper``: ``twincell train`` flags of the learner's settings (``--learning-rate 1e-3``: a sweep's winner), for
    every stage."""
    cell = _cell(obstacle, motion)
    flags = METHODS[method] + cell + list(hyper)
    name = "_".join([task] + ([method] if method != "adaptive_ppo" else []) + ([_scenario(cell)] if cell else []))
    # Trained on the paper's switch (``task_zone`` 0: the policy is asked whenever D_ro <= D_T, near the target too),
    # as the shipped 1D files were, or on the sessions' (the zone everywhere, 1.5), which every evaluation runs;
    # evaluated, like every session, with the task zone.
    zone = f"{task_zone:g}"
    pre = ["train", "--task", task, *flags, "--backend", "kinematic", "--steps", str(kinematic_steps), "--seed",
           str(seed), "--task-zone", zone, *shard_flags(method), *fidelity.flags(),
           "-o", str(runs / f"{name}_kinematic"), "--json"]
    pre_summary = twincell_json(pre)
    fine = ["train", "--task", task, *flags, "--backend", "twin", "--steps", str(twin_steps), "--seed", str(seed),
            "--task-zone", zone, "--init", str(runs / f"{name}_kinematic" / "policy.policy"), "-o", str(runs / name),
            "--json"]
    fine_summary = twincell_json(fine) if twin_steps > 0 else None
    final = runs / name / "policy.policy" if fine_summary else runs / f"{name}_kinematic" / "policy.policy"
    stages = [pre_summary] + ([fine_summary] if fine_summary else [])
    extra = (f" --method {method}" if method != "adaptive_ppo" else "") + (" " + " ".join(cell) if cell else "") + \
        "".join(" " + flag for flag in fidelity.flags()) + (f" --task-zone {zone}" if task_zone else "") + \
        "".join(" " + flag for flag in hyper)
    return _package(task, method, stages, ["twincell " + " ".join(pre)] + (["twincell " + " ".join(fine)] if fine_summary else []),
                    f"python -m learn.ship{extra} --tasks {task} --kinematic-steps {kinematic_steps} --twin-steps "
                    f"{twin_steps}", final, episodes, twin_steps > 0, cell)


def ship_run(task: str, method: str, run: Path, episodes: int, scenario: str | None = None,
             evaluated: Path | None = None) -> dict:
    """Package a finished ``twincell train`` run (its folder's ``train.json`` names the exact command)."""
    summary_path = run / "train.json"
    if not summary_path.is_file():
        raise SystemExit(f"ship: {run} holds no finished training (no train.json); train with `twincell train ... -o {run}`")
    summary = json.loads(summary_path.read_text())
    if summary["task"] != task:
        raise SystemExit(f"ship: {run} trained {summary['task']}, not {task}")
    flags = METHODS[method]
    expected = (_flag(flags, "--algo", "ppo"), "pure" if "pure" in flags else "adaptive")
    action = _flag(flags, "--action", "step")
    trained = (summary["algo"], summary["mode"], summary["env"].get("action", "step"))
    if trained != (*expected, action):
        raise SystemExit(f"ship: {run} trained {trained[0]} in mode {trained[1]} with {trained[2]} actions, but --method "
                         f"{method} is {expected[0]} in mode {expected[1]} with {action} actions")
    cell = _cell(summary["env"]["obstacle"], summary["env"]["motion"])
    if _scenario(cell) != scenario:
        raise SystemExit(f"ship: {run} trained on {summary['env']['obstacle']} {summary['env']['motion']}: pass the "
                         "same --obstacle and --motion")
    extra = " " + " ".join(cell) if cell else ""
    then = f"python -m learn.ship --method {method} --tasks {task}{extra} --from {run}"
    args = shlex.split(summary["command"])
    before = _shipped_start(args, summary, run, method, task, scenario)
    if before is None:
        return _package(task, method, [summary], [summary["command"]], f"{summary['command']}; then {then}",
                        run / "policy.policy", episodes, False, cell, evaluated)
    # A fine-tune of the shipped file: the recipe is that file's own (which ends by shipping it where this run's
    # --init found it), then this run; the stages' budgets add up and so do their learning curves.
    backend = _flag(args, "--backend", "kinematic")
    first = {**{k: before[k] for k in ("cell_steps", "wall_clock_s", "env")}, "by_stage": before["cell_steps_by_stage"]}
    stage = {**summary, "by_stage": {backend: summary["cell_steps"]}}
    curve = join_curves(method_dir(method, scenario) / f"{task}_learning_curve.csv", run / "learning_curve.csv",
                        run / "recipe_learning_curve.csv")
    twin_stage = first["by_stage"].get("twin", 0) > 0 or backend == "twin"
    return _package(task, method, [first, stage], [*before["commands"], summary["command"]],
                    f"{before['command']}; then {summary['command']}; then {then}", run / "policy.policy", episodes,
                    twin_stage, cell, evaluated, curve)


def _flag(args: list[str], name: str, default: str | None = None) -> str | None:
    """The value a command's flag ``name`` was given, or ``default`` where the command leaves it out."""
    return args[args.index(name) + 1] if name in args else default


def _shipped_start(args: list[str], summary: dict, run: Path, method: str, task: str,
                   scenario: str | None) -> dict | None:
    """The manifest entry of the shipped file a run (its train command's ``args``) started from (``--init``), if it
    did; a run already shipped is refused (its entry is the run's own now, and chaining it onto itself would double
    its recipe)."""
    if "--init" not in args:
        return None
    init = Path(_flag(args, "--init"))
    # a run from before train.json recorded the file's checksum: the file at its path now
    started = summary.get("init_sha256") or (file_sha256(init) if init.is_file() else None)
    entry = read_manifest(method, scenario).get("policies", {}).get(task)
    if entry is not None and entry["sha256"] == file_sha256(run / "policy.policy"):
        raise SystemExit(f"ship: {run} is the shipped {task} policy already; `--eval-only` re-evaluates it")
    return entry if entry is not None and started == entry["sha256"] else None


def join_curves(first: Path, second: Path, target: Path) -> Path | None:
    """One learning curve of a two-stage recipe: the second stage's rows after the first's, its counters (cell and
    agent steps, episodes, wall-clock) carried on from the first's last row."""
    import csv

    if not (first.is_file() and second.is_file()):
        return None
    with open(first, newline="") as f:
        reader = csv.DictReader(f)
        fields, rows = reader.fieldnames, list(reader)
    with open(second, newline="") as f:
        more = list(csv.DictReader(f))
    counters = [k for k in ("cell_steps", "agent_steps", "episodes", "wall_s") if k in fields]
    last = {k: float(rows[-1][k]) for k in counters} if rows else dict.fromkeys(counters, 0.0)
    for row in more:
        rows.append({**row, **{k: f"{last[k] + float(row[k]):.10g}" for k in counters}})
    with open(target, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return target


def _hyper_flags(args: argparse.Namespace) -> tuple[str, ...]:
    """The learner's settings given on the command line, as ``twincell train`` flags (none: the method's own)."""
    given = {"--learning-rate": args.learning_rate, "--ent-coef": args.ent_coef, "--rollout": args.rollout}
    return tuple(x for flag, value in given.items() if value is not None for x in (flag, f"{value:g}"))


def reproducibility(twin_stage: bool) -> dict:
    """What a manifest entry says of re-running its commands on another machine (docs/determinism.md)."""
    from twincell import numerics

    out = {"numerics_profile": numerics.status()["profile"],
           "kinematic": "byte for byte on any x86-64 CPU with AVX under the profile (tried: natively on AMD EPYC "
                        "and under qemu-user Sandy Bridge and Haswell, --steps 4096)"}
    if twin_stage:
        out["twin"] = ("expected byte for byte under the profile (its physics re-simulates to the same bits on "
                       "every CPU tried), not tried under emulation: its environments run in worker processes, "
                       "which qemu-user runs natively")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["all"])
    parser.add_argument("--method", choices=tuple(METHODS), default="adaptive_ppo",
                        help="the paper's method (default) or one of its Table 2 baselines")
    parser.add_argument("--obstacle", default="plate", help="a Table 3 scenario's obstacle (plate-large, bar)")
    parser.add_argument("--motion", default="1d", help="a Table 3 scenario's motion (2d, 3d)")
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--kinematic-steps", type=int, default=300_000)
    parser.add_argument("--twin-steps", type=int, default=100_000)
    add_fidelity_options(parser, who="the kinematic stage (twincell train)")
    parser.add_argument("--task-zone", type=float, default=0.0, metavar="M",
                        help="the switch the policies train on (twincell train --task-zone): 0, the paper's (default, "
                             "as the 1D files were shipped); 1.5, the zone everywhere, as every evaluation and session")
    parser.add_argument("--learning-rate", type=float, help="the learner's initial learning rate (twincell train)")
    parser.add_argument("--ent-coef", type=float, help="the entropy coefficient (twincell train)")
    parser.add_argument("--rollout", type=int, help="PPO's rollout in transitions (twincell train)")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from", dest="run", metavar="RUN",
                        help="package this finished training run (one task) instead of training")
    parser.add_argument("--evaluated", metavar="JSON",
                        help="with --from: the run's own `twincell eval ... --json` output, taken instead of evaluating "
                             "again")
    parser.add_argument("--eval-only", action="store_true",
                        help="re-evaluate the shipped files (after a change to the twin or the controller)")
    args = parser.parse_args()
    tasks = TASK_NAMES if args.tasks == ["all"] else args.tasks
    if args.run and len(tasks) != 1:
        parser.error("--from RUN packages one task's run: name that one task with --tasks")
    if (args.run or args.eval_only) and _hyper_flags(args):
        parser.error("--learning-rate, --ent-coef and --rollout set a training: leave them out with --from and --eval-only")
    scenario = scenario_name(args.obstacle, args.motion)
    manifest = read_manifest(args.method, scenario)
    path = method_dir(args.method, scenario) / "manifest.json"
    cell = _cell(args.obstacle, args.motion)
    for task in tasks:
        if args.eval_only:
            if task not in manifest.get("policies", {}):
                raise SystemExit(f"ship: --eval-only: {path} ships no {task} policy; it ships "
                                 f"{', '.join(manifest.get('policies', {})) or 'none'}")
            entry = manifest["policies"][task]
            entry["evaluation"] = evaluate_shipped(task, method_dir(args.method, scenario) / entry["file"],
                                                   args.episodes, args.method, cell)
            entry["reproducible"] = reproducibility(entry["cell_steps_by_stage"].get("twin", 0) > 0)
        elif args.run:
            entry = ship_run(task, args.method, Path(args.run), args.episodes, scenario,
                             Path(args.evaluated) if args.evaluated else None)
        else:
            entry = ship(task, Path(args.runs), args.kinematic_steps, args.twin_steps, args.episodes, args.seed,
                         args.method, args.obstacle, args.motion,
                         fidelity_from(args), args.task_zone, _hyper_flags(args))
        # Read again just before writing: another ship of the same folder (another task, trained meanwhile) may have
        # written its entry since this one started, and it must not be lost.
        manifest = read_manifest(args.method, scenario)
        manifest.setdefault("policies", {})[task] = entry
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        partial.write_text(json.dumps(manifest, indent=2) + "\n")
        partial.replace(path)  # whole or not at all
        ev = entry["evaluation"]
        print(f"{task}: success {ev['success_rate']:.1%}, collision {ev['collision_rate']:.1%}, overtime "
              f"{ev['overtime_rate']:.1%}, {entry['cell_steps']:,} cell steps, {entry['wall_clock_s']:.0f} s")


if __name__ == "__main__":
    from twincell import numerics

    numerics.ensure()  # trained and evaluated under the numerics profile: the same bytes on any x86-64 machine
    main()
