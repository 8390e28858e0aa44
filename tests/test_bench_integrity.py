"""tools/bench_integrity.py's cases: the adversarial frames are made as described and classified against the truth."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

from bench_integrity import KINDS, make_cases, run_case  # noqa: E402


def test_cases_are_seeded_and_a_shorter_run_is_a_prefix():
    one, two = make_cases(27, 1), make_cases(27, 2)
    assert len(one) == len(KINDS) and [c.kind for c in one] == [k.name for k in KINDS]
    assert [c for c in two if c.index == 0] == one


@pytest.mark.slow
def test_each_class_is_classified_against_the_truth():
    cases = {c.kind: c for c in make_cases(27, 1)}
    outcomes = {kind: run_case(cases[kind])["outcome"] for kind in ("streaks", "mirrored", "wrong_time")}
    # a consistent frame with a streak is fixed within its sigma; a mirrored one is refused; a wrong
    # time gives a fix the frame cannot reveal (kilometres off, counted outside 3 sigma)
    assert outcomes == {"streaks": "ok", "mirrored": "refused", "wrong_time": "false fix"}, outcomes
