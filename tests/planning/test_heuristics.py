"""Algorithms 1-3 on hand-built 2-D latents, values worked out by hand."""

import pytest
import torch

from planning.heuristics import heuristic, interchangeable, l2, pairwise_sq_dist, sequential

DELTA = 0.175

# Goal: three objects at (0, 0), (1, 0), (0, 1).
GOAL = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


def test_interchangeable_matches_then_scores_each_pair() -> None:
    # Predicted objects listed in another order: p0 ~ goal 2, p1 ~ goal 0, p2 far (held).
    pred = torch.tensor([[0.0, 1.2], [0.1, 0.0], [3.0, 3.0]])
    # Matching: p0->g2 (d 0.04), p1->g0 (d 0.01), p2->g1 (d 4 + 9 = 13); any other assignment
    # costs more. Terms: 0.04 (< delta), 0.01 (< delta), p2 far and in hand -> 1.
    h = interchangeable(pred, GOAL, torch.tensor([0.1, 0.2, 0.9]), DELTA)
    torch.testing.assert_close(h, torch.tensor(1.05))
    # Same prediction, p2 not in hand -> 2 instead of 1; probability exactly 0.5 is not in hand.
    h = interchangeable(pred, GOAL, torch.tensor([0.1, 0.2, 0.5]), DELTA)
    torch.testing.assert_close(h, torch.tensor(2.05))


def test_interchangeable_threshold_is_strict_and_near_objects_far_from_goal_cost_two() -> None:
    pred = torch.tensor([[0.0, 0.0], [1.0, 0.5], [0.0, 1.0]])  # p1 is 0.25 from g1: not < delta
    h = interchangeable(pred, GOAL, torch.zeros(3), delta=0.25)
    torch.testing.assert_close(h, torch.tensor(2.0))
    h = interchangeable(pred, GOAL, torch.zeros(3), delta=0.2501)
    torch.testing.assert_close(h, torch.tensor(0.25))


def test_interchangeable_discards_unmatched_objects() -> None:
    # Four predicted, three goal objects: the far fourth one (held or not) adds nothing.
    pred = torch.tensor([[1.0, 0.0], [9.0, 9.0], [0.0, 1.0], [0.0, 0.1]])
    for hand in (torch.zeros(4), torch.ones(4)):
        torch.testing.assert_close(interchangeable(pred, GOAL, hand, DELTA), torch.tensor(0.01))
    # Two predicted, three goal objects: only two pairs count.
    pred = torch.tensor([[0.0, 0.1], [5.0, 5.0]])
    # p0->g0 (0.01) and p1 takes the nearer leftover: g1 (16 + 25 = 41) vs g2 (25 + 16 = 41),
    # far and not in hand either way -> 2.
    torch.testing.assert_close(interchangeable(pred, GOAL, torch.zeros(2), DELTA),
                               torch.tensor(2.01))


def test_sequential_flag_rule() -> None:
    goal = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    order = torch.tensor([2, 0, 3, 1])  # demonstration placed slot 2, then 0, 3, 1
    # slot 2 close (d 0.01), slot 0 in hand (flag set -> +1), slot 3 in hand (flag cleared -> +3),
    # slot 1 far and on the ground (+2).
    pred = torch.tensor([[0.0, 5.0], [1.0, 4.0], [2.1, 0.0], [3.0, 6.0]])
    hand = torch.tensor([0.9, 0.0, 0.0, 0.8])
    torch.testing.assert_close(sequential(pred, goal, hand, DELTA, order), torch.tensor(6.01))
    # First object of the sequence on the ground and far: +2 clears the flag, so the held
    # second one costs 3; the remaining two are close: 2 + 3 + 0 + 0.
    pred = torch.tensor([[0.0, 5.0], [1.0, 0.0], [2.0, 3.0], [3.0, 0.0]])
    hand = torch.tensor([0.9, 0.0, 0.0, 0.0])
    order = torch.tensor([2, 0, 1, 3])
    torch.testing.assert_close(sequential(pred, goal, hand, DELTA, order), torch.tensor(5.0))
    # Close objects do not clear the flag: close, close, held (+1), far (+2).
    pred = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 3.0], [3.0, 3.0]])
    hand = torch.tensor([0.0, 0.0, 1.0, 0.0])
    torch.testing.assert_close(sequential(pred, goal, hand, DELTA, torch.arange(4)),
                               torch.tensor(3.0))


def test_sequential_uses_slots_not_matching() -> None:
    # Objects swapped relative to the goal: matching would give 0, the sequence gives 2 + 2.
    goal = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    pred = goal.flip(0)
    assert interchangeable(pred, goal, torch.zeros(2), DELTA) == 0
    torch.testing.assert_close(sequential(pred, goal, torch.zeros(2), DELTA, torch.arange(2)),
                               torch.tensor(4.0))


def test_l2_sums_matched_distances() -> None:
    pred = torch.tensor([[0.0, 1.5], [1.0, 2.0], [0.0, 0.0]])
    # Best matching: p2->g0 (0), p0->g2 (0.25), p1->g1 (4): 4.25; p1->g2 + p0->g1 = 1 + 3.25.
    torch.testing.assert_close(l2(pred, GOAL), torch.tensor(4.25))


def test_batched_over_leading_dims_matches_one_by_one() -> None:
    g = torch.Generator().manual_seed(0)
    pred = torch.randn(3, 5, 4, 6, generator=g)  # (members, candidates, K, D)
    goal = torch.randn(3, 1, 4, 6, generator=g)  # broadcast over candidates
    hand = torch.rand(3, 5, 4, generator=g)
    order = torch.tensor([3, 1, 0, 2])
    for name in ("interchangeable", "sequential", "l2"):
        out = heuristic(name, pred, goal, hand, 1.5, order)
        assert out.shape == (3, 5)
        for m in range(3):
            for c in range(5):
                one = heuristic(name, pred[m, c], goal[m, 0], hand[m, c], 1.5, order)
                torch.testing.assert_close(out[m, c], one)
    assert pairwise_sq_dist(pred, goal).shape == (3, 5, 4, 4)


def test_unknown_heuristic_and_missing_order() -> None:
    with pytest.raises(ValueError, match="unknown heuristic"):
        heuristic("nope", GOAL, GOAL, torch.zeros(3), DELTA)
    with pytest.raises(ValueError, match="order"):
        heuristic("sequential", GOAL, GOAL, torch.zeros(3), DELTA)


def test_match_costs_change_only_the_matching() -> None:
    # p0 on g0, p1 half-way to g1: every cost matches p0-g0, p1-g1 (far, on the ground: +2).
    goal = torch.tensor([[0.0, 0.0], [4.0, 0.0]])
    pred = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    for cost in ("sq_l2", "l2", "step"):
        torch.testing.assert_close(interchangeable(pred, goal, torch.zeros(2), DELTA, cost),
                                   torch.tensor(2.0))
    torch.testing.assert_close(l2(pred, goal, "l2"), torch.tensor(4.0))
    with pytest.raises(ValueError, match="unknown match cost"):
        interchangeable(pred, goal, torch.zeros(2), DELTA, "manhattan")
