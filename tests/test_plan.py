"""Plan files, their checks, subdivision, geometry and the shipped worlds."""

from __future__ import annotations

import itertools
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from plans import line_ab, make_plan, plan_data
from roverguard.gateway.plan import (
    ArcBand,
    LineBand,
    Plan,
    PlanError,
    check_limits,
    load_plan,
    plan_from_bytes,
    plan_from_dict,
    segment_bands,
    speed_conflicts,
    tangent_breaks,
)
from roverguard.monitor.frames import heading_difference, relative_waypoint
from roverguard.sim.worlds import WORLD_NAMES, world_path

# The paper's reference settings (docs/model.md "Reference settings").
A, B, T, EPS = 3.5, 1.5, 0.1, 1.0


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float | int):
        return repr(value)  # nan and inf are TOML's own spellings
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(value)


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    path.write_text("".join(f"{key} = {toml_value(value)}\n" for key, value in data.items()))
    return path


def triangle() -> dict[str, Any]:
    """A small valid plan: a -> b -> c -> a, with integer coordinates."""
    return plan_data(
        "triangle",
        [("a", 0, 0, 0, 5), ("b", 10, 0, 1, 5), ("c", 10, 10, 0, 4)],
        [("a", "b"), ("b", "c"), ("c", "a")],
    )


def load_error(tmp_path: Path, data: dict[str, Any], name: str = "bad.toml") -> str:
    with pytest.raises(PlanError) as caught:
        load_plan(write_toml(tmp_path / name, data))
    return str(caught.value)


# --- errors: file, field, reason --------------------------------------------------------


def test_valid_plan_loads_with_integer_numbers(tmp_path: Path) -> None:
    plan = load_plan(write_toml(tmp_path / "ok.toml", triangle()))
    assert plan.name == "triangle"
    assert plan.segment_count == 3
    assert plan.start_id == "a"
    assert tuple(plan.start_pose) == (0.0, 0.0, 0.0)
    assert plan.waypoint("b").vl == 1.0
    assert plan.successors("a") == ("b",)


PLAN_ERRORS = tomllib.loads((Path(__file__).parent / "data" / "plan_errors.toml").read_text())


def _parent_and_key(data: dict[str, Any], path: str) -> tuple[Any, Any]:
    """The container a path such as ``waypoints[2].vh`` ends in, and its last key."""
    keys: list[Any] = [
        int(part) if part.isdigit() else part for part in re.findall(r"[^.\[\]]+", path)
    ]
    container: Any = data
    for key in keys[:-1]:
        container = container[key]
    return container, keys[-1]


def edited(case: dict[str, Any]) -> dict[str, Any]:
    """:func:`triangle` with the case's edits (tests/data/plan_errors.toml says how)."""
    data = triangle()
    for path, value in case.get("set", {}).items():
        container, key = _parent_and_key(data, path)
        container[key] = value
    for path in case.get("delete", []):
        container, key = _parent_and_key(data, path)
        del container[key]
    for path, value in case.get("append", {}).items():
        container, key = _parent_and_key(data, path)
        container[key].append(value)
    return data


@pytest.mark.parametrize("case", PLAN_ERRORS["case"], ids=lambda case: case["id"])
def test_plan_error(tmp_path: Path, case: dict[str, Any]) -> None:
    """A plan file with one mistake is refused with its file, the field and the reason."""
    assert load_error(tmp_path, edited(case), case.get("file", "bad.toml")) == case["error"]


def test_json_plan_and_json_errors(tmp_path: Path) -> None:
    path = tmp_path / "p.json"
    path.write_text(json.dumps(triangle()))
    assert load_plan(path).segment_count == 3
    data = triangle()
    data["waypoints"][2]["vh"] = "fast"
    path.write_text(json.dumps(data))
    with pytest.raises(
        PlanError, match=r"^plan p\.json: at \$\.waypoints\[2\]\.vh: Expected `float`"
    ):
        load_plan(path)
    path.write_text("{")
    with pytest.raises(PlanError, match=r"^plan p\.json: invalid JSON: "):
        load_plan(path)


def test_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(PlanError, match=r"^plan missing\.toml: cannot read file: "):
        load_plan(tmp_path / "missing.toml")
    with pytest.raises(PlanError, match=r"^plan p\.yaml: unknown file type '\.yaml'"):
        load_plan(tmp_path / "p.yaml")
    (tmp_path / "broken.toml").write_text("name = \n")
    with pytest.raises(PlanError, match=r"^plan broken\.toml: invalid TOML: "):
        load_plan(tmp_path / "broken.toml")


