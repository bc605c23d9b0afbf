"""No two box primitives ever touch in the cell: PhysX's box-box contact generation uses the CPU's
approximate reciprocal (rcpps), so a box-box contact re-simulates to other bits on another CPU
(twin/build.py, docs/determinism.md)."""

from __future__ import annotations

import pytest
import sapien

from learn.episodes import run_scripted_episode
from twin.cell import Cell, CellConfig
from twin.foreign import add_foreign_object
from twin.tasks import TASKS


def _box_pairs(cell: Cell) -> list[tuple[str, str]]:
    box = sapien.physx.PhysxCollisionShapeBox
    return [(c.bodies[0].entity.name, c.bodies[1].entity.name) for c in cell.scene.get_contacts()
            if isinstance(c.shapes[0], box) and isinstance(c.shapes[1], box)]


@pytest.mark.parametrize("task", sorted(TASKS))
def test_no_two_boxes_touch_while_the_arm_works_near_the_plate(task):
    cell = Cell(CellConfig(task=task, obstacle="plate", motion="2d"))
    step, seen, touching = cell.step, [], []

    def checked(*args, **kwargs):
        state = step(*args, **kwargs)
        seen.extend(_box_pairs(cell))
        touching.append(len(cell.scene.get_contacts()))
        return state

    cell.step = checked
    outcomes = [run_scripted_episode(cell, seed) for seed in range(4)]
    assert any(o.collision for o in outcomes) or any(o.success for o in outcomes)
    assert sum(touching) > 0  # the check saw contacts at all
    assert not seen, f"box primitives touching: {sorted(set(seen))}"


def test_a_foreign_box_the_arm_can_hit_is_no_box_primitive():
    cell = Cell(CellConfig(task="button_press", obstacle=None))
    cell.reset(0)
    entity = add_foreign_object(cell, "box", (0.4, 0.1), collision=True)
    shapes = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent).collision_shapes
    assert shapes and not any(isinstance(s, sapien.physx.PhysxCollisionShapeBox) for s in shapes)
