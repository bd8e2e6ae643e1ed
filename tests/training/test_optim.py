"""The learning-rate schedules of the contrastive phase."""

import itertools
import math

import pytest

from training.optim import scheduled_lr


def test_constant_is_the_rate_after_the_warm_up():
    assert [scheduled_lr(1e-3, "constant", s, 100) for s in (0, 50, 99)] == [1e-3] * 3
    assert [scheduled_lr(1e-3, "constant", s, 100, warmup=4) for s in range(5)] == \
        pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3])


def test_cosine_starts_at_the_peak_halves_midway_and_ends_near_zero():
    lr = [scheduled_lr(2e-3, "cosine", s, 100) for s in range(100)]
    assert lr[0] == 2e-3 and lr[50] == pytest.approx(1e-3)
    assert 0 < lr[-1] < 1e-6 and all(a > b for a, b in itertools.pairwise(lr))
    assert scheduled_lr(2e-3, "cosine", 100, 100) == 0.0  # past the horizon: 0


def test_cosine_after_a_warm_up_decays_over_the_remaining_steps():
    lr = [scheduled_lr(1.0, "cosine", s, 110, warmup=10) for s in range(110)]
    assert lr[:10] == pytest.approx([(s + 1) / 10 for s in range(10)])
    assert lr[10] == 1.0 and lr[60] == pytest.approx(0.5)
    assert lr[35] == pytest.approx(0.5 * (1 + math.cos(math.pi / 4)))


def test_an_unknown_schedule_is_refused():
    with pytest.raises(ValueError, match="unknown learning-rate schedule 'step'"):
        scheduled_lr(1e-3, "step", 0, 10)