def test_from_bytes_and_dict_name_their_source() -> None:
    data = triangle()
    assert plan_from_bytes(json.dumps(data).encode(), "json").segment_count == 3
    data["waypoints"][0]["vh"] = "x"
    with pytest.raises(PlanError, match=r"^plan <dict>: at \$\.waypoints\[0\]\.vh"):
        plan_from_dict(data)
    with pytest.raises(PlanError, match=r"^plan mem: at \$\.waypoints\[0\]\.vh"):
        plan_from_bytes(json.dumps(data).encode(), "json", "mem")


# --- graph: branches and cycles ---------------------------------------------------------


def branching_plan() -> Plan:
    """a -> b, then b branches to c (left loop) or d (right loop), both back to a."""
    return make_plan(
        "branch",
        [
            ("a", 0.0, 0.0, 0.0, 5.0),
            ("b", 20.0, 0.0, 0.0, 5.0),
            ("c", 20.0, 20.0, 0.0, 3.0),
            ("d", 20.0, -20.0, 0.0, 3.0),
        ],
        [("a", "b"), ("b", "c", 0.1, True), ("b", "d", -0.1, True), ("c", "a"), ("d", "a")],
    )


def test_branch_and_cycle() -> None:
    plan = branching_plan()
    assert plan.successors("b") == ("b~c#1", "b~d#1")
    assert plan.successors("b~c#1") == ("c",)
    assert plan.successors("c") == ("a",)
    assert plan.successors("a") == ("b",)
    # Each half circle (k = +-0.1 joining points 20 m apart) is split in two.
    assert plan.segment_count == 7
    left = plan.segment("b", "b~c#1")
    right = plan.segment("b", "b~d#1")
    assert left.k == 0.1 and right.k == -0.1
    assert (left.end.east, left.end.north) == pytest.approx((30.0, 10.0))
    assert (right.end.east, right.end.north) == pytest.approx((30.0, -10.0))
    # Both leave b heading east, tangent to a -> b: branching does not kink.
    assert left.start.psi == pytest.approx(0.0) and right.start.psi == pytest.approx(0.0)
    with pytest.raises(KeyError, match="no segment 'a' -> 'c'"):
        plan.segment("a", "c")
    with pytest.raises(KeyError, match="no waypoint 'zz'"):
        plan.successors("zz")


def test_dead_end_has_no_successors(tmp_path: Path) -> None:
    data = triangle()
    del data["segments"][2]
    plan = load_plan(write_toml(tmp_path / "open.toml", data))
    assert plan.successors("c") == ()


# --- subdivision and geometry -----------------------------------------------------------


def three_quarter_circle() -> Plan:
    """a at the origin heading east; a 270-degree left arc of radius 10 around (0, 10)
    to b at (-10, 10); a line back to a."""
    return make_plan(
        "270",
        [("a", 0.0, 0.0, 0.0, 9.0), ("b", -10.0, 10.0, 1.0, 4.0)],
        [("a", "b", 0.1, True), ("b", "a")],
    )


def test_270_degree_arc_is_split_into_quarters() -> None:
    plan = three_quarter_circle()
    assert plan.segment_count == 4
    assert plan.successors("a") == ("a~b#1",)
    assert plan.successors("a~b#1") == ("a~b#2",)
    assert plan.successors("a~b#2") == ("b",)
    pieces = [
        plan.segment("a", "a~b#1"),
        plan.segment("a~b#1", "a~b#2"),
        plan.segment("a~b#2", "b"),
    ]
    assert [p.source for p in pieces] == [0, 0, 0]
    for piece in pieces:
        assert piece.turn == pytest.approx(math.pi / 2)
        assert piece.length == pytest.approx(5 * math.pi)
        assert piece.centre == pytest.approx((0.0, 10.0))
    expected = [(10.0, 10.0, math.pi / 2), (0.0, 20.0, math.pi), (-10.0, 10.0, 3 * math.pi / 2)]
    for piece, (east, north, psi) in zip(pieces, expected, strict=True):
        assert (piece.end.east, piece.end.north, piece.end.psi) == pytest.approx((east, north, psi))
    # The generated waypoints sit on the arc and carry the destination's limit.
    for generated, piece in (("a~b#1", pieces[0]), ("a~b#2", pieces[1])):
        waypoint = plan.waypoint(generated)
        assert (waypoint.vl, waypoint.vh) == (1.0, 4.0)
        assert (waypoint.east, waypoint.north) == piece.end[:2]


