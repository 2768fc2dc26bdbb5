"""The route-length oracle against closed-form shortest paths."""

import math

import pytest
from oracle import shortest_path_around_discs


def test_straight_line_when_nothing_blocks():
    assert shortest_path_around_discs([0, 0], [10, 0], [(5, 3, 1)]) == pytest.approx(10.0)


def test_one_disc_on_the_line():
    # tangent - arc - tangent: 2 sqrt(a^2 - r^2) + r (pi - 2 acos(r / a))
    a, r = 5.0, 2.0
    ref = 2 * math.sqrt(a * a - r * r) + r * (math.pi - 2 * math.acos(r / a))
    assert shortest_path_around_discs([0, 0], [10, 0], [(5, 0, r)]) == pytest.approx(ref, rel=1e-12)


def test_two_equal_discs_on_the_line():
    # around both on one side: tangent, arc to the top, the common outer tangent, arc, tangent
    a, b, r, L = 4.0, 11.0, 1.5, 15.0
    ref = 2 * math.sqrt(a * a - r * r) + 2 * r * (math.pi / 2 - math.acos(r / a)) + (b - a)
    got = shortest_path_around_discs([0, 0], [L, 0], [(a, 0, r), (b, 0, r)])
    assert got == pytest.approx(ref, rel=1e-12)


def test_a_gap_between_two_discs_is_used():
    # Two discs beside the line leave the straight line free; a third on it forces a detour
    # that must not cut through the others.
    d = [(5, 1.2, 1.0), (5, -1.2, 1.0)]
    assert shortest_path_around_discs([0, 0], [10, 0], d) == pytest.approx(10.0)
    got = shortest_path_around_discs([0, 0], [10, 0], d + [(8, 0, 0.5)])
    ref1 = shortest_path_around_discs([0, 0], [10, 0], [(8, 0, 0.5)])
    assert got >= ref1 - 1e-12
