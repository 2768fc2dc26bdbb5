"""The plan's polish on few pairs tries both sides of the obstacles nearest the line.

Reference: the exact 2-D shortest path around the discs (tests/oracle.py). A DE route on
the longer side of a disc stays there under a plain descent (it keeps the side it starts
on); `_plan._polish_stage` with at most `POLISH_SIDES_MAX_PAIRS` pairs also starts on the
other sides and so ends near the geometric limit on every seed.
"""

from __future__ import annotations

import jax.random as jr
import pytest

from fdsjax import ADEA, PairsProblem, polish, solve_pairs
from fdsjax import _plan
from oracle import shortest_path_around_discs
from test_refine import DISCS, GOAL, START, _scenario


def test_few_pairs_polish_reaches_the_shorter_side():
    s = _scenario()
    prob = PairsProblem.from_scenario(s)
    floor = shortest_path_around_discs(START, GOAL, DISCS)
    plain, staged = [], []
    for k in range(6):
        sol = solve_pairs(prob, ADEA(population=10, groups=5), key=jr.key(k), generations=30)
        plain.append(float(polish(prob, sol, steps=60)[0].length[0, 0]) / floor)
        staged.append(float(_plan._polish_stage(s, prob, sol, 60)[0].length[0, 0]) / floor)
    assert max(plain) > 1.004, plain  # some seed's DE route is on the longer side ...
    assert all(1 - 1e-5 <= r <= 1.002 for r in staged), staged  # ... the stage leaves none