def test_every_segment_goal_is_ahead_and_pieces_join_exactly() -> None:
    for plan in (three_quarter_circle(), branching_plan()):
        for segment in plan.segments:
            x, _ = segment.goal_relative()
            assert x > 0.0
            for next_id in plan.successors(segment.to_id):
                following = plan.segment(segment.to_id, next_id)
                # Positions join exactly; the split pieces of one arc also share headings.
                assert following.start[:2] == segment.end[:2]
                if following.source == segment.source:
                    assert following.start == segment.end


def test_unsplit_arc_with_goal_behind_would_fail_x() -> None:
    # Without splitting, the 270-degree arc's goal is behind the start pose: x < 0.
    x, y = relative_waypoint(0.0, 0.0, 0.0, -10.0, 10.0)
    assert x < 0.0 < y


def test_quarter_circle_is_not_split_and_just_over_is() -> None:
    def arc_plan(end_east: float, end_north: float, large: bool) -> Plan:
        return make_plan(
            "q",
            [("a", 0.0, 0.0, 0.0, 9.0), ("b", end_east, end_north, 0.0, 9.0)],
            [("a", "b", 0.1, large)],
        )

    assert arc_plan(10.0, 10.0, False).segment_count == 1
    angle = math.radians(91.0)  # around (0, 10) from -90 degrees
    just_over = arc_plan(10 * math.sin(angle), 10 - 10 * math.cos(angle), False)
    assert just_over.segment_count == 2
    assert just_over.successors("a") == ("a~b#1",)


def test_pose_at_and_sample_stay_on_the_circle() -> None:
    plan = three_quarter_circle()
    piece = plan.segment("a~b#1", "a~b#2")
    assert piece.pose_at(0.0) == piece.start
    assert piece.pose_at(piece.length) == piece.end
    middle = piece.pose_at(piece.length / 2)
    assert (middle.east, middle.north) == pytest.approx(
        (10 * math.sqrt(0.5), 10 + 10 * math.sqrt(0.5))
    )
    assert middle.psi == pytest.approx(3 * math.pi / 4)
    with pytest.raises(ValueError, match="outside segment"):
        piece.pose_at(piece.length * 1.01)
    samples = piece.sample(max_spacing=0.5)
    assert samples[0] == piece.start and samples[-1] == piece.end
    for before, after in itertools.pairwise(samples):
        assert math.hypot(after.east - before.east, after.north - before.north) <= 0.5
    for pose in samples:
        assert math.hypot(pose.east, pose.north - 10.0) == pytest.approx(10.0)
    line = plan.segment("b", "a")
    assert line.k == 0.0 and line.centre is None
    assert line.pose_at(line.length / 2)[:2] == pytest.approx((-5.0, 5.0))


def test_segment_bands() -> None:
    plan = three_quarter_circle()
    bands = segment_bands(plan, EPS)
    assert len(bands) == plan.segment_count
    arcs = [band for band in bands if isinstance(band, ArcBand)]
    lines = [band for band in bands if isinstance(band, LineBand)]
    assert len(arcs) == 3 and len(lines) == 1
    assert arcs[0].centre == pytest.approx((0.0, 10.0))
    assert (arcs[0].radius, arcs[0].inner_radius, arcs[0].outer_radius) == pytest.approx(
        (10.0, 9.0, 11.0)
    )
    assert arcs[0].start_angle == pytest.approx(-math.pi / 2)
    assert arcs[0].sweep == pytest.approx(math.pi / 2)
    assert lines[0].start == (-10.0, 10.0) and lines[0].end == (0.0, 0.0)
    assert lines[0].half_width == EPS


# --- limit checks -----------------------------------------------------------------------


def test_check_limits_names_narrow_limits(tmp_path: Path) -> None:
    data = triangle()
    data["waypoints"][1]["vl"] = 4.7  # width 0.3 < A T = 0.35
    plan = load_plan(write_toml(tmp_path / "narrow.toml", data))
    assert check_limits(plan, A, B, T) == ("b",)
    assert check_limits(plan, 1.0, 1.0, 0.1) == ()


def test_speed_conflicts_find_impossible_braking_and_acceleration() -> None:
    plan = make_plan(
        "brake",
        [("a", 0.0, 0.0, 0.0, 30.0), ("b", 20.0, 0.0, 10.0, 12.0), ("c", 200.0, 0.0, 0.0, 5.0)],
        [("a", "b"), ("b", "c")],
    )
    found = {(c.from_id, c.to_id, c.bound) for c in speed_conflicts(plan, A, B, EPS)}
    # a -> b: braking 30 -> 12 m/s needs 109 m of the 19 m; accelerating 0 -> 10 needs
    # 100 / 7 + 1 = 15.3 m, which fits both after a (19 m) and from rest at a (20 m).
    # b -> c: braking 12 -> 5 needs 40.7 m of the 179 m.
    assert found == {("a", "b", "upper")}
    conflict = next(c for c in speed_conflicts(plan, A, B, EPS))
    assert conflict.needed == pytest.approx((30.0**2 - 12.0**2) / 3.0 + 1.0)
    assert conflict.available == pytest.approx(19.0)


