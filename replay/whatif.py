"""``twincell whatif``: each logged episode's world again, under other planner parameters or another
policy, with the outcomes side by side with the logged ones.

The episodes run in ``replay.loop``: the session's own cores, lockstep, in this process. The world is
the logged one (the plant rebuilds it from the episode's seed and checks it against the logged world
description); only the planner changes.
"""

from __future__ import annotations

import hashlib
import json

from capture.messages import OUTCOME_NAMES
from replay.logged import LoggedSession
from twincell.errors import TwincellError

__all__ = ["WorldMismatch", "whatif"]


class WorldMismatch(TwincellError):
    """The world this twincell builds from a logged episode's seed is not the one the log recorded."""


def whatif(path: str, changes: dict, progress: bool = False) -> dict:
    """Logged and re-run outcomes of every episode of the log at ``path`` with planner ``changes``."""
    from replay.loop import Loop

    log = LoggedSession(path, images=False)
    loop = Loop(log.settings, changes)
    rows = []
    episodes = sorted(log.starts)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(episodes), unit="episode", desc="whatif", leave=False)
    for episode in episodes:
        start, end = log.starts[episode], log.ends.get(episode)
        worlds = []
        digest = hashlib.sha256()  # over every message the re-run made: the same bits on every machine

        def seen(o) -> None:
            digest.update(o.suffix.encode())
            digest.update(o.message.SerializeToString(deterministic=True))
            if o.suffix == "episode" and o.message.start:
                worlds.append(o.message.world_json)

        run = loop.run(episode, int(start.seed), last=episode == episodes[-1], on_output=seen)
        if worlds and json.loads(worlds[0]) != json.loads(start.world_json or "{}"):
            raise WorldMismatch(f"episode {episode}: the re-built world differs from the logged one; this twincell "
                               f"lays cells out differently from the one that recorded {path}")
        rows.append({
            "episode": episode, "seed": int(start.seed),
            "logged": {"outcome": OUTCOME_NAMES.get(end.outcome, "unknown") if end else "unfinished",
                       "steps": int(end.steps) if end else None},
            "whatif": {"outcome": OUTCOME_NAMES.get(run.outcome, "unknown"), "steps": run.steps,
                       "min_d_ro": round(run.min_d_ro, 4), "rl_steps": run.rl_steps, "halted_steps": run.halted_steps,
                       "digest": digest.hexdigest()},
        })
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    planner = dict(log.settings.planner)
    return {"log": str(path), "warnings": log.warnings(), "logged_planner": planner, "changes": changes, "episodes": rows,
            "changed": sum(r["logged"]["outcome"] != r["whatif"]["outcome"] for r in rows)}


