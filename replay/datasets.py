"""``twincell datasets``: a catalog over a folder of logs, and the golden episodes in ``datasets/``.

    twincell datasets list                                   # every log in datasets/, one row per episode
    twincell datasets list runs/ --where task=pick_place --where outcome=collision
    twincell datasets list --json
    twincell datasets show halt_foreign                      # one log's episodes and its manifest entry
    twincell datasets bless                                  # regenerate every golden episode (minutes)
    twincell datasets bless --only collision                 # just one

The golden episodes are declared once, in ``GOLDEN`` below: each one's ``twincell session`` arguments and
what it shows. ``bless`` runs them (``capture.session.run_session``) into the folder and rewrites its
``manifest.json``: per file its sha256, size, the command that regenerates it and what it shows. Bless on
purpose, when a change to the planner, the policies or perception is meant to alter them; the regression
tests replay them and fail otherwise.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from twincell import numerics
from twincell.errors import ConfigError, TwincellError

__all__ = ["Golden", "GOLDEN", "MANIFEST", "FIELDS", "log_files", "catalog", "filter_rows", "load_manifest", "bless",
           "show"]

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1
FULL_IMAGES = (640, 480, 12.0)  # the session's default camera: width, height, frames/s

# Images at 320x240 (the smallest size at which perception still finds every task's target and the unknown
# objects reliably; 240x180 misses some) and few frames a second (or a short episode) keep a log with images
# to a few MB; the others are recorded without the camera's colour and depth (--skip-images), perceived at
# 320x240, 12 Hz.
_SMALL = ("--width", "320", "--height", "240")


@dataclass(frozen=True)
class Golden:
    """One golden episode: its file's name (``<name>.mcap``), what it shows, its ``twincell session``
    arguments (all but ``--record``), the outcome it must end in and whether the arm must halt on an
    unknown object in it (and go on)."""

    name: str
    shows: str
    args: tuple[str, ...]
    expect: str
    halt: bool = False

    @property
    def file(self) -> str:
        return f"{self.name}.mcap"

    def command(self, directory: str | Path) -> str:
        return " ".join(["twincell session", *self.args, "--record", str(Path(directory) / self.file)])


GOLDEN: tuple[Golden, ...] = (
    Golden("pick_place", "Pick and Place, 1D plate, adaptive planner (geometry far from the plate, the policy "
           "near it): grasp, carry past the plate, place; success",
           ("--task", "pick_place", "--seed", "7", *_SMALL, "--max-steps", "600", "--skip-images"), "success"),
    Golden("drawer_open", "Drawer Open, 1D plate, adaptive planner: the handle grasped and pulled; success",
           ("--task", "drawer_open", "--seed", "5", *_SMALL, "--max-steps", "300", "--skip-images"), "success"),
    Golden("light_switch", "Light Switch, 1D plate, adaptive planner: the lever flipped; success",
           ("--task", "light_switch", "--seed", "5", *_SMALL, "--max-steps", "300", "--skip-images"), "success"),
    Golden("button_press", "Button Press, 1D plate, adaptive planner, with the camera's images (320x240 at "
           "4 Hz) so that perception can be re-run on it; success",
           ("--task", "button_press", "--seed", "5", *_SMALL, "--camera-hz", "4", "--max-steps", "300"), "success"),
    Golden("cube_push", "Cube Push, 1D plate, adaptive planner: the cube pushed into the goal zone; success",
           ("--task", "cube_push", "--seed", "5", *_SMALL, "--max-steps", "300", "--skip-images"), "success"),
    Golden("collision", "Pick and Place with a tiny switch distance (D_T = 2 cm: the straight-line planner "
           "nearly everywhere, blind to the plate): the plate hits the arm; collision; images 320x240 at 12 Hz",
           ("--task", "pick_place", "--seed", "0", "--d-t", "0.02", *_SMALL, "--max-steps", "300"), "collision"),
    Golden("halt_foreign", "Button Press with an unknown object (a green sphere) put beside the target from "
           "control step 10 to 40: perception reports it, the arm halts, the halt clears 3 frames after it "
           "has gone and the episode goes on to success; images 320x240 at 2 Hz",
           ("--task", "button_press", "--seed", "5", *_SMALL, "--camera-hz", "2", "--max-steps", "300",
            "--foreign", "sphere", "--foreign-steps", "10:40"), "success", halt=True),
)

FIELDS = ("name", "episode", "task", "obstacle", "motion", "outcome", "seed", "duration", "steps", "size", "images",
          "status", "manifest")


# -- the catalog -------------------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def load_manifest(directory: str | Path) -> dict:
    """The folder's manifest (``{"format": 1, "episodes": {name: entry}}``), or an empty one."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        return {"format": MANIFEST_FORMAT, "episodes": {}}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path} is not valid JSON ({exc}); regenerate it with "
                          f"`twincell datasets bless {directory}`") from None
    if not isinstance(data, dict) or int(data.get("format", 0)) != MANIFEST_FORMAT:
        raise ConfigError(f"{path} is not a format-{MANIFEST_FORMAT} twincell manifest; regenerate it with "
                          f"`twincell datasets bless {directory}`")
    data.setdefault("episodes", {})
    return data