def test_speed_conflict_from_rest_at_the_start() -> None:
    plan = line_ab("launch", 10.0, 20.0, a_vl=12.0, b_vl=12.0)
    assert [(c.from_id, c.to_id, c.bound) for c in speed_conflicts(plan, A, B, EPS)] == [
        ("", "b", "lower")
    ]


# --- the shipped worlds ---------------------------------------------------------------


def walk_first_successors(plan: Plan) -> list[str]:
    """Waypoint ids from the start along the first successor until one repeats."""
    seen: list[str] = [plan.start_id]
    while True:
        successors = plan.successors(seen[-1])
        assert successors, f"dead end at {seen[-1]!r}"
        if successors[0] in seen:
            seen.append(successors[0])
            return seen
        seen.append(successors[0])


@pytest.fixture(params=WORLD_NAMES)
def world(request: pytest.FixtureRequest) -> Plan:
    return load_plan(world_path(str(request.param)))


def test_world_is_a_closed_loop_through_every_waypoint(world: Plan) -> None:
    walk = walk_first_successors(world)
    assert walk[-1] == world.start_id  # the loop closes at the start
    assert sorted(walk[:-1]) == sorted(world.waypoints)
    assert world.segment_count == len(walk) - 1


def test_world_has_at_most_80_segments(world: Plan) -> None:
    assert 4 <= world.segment_count <= 80


def test_world_is_tangent_continuous(world: Plan) -> None:
    assert tangent_breaks(world) == ()
    for segment in world.segments:
        for next_id in world.successors(segment.to_id):
            following = world.segment(segment.to_id, next_id)
            assert following.start[:2] == segment.end[:2]
            assert heading_difference(following.start.psi, segment.end.psi) == pytest.approx(
                0.0, abs=1e-9
            )


def test_world_segments_are_ahead_and_within_a_quarter_turn(world: Plan) -> None:
    for segment in world.segments:
        assert segment.goal_relative()[0] > 0.0
        assert abs(segment.turn) <= math.pi / 2 + 1e-9
        assert abs(segment.k) * EPS <= 1.0  # Ann's |k| eps <= 1 can hold on every arc


def test_world_limits_fit_the_rover(world: Plan) -> None:
    assert check_limits(world, A, B, T) == ()


def test_world_braking_is_physically_possible(world: Plan) -> None:
    # Over a segment of length L, braking at B takes vh_from down to at most vh_to, and
    # full throttle A takes vl_from up to at least vl_to.
    for segment in world.segments:
        origin = world.waypoint(segment.from_id)
        destination = world.waypoint(segment.to_id)
        assert destination.vh**2 >= origin.vh**2 - 2 * B * segment.length, segment
        assert destination.vl**2 <= origin.vl**2 + 2 * A * segment.length, segment


def test_world_limits_are_reachable_under_the_monitor(world: Plan) -> None:
    # The stricter, straight-line rule of speed_conflicts (from the loop invariant J).
    assert speed_conflicts(world, A, B, EPS) == ()


def test_world_speed_ranges_match_the_paper() -> None:
    def limit_values(name: str) -> set[float]:
        plan = load_plan(world_path(name))
        return {bound for w in plan.waypoints.values() for bound in (w.vl, w.vh)}

    rect = limit_values("rect")
    assert min(rect) == 0.0 and max(rect) == 18.0
    assert limit_values("turns") == {0.0, 11.0, 18.0}
    clover = limit_values("clover")
    assert min(clover) == 3.0 and max(clover) == 42.0


def test_turns_world_splits_its_half_circles() -> None:
    plan = load_plan(world_path("turns"))
    assert plan.segment_count == 16
    assert plan.successors("hp2_in") == ("hp2_in~hp2_out#1",)
    assert plan.waypoint("hp2_in~hp2_out#1").vh == 11.0
    assert plan.segment("hp2_in", "hp2_in~hp2_out#1").k < 0.0  # the right-hand hairpin


def test_world_path_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown world 'moon'; known worlds: rect, turns, clover"):
        world_path("moon")
