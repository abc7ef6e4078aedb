"""The simulated teach-in: minimum-jerk strokes and the virtual hand moving the compliant arm."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wamctl import robot
from wamctl.backend import create_backend
from wamctl.cli.teach import record
from wamctl.tasks.ballcup.scene import RIM_SITE, build_spec
from wamctl.tasks.ballcup.teach import BALLCUP_SCRIPT, CATCH_REACH, HandScript, Stroke, VirtualHand, minimum_jerk


@pytest.fixture(autouse=True)
def _tmp_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def test_minimum_jerk_profile_rests_at_both_ends_and_is_symmetric():
    s = np.linspace(0, 1, 101)
    m, dm, ddm = minimum_jerk(s)
    assert (m[0], m[-1], dm[0], dm[-1], ddm[0], ddm[-1]) == (0, 1, 0, 0, 0, 0)
    np.testing.assert_allclose(m + m[::-1], 1.0, atol=1e-12)
    inner = slice(1, -1)  # central differences
    np.testing.assert_allclose(np.gradient(m, s)[inner], dm[inner], atol=5e-3)
    np.testing.assert_allclose(np.gradient(dm, s)[inner], ddm[inner], atol=2e-2)
    assert minimum_jerk(-0.5)[0] == 0 and minimum_jerk(1.5)[0] == 1


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0.1, 1.0), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
                min_size=1, max_size=4), st.floats(0.0, 5.0))
def test_script_velocity_is_the_derivative_of_its_offset(strokes, t):
    script = HandScript.from_vector(np.array(strokes).ravel())
    h = 1e-6
    p_plus, _ = script.offset(t + h)
    p_minus, _ = script.offset(t - h)
    _, v = script.offset(t)
    np.testing.assert_allclose((p_plus - p_minus) / (2 * h), v, atol=1e-4)
    end, v_end = script.offset(script.duration)
    np.testing.assert_allclose(end, np.sum([[dx, 0, dz] for _, dx, dz in strokes], axis=0), atol=1e-12)
    assert not v_end.any()


def test_script_round_trips_and_rejects_bad_strokes():
    assert HandScript.from_dict(BALLCUP_SCRIPT.to_dict()) == BALLCUP_SCRIPT
    with pytest.raises(ValueError, match="duration"):
        Stroke(0.0, (0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match="catch_reaction"):
        HandScript(BALLCUP_SCRIPT.strokes, catch_reaction=-0.1)


BLIND_SCRIPT = dataclasses.replace(BALLCUP_SCRIPT, catch_reaction=None)


def test_virtual_hand_moves_the_gravity_compensated_arm_along_the_script():
    """The rim follows the hand with a human-like lag, and the arm is what moved."""
    with create_backend("sim", scene=build_spec()) as backend:
        backend.reset(robot.START)
        hand = VirtualHand(backend, BLIND_SCRIPT)
        start = backend.site_position(RIM_SITE)
        rims = []

        def follow(k, state):
            hand(k, state)
            rims.append(backend.site_position(RIM_SITE))

        recording = record(backend, BLIND_SCRIPT.duration, on_tick=follow)
    rims = np.array(rims)
    t = (np.arange(len(rims)) + 1) * backend.period
    target = np.array([start + BLIND_SCRIPT.offset(tk)[0] for tk in t])
    error = np.linalg.norm(rims - target, axis=1)
    travel = np.linalg.norm(np.diff(target, axis=0), axis=1).sum()
    assert travel > 1.0                      # the script really moves (> 1 m of hand path)
    assert np.median(error) < 0.03 and error.max() < 0.15
    assert np.linalg.norm(rims[-1] - target[-1]) < 0.02     # and ends where the hand ends
    assert np.ptp(recording["q"], axis=0)[[1, 3, 5]].min() > 0.2  # shoulder, elbow, wrist pitch moved


def _teach(script):
    from wamctl.tasks.ballcup.kinematics import CupKinematics
    from wamctl.tasks.ballcup.reward import ball_in_cup
    from wamctl.tasks.ballcup.scene import BallCupConfig

    config = BallCupConfig()
    with create_backend("sim", scene=build_spec(config)) as backend:
        backend.reset(robot.START)
        hand = VirtualHand(backend, script)
        recording = record(backend, script.duration, on_tick=hand)
    cup = CupKinematics(config).path(recording["q"])
    caught = ball_in_cup(recording["ball"][-1], cup.bottom[-1], cup.axis[-1], config.cup_depth,
                         config.cup_inner_radius)
    return recording, cup, caught, hand


def _closest_under_the_falling_ball(recording, cup) -> float:
    """How close [m] the rim centre came (horizontally) to the ball while it fell the last
    15 cm towards the rim plane."""
    ball = recording["ball"]
    above = ball[:, 2] - cup.rim[:, 2]
    falling = np.r_[False, np.diff(ball[:, 2]) < 0] & (above > 0) & (above < 0.15)
    return float(np.hypot(*(ball[falling, :2] - cup.rim[falling, :2]).T).min())


def test_the_person_watches_the_falling_ball_and_brings_the_cup_under_it():
    """The built-in teach-in: the person throws, watches the falling ball (0.15 s late)
    and reaches with the cup for it; the same strokes thrown blind leave the cup
    several times farther from the ball. The hand reached no further than a person
    would, and the motion is not planar."""
    seen, cup_seen, _, hand = _teach(BALLCUP_SCRIPT)
    blind, cup_blind, _, _ = _teach(BLIND_SCRIPT)
    assert hand.catch_started is not None and hand.catch_weight == 1.0
    watching, not_watching = (_closest_under_the_falling_ball(r, c) for r, c in ((seen, cup_seen),
                                                                                    (blind, cup_blind)))
    assert watching < 0.5 * not_watching, (watching, not_watching)
    reach = np.linalg.norm(cup_seen.rim[-1, :2] - cup_blind.rim[-1, :2])
    assert 0.01 < reach < CATCH_REACH + 0.02
    assert np.ptp(seen["q"], axis=0)[[0, 2, 4, 6]].max() > 0.01   # not planar: J1/J3/J5/J7 move too


def test_the_hand_needs_a_simulator():
    class NotASim:
        period = 0.002

    with pytest.raises(TypeError, match="person teaches"):
        VirtualHand(NotASim(), BALLCUP_SCRIPT)
