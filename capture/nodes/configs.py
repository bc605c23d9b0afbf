"""Each core's configuration from the session's settings: one mapping, used by the live nodes and by
replay, so that a re-run builds exactly the cores that ran."""

from __future__ import annotations

from capture.bus import BusConfig
from capture.cores.perception import PerceptionNodeConfig
from capture.cores.planner import PlannerConfig
from capture.cores.plant import PlantConfig
from capture.cores.twin_update import TwinConfig
from capture.nodes.base import SessionSettings
from learn.reward import RewardConfig
from twincell.spec import D_F, PlannerParams

__all__ = ["cell_name", "plant_config", "perception_config", "twin_config", "planner_config", "robot_address",
           "robot_config", "driver_config", "ROBOT_KINDS"]

ROBOT_KINDS = ("jaka",)


def cell_name(settings: SessionSettings) -> str:
    return BusConfig.from_dict(settings.bus).cell


def plant_config(settings: SessionSettings) -> PlantConfig:
    s = settings
    return PlantConfig(cell=cell_name(s), task=s.task, obstacle=s.obstacle, motion=s.motion, max_steps=s.max_steps,
                       camera=s.source == "perception", camera_hz=s.camera_hz, width=s.width, height=s.height,
                       foreign=s.foreign, foreign_steps=tuple(s.foreign_steps))


def perception_config(settings: SessionSettings) -> PerceptionNodeConfig:
    return PerceptionNodeConfig(cell=cell_name(settings))


def twin_config(settings: SessionSettings) -> TwinConfig:
    s = settings
    return TwinConfig(cell=cell_name(s), task=s.task, obstacle=s.obstacle, motion=s.motion, source=s.source)


def planner_config(settings: SessionSettings, **changes) -> PlannerConfig:
    """The planner's configuration from the settings' ``planner`` record (a ``PlannerParams``'s fields
    with ``policy``, as logs carry it); ``changes`` override those fields (``d_t``, ``d_f``, ``d_s``,
    ``task_zone``, ``zone_floor``, ``mode``, ``policy``, ``stochastic``): replay's what-if. A log from before the
    task zone ran the paper's switch; one from before the zone's floor had D_F as its floor."""
    p = {"task_zone": 0.0, **settings.planner, **changes}
    reward = dict(p.pop("reward", {}))
    if "d_f" in reward:  # logs and changes name D_F with the reward's terms (Eq. 11)
        p.setdefault("d_f", reward.pop("d_f"))
    p.setdefault("zone_floor", p.get("d_f", D_F))
    extra = {k: p.pop(k) for k in ("policy", "stochastic") if k in p}
    return PlannerConfig(cell=cell_name(settings), task=settings.task, planner=PlannerParams(**p),
                         reward=RewardConfig(**reward), **extra)


def robot_address(text: str) -> tuple[str, str, int, int]:
    """``KIND:HOST[:PORT[:STATE_PORT]]`` as (kind, host, command port, state port). JAKA's ports are 10001 and
    10000 [TCP] (docs/jaka-protocol.md); a PORT alone takes its state stream on PORT - 1, as the controller does."""
    from capture.robots.jaka.protocol import COMMAND_PORT, STATE_PORT
    from twincell.errors import ConfigError

    kind, sep, rest = str(text).partition(":")
    parts = rest.split(":") if sep else []
    if kind not in ROBOT_KINDS or not parts or not parts[0] or len(parts) > 3:
        raise ConfigError(f"--robot takes KIND:HOST[:PORT[:STATE_PORT]] with KIND one of {', '.join(ROBOT_KINDS)}, "
                          f"e.g. jaka:192.168.1.100 or jaka:127.0.0.1:11001:11000; got {text!r}")
    try:
        port = int(parts[1]) if len(parts) > 1 else COMMAND_PORT
        state = int(parts[2]) if len(parts) > 2 else (port - 1 if len(parts) > 1 else STATE_PORT)
    except ValueError:
        raise ConfigError(f"--robot {text!r}: the ports must be numbers") from None
    for name, value in (("port", port), ("state port", state)):
        if not 0 < value < 65536:
            raise ConfigError(f"--robot {text!r}: the {name} must be 1-65535, got {value}")
    return kind, parts[0], port, state


def robot_config(settings: SessionSettings):
    from capture.cores.robot import RobotConfig

    s = settings
    return RobotConfig(cell=cell_name(s), task=s.task, obstacle=s.obstacle, motion=s.motion, max_steps=s.max_steps,
                       robot=s.robot)


def driver_config(settings: SessionSettings):
    """The JAKA driver's configuration for the session's robot (its address; the driver's own limits). Each
    episode starts with the arm at home, where the planner's policies start theirs."""
    from capture.robots.jaka.driver import DriverConfig
    from planning import zu3

    _, host, port, state = robot_address(settings.robot)
    return DriverConfig(host=host, command_port=port, state_port=state, watchdog=settings.watchdog,
                        home=tuple(map(float, zu3.HOME_Q)))