def _images(info: dict) -> str:
    """full, reduced or none: whether the log holds the camera's colour images, and at the default size
    and rate or less."""
    color = next((c for t, c in info["channels"].items() if t.endswith("/camera/color")), None)
    if not color or not color["messages"]:
        return "none"
    try:
        settings = json.loads(info["metadata"].get("session", {}).get("config", "{}"))
    except json.JSONDecodeError:
        settings = {}
    camera = (settings.get("width", 640), settings.get("height", 480), float(settings.get("camera_hz", 12.0)))
    return "full" if all(a >= b for a, b in zip(camera, FULL_IMAGES)) else "reduced"


def _log_rows(path: Path, manifest: dict, progress: bool = False, scan: bool = False) -> list[dict]:
    """One row per episode of the log (one row for a log without a readable episode): from its summary and
    the chunks that hold its episode events, or, without a usable summary (``scan``: always), from every
    record."""
    from replay.info import log_info

    name = path.stem
    entry = manifest["episodes"].get(name)
    base = {"name": name, "file": str(path), "size": path.stat().st_size, "manifest": None}
    if entry is not None:
        base["manifest"] = "ok" if entry.get("sha256") == _sha256(path) else "modified"
    try:
        info = log_info(path, progress=progress, scan=scan, channel_bytes=False)  # the rows show no channel bytes
    except (TwincellError, OSError, ValueError) as exc:
        return [{**dict.fromkeys(FIELDS), **base, "status": "unreadable", "error": str(exc), "images": None}]
    session = info["metadata"].get("session", {})
    base.update(status="damaged" if info["damage"] else "ok", images=_images(info),
                task=session.get("task"), obstacle=session.get("obstacle"), motion=session.get("motion"))
    if info["damage"]:
        base["damage"] = info["damage"]
    if not info["episodes"]:
        return [{**dict.fromkeys(FIELDS), **base, "duration": info["duration_s"]}]
    rows = []
    for e in info["episodes"]:
        rows.append({**dict.fromkeys(FIELDS), **base, "episode": e["episode"], "task": e.get("task", base["task"]),
                     "obstacle": e.get("obstacle", base["obstacle"]), "motion": e.get("motion", base["motion"]),
                     "outcome": e.get("outcome", "unfinished"), "seed": e.get("seed"),
                     "duration": e.get("seconds"), "steps": e.get("steps")})
    return rows


