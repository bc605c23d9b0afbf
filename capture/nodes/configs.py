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
from twincell.spec import PlannerParams

__all__ = ["cell_name", "plant_config", "perception_config", "twin_config", "planner_config"]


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
    ``task_zone``, ``mode``, ``policy``, ``stochastic``): replay's what-if. A log from before the task zone
    ran the paper's switch."""
    p = {"task_zone": 0.0, **settings.planner, **changes}
    reward = dict(p.pop("reward", {}))
    if "d_f" in reward:  # logs and changes name D_F with the reward's terms (Eq. 11)
        p.setdefault("d_f", reward.pop("d_f"))
    extra = {k: p.pop(k) for k in ("policy", "stochastic") if k in p}
    return PlannerConfig(cell=cell_name(settings), task=settings.task, planner=PlannerParams(**p),
                         reward=RewardConfig(**reward), **extra)
