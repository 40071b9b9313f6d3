"""Planned runs (a driver that reads its pose): the fitness each arena really allows, checked
against the upper bound it must stay below and the controllers it must beat.

Three compilations: a 12-step run on two scenarios (fast tier), and the H-tree's and the paper
arena's eight scenarios (slow tier).
"""

import numpy as np
import pytest

from benchmarks import khepera_planned
from conftest import khepera_family
from rfvjax.tasks.khepera import bound as bounds
from rfvjax.tasks.khepera import paper_arena, planned, sim, turns


def test_route_and_shuttle_waypoints():
    sc = khepera_family(["LLR"])[0]  # target (-1.08, -0.6), last intersection (-0.72, -0.6)
    w = planned.route_and_shuttle(sc, near=-0.01, far=0.7, legs=3)
    np.testing.assert_allclose(w[:3], sc.intersections)
    np.testing.assert_allclose(w[3:], [[-1.09, -0.6], [-0.38, -0.6], [-1.09, -0.6], [-0.38, -0.6]], atol=1e-12)
    np.testing.assert_allclose(planned.route_and_shuttle(sc, legs=0)[-1], sc.target)
    with pytest.raises(ValueError, match="legs"):
        planned.route_and_shuttle(sc, legs=-1)
    with pytest.raises(ValueError, match=r"\(E, P, 2\)"):  # one scenario's waypoints for a two-scenario world
        planned.run_waypoints(sim.make_world(khepera_family(["LLR", "LRL"])), w[None])


def test_driver_moves_as_the_deadbeat_physics_says_and_stops_at_its_last_waypoint():
    fam = khepera_family(["LLR", "LRL"])  # start (0, -0.6) heading up the stem
    world = sim.make_world(fam)
    ahead, start = [0.0, -0.56], [0.0, -0.6]  # 4 cm ahead: five full-speed steps of 8 mm
    w = np.array([[ahead, start], [ahead, ahead]])  # then back (a half turn on the spot) / stop there
    _, bumped, traj = planned.run_waypoints_jit(world, w, sim.TaskConfig(steps=12))
    pose, motors, wp = (np.asarray(traj[k]) for k in ("pose", "motors", "waypoint"))
    assert not np.asarray(bumped).any()
    rate = 2 * 0.008 / 0.053  # rad per step on the spot at full wheel speed
    for e in range(2):
        np.testing.assert_allclose(np.diff(pose[e, :6, 1]), 0.008, atol=2e-6)  # full speed, straight
        np.testing.assert_allclose(pose[e, :6, [0, 2]], [[0.0] * 6, [np.pi / 2] * 6], atol=2e-6)
        assert list(wp[e, :6]) == [0, 0, 0, 0, 0, 1]  # reached at the fifth step's end
    # Scenario 0 turns on the spot towards the waypoint behind it, one step's full turn at a time.
    np.testing.assert_allclose(np.abs(np.diff(pose[0, 5:, 2])), rate, atol=2e-5)
    np.testing.assert_allclose(pose[0, 5:, :2], pose[0, 5:6, :2].repeat(7, 0), atol=2e-6)
    # Scenario 1's last waypoint is where it is: it stops (no spin on a zero-length gap).
    assert (motors[1, 5:] == 0).all()
    np.testing.assert_allclose(pose[1, 5:], pose[1, 5:6].repeat(7, 0), atol=1e-7)


def _run(scenarios, legs):
    fit, bumped, traj = khepera_planned.planned_run(scenarios, legs)
    return fit, bumped, traj["pose"], traj


@pytest.mark.slow
def test_htree_planned_shuttle_is_below_the_bound_and_far_above_the_controllers():
    fam = khepera_family()
    fit, bumped, poses, traj = _run(fam, legs=24)
    assert not bumped.any()
    for e, sc in enumerate(fam):
        assert turns.turns_taken(sc, poses[e, :, :2]) == list(sc.turns), sc.name
    # After arrival it drives back along the target's corridor past the last intersection (0.36
    # m from the target), turns on the spot 0.7 m out and heads back: the trial goes on, and
    # that earns more than staying.
    for e, sc in enumerate(fam):
        along = np.linalg.norm(poses[e, :, :2] - sc.target, axis=-1)
        arrival = int(np.argmax(along < 0.02))
        assert 0 < arrival < 350, sc.name
        far = along[arrival:].max()
        assert far > np.linalg.norm(np.subtract(sc.intersections[-1], sc.target)) + 0.3, sc.name
        assert along[-1] < far - 0.3, sc.name
    # The bound holds at every step, not only on the mean (float32 simulation, float64 bound).
    sb = np.stack([bounds.step_bounds(sc, 500) for sc in fam])
    assert (khepera_planned.terms(traj) <= sb + 1e-6).all()
    assert (fit <= sim.fitness_bound(fam, 500)).all()
    # Where the bound's credit goes (benchmarks/khepera_planned.py): five steps on the spot at each
    # of the route's three junctions, ten at each end of the shuttle; v (1 - d) well below the
    # bound; each step after arrival earns more than one before it.
    b = khepera_planned.breakdown(traj, sb)
    assert (abs(b["on the spot"] - 36) <= 2).all()
    assert (b["v(1-d)"] < 0.72).all() and (b["a at full speed"] > 0.1).all()
    assert (b["term after"] > b["term before"] + 0.1).all()
    # The bound is loosest after arrival (step 299): it credits 0.97 a step there, full speed at
    # the best place near the target, where the shuttle earns 0.69; before, 0.69-0.70 against 0.56.
    assert (b["bound after"] - b["term after"] > 0.25).all() and (b["bound before"] - b["term before"] < 0.16).all()
    # What the simulation allows is far above the hand-written memory controller (0.42-0.45 on
    # these scenarios) and the best evolved controller (0.44): 0.61, against a bound of 0.81.
    assert (fit > 0.6).all()


@pytest.mark.slow
def test_paper_arena_planned_route_is_between_the_memory_controller_and_the_bound():
    fam = paper_arena.family()
    fit, bumped, poses, traj = _run(fam, legs=0)
    assert not bumped.any()
    sb = np.stack([bounds.step_bounds(sc, 500) for sc in fam])
    assert (khepera_planned.terms(traj) <= sb + 1e-6).all()  # at every step
    for e, sc in enumerate(fam):
        assert turns.turns_taken(sc, poses[e, :, :2]) == list(sc.turns), sc.name
    bound = sim.fitness_bound(fam, 500)
    # The bound is within 0.04 of what a planned route reaches (0.914 against 0.949), and the
    # route beats the hand-written memory controller (0.893, test_khepera_sim).
    assert (fit <= bound).all() and (bound - fit < 0.04).all()
    assert fit.mean() > 0.91