def log_files(directory: str | Path) -> list[Path]:
    """The logs of a folder, sorted: its ``.mcap`` files, not its subfolders' (a name that starts with a dot
    is a log that bless is still writing)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError(f"{directory}: no such folder")
    return [p for p in sorted(directory.glob("*.mcap")) if not p.name.startswith(".")]


def catalog(directory: str | Path, progress: bool = False, scan: bool = False) -> list[dict]:
    """Every ``.mcap`` in the folder (not its subfolders), one row per episode: the ``FIELDS`` (duration in
    seconds of cell time, size in bytes of the whole log; ``status`` ok, damaged or unreadable; ``manifest``
    ok, modified or None where the manifest does not list it), plus the file's path. An intact log is read
    through its summary (``replay.info``); ``scan`` reads every record of every log instead, which also
    finds damage inside chunks the summary path does not open. ``progress`` shows a bar over the logs and
    one over the bytes of each log that is scanned."""
    from tqdm import tqdm

    directory = Path(directory)
    logs = log_files(directory)
    manifest = load_manifest(directory)
    rows = []
    for path in tqdm(logs, desc="catalog", unit="log", disable=not progress, leave=False):
        rows.extend(_log_rows(path, manifest, progress, scan))
    return rows


def _parse_where(where: list[str]) -> list[tuple[str, str]]:
    out = []
    for clause in where:
        field, sep, value = clause.partition("=")
        if not sep or field not in FIELDS:
            raise ConfigError(f"--where takes FIELD=VALUE with FIELD one of {', '.join(FIELDS)}, got {clause!r}")
        out.append((field, value))
    return out


def _matches(value, wanted: str) -> bool:
    if value is None:
        return wanted.lower() in ("", "none", "null")
    if isinstance(value, bool):
        return wanted.lower() == str(value).lower()
    if isinstance(value, (int, float)):
        try:
            return float(wanted) == float(value)
        except ValueError:
            return False
    return str(value) == wanted


def filter_rows(rows: list[dict], where: list[str]) -> list[dict]:
    """The rows that match every FIELD=VALUE (numbers compare as numbers, ``none`` matches a missing value)."""
    clauses = _parse_where(where)
    return [r for r in rows if all(_matches(r.get(f), v) for f, v in clauses)]


def _resolve(name: str, directory: Path) -> Path:
    for candidate in (Path(name), directory / name, directory / f"{name}.mcap"):
        if candidate.is_file():
            return candidate
    known = ", ".join(p.stem for p in sorted(directory.glob("*.mcap"))) or "none"
    raise ConfigError(f"no log {name!r} in {directory} (logs there: {known})")


def show(name: str, directory: str | Path) -> dict:
    """One log's catalog rows, its ``twincell info`` summary and its manifest entry (None if unlisted)."""
    from replay.info import log_info

    directory = Path(directory)
    path = _resolve(name, directory)
    manifest = load_manifest(path.parent)
    rows = _log_rows(path, manifest)
    try:
        info = log_info(path)
    except (TwincellError, OSError, ValueError) as exc:
        info = {"file": str(path), "error": str(exc)}
    return {"name": path.stem, "file": str(path), "episodes": rows, "info": info,
            "manifest": manifest["episodes"].get(path.stem)}


# -- bless -------------------------------------------------------------------------------------------------
def _halts(path: Path) -> list[bool]:
    """The halt changes of the log's safety events, in order (True: halted; False: cleared)."""
    from capture.logfile import LogReader
    from capture.messages import SafetyEvent

    out = []
    for m in LogReader(path, strict=False).messages():
        if m.topic.endswith("/safety"):
            try:
                out.append(SafetyEvent.FromString(m.data).halt)
            except Exception:  # a malformed event is not a halt
                continue
    return out


def _check(golden: Golden, episodes: list[dict], halts: list[bool]) -> str | None:
    """Why the episode does not show what it should, or None."""
    if len(episodes) != 1:
        return f"expected 1 episode, the log has {len(episodes)}"
    if episodes[0]["outcome"] != golden.expect:
        return f"expected outcome {golden.expect}, got {episodes[0]['outcome']}"
    if golden.halt and not (True in halts and False in halts[halts.index(True):]):
        return f"expected a halt that clears again, got safety events {halts}"
    return None


