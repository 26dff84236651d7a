"""Robot ids: made and read in one place (clusterte.seeding)."""

from __future__ import annotations

import pytest

from clusterte.seeding import FLEET_ROBOT, robot_index, robot_name


def test_robot_ids_round_trip_and_keep_their_published_form():
    assert robot_name(42) == "robot-00042" and FLEET_ROBOT == "robot"
    assert robot_name(100_000, "field") == "field-100000"
    for k in (0, 7, 99_999, 123_456):
        for prefix in ("robot", "field"):
            assert robot_index(robot_name(k, prefix)) == k


@pytest.mark.parametrize("bad", ["robot", "robot-", "robot-x1", "-00001", "robot_00001", ""])
def test_a_malformed_robot_id_is_refused(bad):
    with pytest.raises(ValueError, match="not a robot id"):
        robot_index(bad)


def test_robot_names_refuse_what_could_not_be_read_back():
    with pytest.raises(ValueError, match=">= 0"):
        robot_name(-1)
    with pytest.raises(ValueError, match="without '-'"):
        robot_name(3, "my-robot")


def test_field_robots_are_drawn_with_their_own_prefix(repo):
    from clusterte.config import load_config
    from clusterte.fleet import draw_situations

    cfg = load_config(repo / "configs" / "smoke.yaml")
    fleet = draw_situations(cfg.world_distribution(), 3, 0, start=5)
    field = draw_situations(cfg.world_distribution(), 3, 0, start=5, prefix="field")
    assert list(fleet["robot_id"]) == ["robot-00005", "robot-00006", "robot-00007"]
    assert list(field["robot_id"]) == ["field-00005", "field-00006", "field-00007"]
    assert list(fleet["spec"]) == list(field["spec"])  # the same draws, other names
