"""``twincell whatif``: each logged episode's world again, under other planner parameters or another
policy, with the outcomes side by side with the logged ones.

The episodes run in ``replay.loop``: the session's own cores, lockstep, in this process; only the planner
changes. The world is either the seed's (``world="seed"``, the default for a simulated log: the plant
rebuilds it from the episode's seed and checks it against the logged world description), or the logged one
(``world="logged"``, the only one a real cell's log has: ``replay.world``, the obstacle on its logged path, the
target and the arm at their logged starts). An episode whose world cannot be rebuilt is a row with its reason;
the others go on.
"""

from __future__ import annotations

import hashlib
import json

from capture.messages import OUTCOME_NAMES
from planning.zu3 import CONTROL_PERIOD
from replay.logged import LoggedSession
from twincell.errors import ConfigError, TwincellError

__all__ = ["WorldMismatch", "whatif", "WORLDS"]

WORLDS = ("seed", "logged")


class WorldMismatch(TwincellError):
    """The world this twincell builds from a logged episode's seed is not the one the log recorded."""


def whatif(path: str, changes: dict, progress: bool = False, world: str | None = None) -> dict:
    """Logged and re-run outcomes of every episode of the log at ``path`` with planner ``changes``, in the
    seed's world or the logged one (``world``; None: the seed's where the log has seeds, else the logged)."""
    from replay.loop import Loop, simulated
    from replay.world import WorldNotRebuilt, world_of

    log = LoggedSession(path, images=False)
    real = log.world == "real"
    world = world or ("logged" if real else "seed")
    if world not in WORLDS:
        raise ConfigError(f"--world must be one of {', '.join(WORLDS)}, got {world!r}")
    if world == "seed" and real:
        raise ConfigError(f"{path} was recorded on a real cell: its world has no seed to rebuild it from; use "
                          f"--world logged (the obstacle's logged path, the parts' logged starts)")
    loop = Loop(simulated(log.settings), changes)
    rows = []
    episodes = sorted(log.starts)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(episodes), unit="episode", desc="whatif", leave=False)
    for episode in episodes:
        start, end = log.starts[episode], log.ends.get(episode)
        logged = {"outcome": OUTCOME_NAMES.get(end.outcome, "unknown") if end else "unfinished",
                  "steps": int(end.steps) if end else None}
        row = {"episode": episode, "seed": None if real else int(start.seed), "logged": logged}
        worlds = []
        digest = hashlib.sha256()  # over every message the re-run made: the same bits on every machine

        def seen(o) -> None:
            digest.update(o.suffix.encode())
            digest.update(o.message.SerializeToString(deterministic=True))
            if o.suffix == "episode" and o.message.start:
                worlds.append(o.message.world_json)

        try:
            rebuilt = world_of(log, episode) if world == "logged" else None
        except WorldNotRebuilt as error:
            rows.append({**row, "whatif": None, "error": error.reason})
            if bar is not None:
                bar.update()
            continue
        seed = rebuilt.layout_seed if rebuilt is not None else int(start.seed)
        run = loop.run(episode, seed, last=episode == episodes[-1], on_output=seen, world=rebuilt)
        if rebuilt is None and worlds and json.loads(worlds[0]) != json.loads(start.world_json or "{}"):
            raise WorldMismatch(f"episode {episode}: the re-built world differs from the logged one; this twincell "
                               f"lays cells out differently from the one that recorded {path}")
        row["whatif"] = {"outcome": OUTCOME_NAMES.get(run.outcome, "unknown"), "steps": run.steps,
                         "min_d_ro": round(run.min_d_ro, 4), "rl_steps": run.rl_steps,
                         "halted_steps": run.halted_steps, "digest": digest.hexdigest()}
        if rebuilt is not None:
            beyond = rebuilt.obstacle.beyond(run.steps * CONTROL_PERIOD) if rebuilt.obstacle is not None else 0.0
            row["world"] = {**rebuilt.describe(), "past_log_s": round(beyond, 2)}
        rows.append(row)
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    planner = dict(log.settings.planner)
    done = [r for r in rows if r.get("whatif")]
    return {"log": str(path), "world": world, "warnings": log.warnings(), "logged_planner": planner,
            "changes": changes, "episodes": rows,
            "changed": sum(r["logged"]["outcome"] != r["whatif"]["outcome"] for r in done),
            "not_rebuilt": len(rows) - len(done)}