def bless(directory: str | Path, session_config: Callable[[list[str]], object], only: list[str] | None = None,
          progress=print, bar: bool = False) -> dict:
    """Regenerate the golden episodes (``only``: these names) into the folder and rewrite its manifest.
    ``session_config`` makes the SessionConfig of a ``twincell session`` command line (the arguments
    after the verb): the manifest's commands are then exactly what ran.
    A log is replaced only when its session completed and it still shows what it is there for (its
    outcome, its halt); the manifest keeps the other entries (re-hashed).
    ``progress`` gets each line of news; ``bar`` shows a bar over the episodes (then pass ``tqdm.write``
    as ``progress``, which keeps the lines above it).
    Returns {"manifest": ..., "blessed": [names], "problems": {name: why}}."""
    from tqdm import tqdm

    from capture.session import run_session

    directory = Path(directory)
    names = {g.name for g in GOLDEN}
    unknown = sorted(set(only or ()) - names)
    if unknown:
        raise ConfigError(f"no golden episode {unknown}; the golden episodes: {', '.join(sorted(names))}")
    chosen = [g for g in GOLDEN if not only or g.name in only]
    directory.mkdir(parents=True, exist_ok=True)
    manifest = load_manifest(directory)
    old = manifest["episodes"]
    problems: dict[str, str] = {}
    blessed: list[str] = []
    for i, golden in enumerate(tqdm(chosen, desc="bless", unit="episode", disable=not bar), 1):
        progress(f"[{i}/{len(chosen)}] {golden.name}: {golden.command(directory)}")
        final, partial = directory / golden.file, directory / f".{golden.name}.blessing.mcap"
        t0 = time.monotonic()
        summary = run_session(session_config([*golden.args, "--record", str(partial)]), progress=lambda line: progress(f"    {line}"))
        seconds = round(time.monotonic() - t0, 1)
        if summary["failure"] or summary["interrupted"]:
            problems[golden.name] = summary["failure"] or "interrupted"
            partial.unlink(missing_ok=True)
            progress(f"    {golden.name}: not blessed ({problems[golden.name]}); the old log stays")
            if summary["interrupted"]:
                break
            continue
        why = _check(golden, summary["episodes"], _halts(partial) if golden.halt else [])
        if why:  # it no longer shows what it is there for: the old log stays
            problems[golden.name] = f"{why}: pick another seed in replay/datasets.py GOLDEN"
            partial.unlink(missing_ok=True)
            progress(f"    {golden.name}: not blessed ({why}); the old log stays")
            continue
        os.replace(partial, final)
        episode = summary["episodes"][0] if summary["episodes"] else {}
        old[golden.name] = {"file": golden.file, "shows": golden.shows, "command": golden.command(directory),
                            "regenerate": f"twincell datasets bless {directory} --only {golden.name}",
                            "expect": golden.expect, "halt": golden.halt, "outcome": episode.get("outcome"),
                            "steps": episode.get("steps"), "seed": episode.get("seed"),
                            "images": _image_note(golden), "seconds_to_generate": seconds}
        blessed.append(golden.name)
        progress(f"    {golden.name}: {episode.get('outcome')} after {episode.get('steps')} steps, "
                 f"{final.stat().st_size / 1e6:.2f} MB, {seconds} s")
    for name, entry in list(old.items()):  # every listed file re-hashed; the ones gone dropped
        path = directory / entry.get("file", f"{name}.mcap")
        if not path.is_file():
            del old[name]
            continue
        entry.update(sha256=_sha256(path), bytes=path.stat().st_size)
    manifest = {"format": MANIFEST_FORMAT,
                "about": "golden episodes: `twincell datasets list` shows them, `twincell datasets bless` "
                         "regenerates them from replay/datasets.py GOLDEN",
                # They re-run to the same bits on any x86-64 machine under this profile (docs/determinism.md).
                "numerics_profile": numerics.status()["profile"],
                "blessed_on": numerics.machine()["cpu_model"],
                "episodes": {k: old[k] for k in sorted(old)}}
    (directory / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return {"manifest": manifest, "blessed": blessed, "problems": problems}


def _image_note(golden: Golden) -> str:
    args = list(golden.args)

    def value(flag: str, default: str) -> str:
        return args[args.index(flag) + 1] if flag in args else default

    size = f"{value('--width', '640')}x{value('--height', '480')}"
    rate = value("--camera-hz", "12")
    if "--ground-truth" in args:
        return "none (--ground-truth: the plant has no camera)"
    if "--skip-images" in args:
        return f"none (--skip-images; perceived at {size}, {rate} Hz)"
    full = (size, float(rate)) == ("640x480", 12.0)
    return f"{'full' if full else 'reduced'}: {size} at {rate} Hz"


