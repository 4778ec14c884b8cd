"""The rules that take one action from the reflections on several imagined plans."""

from __future__ import annotations

import math

import pytest

from services.common.plan_choice import PLAN_CHOICES, choose, normalised

A, B, C = "pick up red", "pick up blue", "insert red"


def test_scores_are_normalised_over_the_scored_actions():
    table = normalised({A: -1.0, B: -3.0, C: -3.0})
    assert math.isclose(sum(math.exp(v) for v in table.values()), 1.0, rel_tol=1e-9)
    assert math.isclose(table[A] - table[B], 2.0, rel_tol=1e-9)


def test_each_rule_on_three_plans_where_they_disagree():
    judged = [
        (A, {A: -0.1, B: -3.0, C: -2.4}),  # the proposal's plan: its reflection keeps A
        (B, {A: -2.0, B: -0.2, C: -1.7}),  # keeps B
        (C, {A: -0.5, B: -4.0, C: -1.0}),  # C's own future argues for A
    ]
    assert choose("first", judged) == A
    assert choose("kept", judged) == A  # the best-ranked plan whose reflection keeps its first action
    assert choose("vote", judged) == A  # A twice, B once
    assert choose("sum", judged) == A
    # the plan whose reflection gives its own first action the most (normalised) probability
    own = {first: normalised(scores)[first] for first, scores in judged}
    assert choose("self", judged) == max(own, key=own.get)


def test_summing_overrules_the_proposals_plan_when_the_others_agree_against_it():
    judged = [(A, {A: -0.6, B: -0.9, C: -5.0}), (B, {A: -4.0, B: -0.1, C: -4.0}), (C, {A: -3.0, B: -0.3, C: -2.0})]
    assert choose("first", judged) == A
    assert choose("sum", judged) == B and choose("vote", judged) == B
    assert choose("kept", judged) == A  # the proposal's own reflection keeps it, however narrowly


def test_kept_falls_back_to_the_proposals_reflection_when_no_plan_is_kept():
    judged = [(A, {A: -2.0, C: -0.1}), (B, {A: -0.1, B: -2.0})]
    assert choose("kept", judged) == C


def test_a_vote_tie_goes_to_the_summed_log_probability():
    judged = [(A, {A: -0.1, B: -2.5}), (B, {A: -0.9, B: -0.6})]  # one vote each; A sums higher
    assert choose("vote", judged) == A


def test_bad_input_says_what_was_expected():
    with pytest.raises(ValueError, match=r"unknown plan choice 'best'; expected one of first, sum"):
        choose("best", [(A, {A: 0.0})])
    with pytest.raises(ValueError, match="at least one judged plan, got none"):
        choose("sum", [])
    with pytest.raises(ValueError, match="at least one action, got none"):
        normalised({})
    assert set(PLAN_CHOICES) == {"first", "sum", "self", "kept", "vote"}
