"""Exact batched assignment (planning.matching) against scipy's linear_sum_assignment."""

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from planning.matching import matched_costs, min_cost_assignment


def _scipy_totals(cost: torch.Tensor) -> np.ndarray:
    c = cost.double().numpy()
    return np.array([p[linear_sum_assignment(p)].sum() for p in c])


def _check_valid(cost: torch.Tensor, total: torch.Tensor, assign: torch.Tensor) -> None:
    """Every matched column is distinct, min(R, C) rows are matched, and total is their sum."""
    rows, cols = cost.shape[-2:]
    assert assign.shape == cost.shape[:-1]
    assert ((assign >= 0).sum(-1) == min(rows, cols)).all()
    for a in assign.tolist():
        used = [j for j in a if j >= 0]
        assert len(set(used)) == len(used) and all(j < cols for j in used)
    per_row, matched = matched_costs(cost, assign)
    torch.testing.assert_close(per_row.sum(-1), total)
    assert (matched == (assign >= 0)).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", range(1, 9))
def test_square_random_equals_scipy(k: int, dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(k)
    cost = torch.rand(64, k, k, generator=g, dtype=torch.float64).to(dtype)
    total, assign = min_cost_assignment(cost)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(total.double().numpy(), _scipy_totals(cost), rtol=tol, atol=tol)
    _check_valid(cost, total, assign)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", range(1, 9))
def test_tie_heavy_integer_costs_equal_scipy(k: int, dtype: torch.dtype) -> None:
    """Costs from {0, 1, 2}: many optimal assignments; the optimum must still be exact."""
    g = torch.Generator().manual_seed(100 + k)
    cost = torch.randint(0, 3, (128, k, k), generator=g).to(dtype)
    total, assign = min_cost_assignment(cost)
    assert (total.double().numpy() == _scipy_totals(cost)).all()
    _check_valid(cost, total, assign)


@pytest.mark.parametrize("shape", [(3, 8), (8, 3), (1, 6), (6, 1), (5, 7), (7, 5), (8, 7)])
def test_rectangular_equals_scipy(shape: tuple[int, int]) -> None:
    g = torch.Generator().manual_seed(sum(shape))
    for cost in (torch.rand(64, *shape, generator=g, dtype=torch.float64),
                 torch.randint(0, 2, (64, *shape), generator=g).double()):
        total, assign = min_cost_assignment(cost)
        np.testing.assert_allclose(total.numpy(), _scipy_totals(cost), rtol=1e-12, atol=1e-12)
        _check_valid(cost, total, assign)


def test_ties_break_deterministically_and_independently_of_the_batch() -> None:
    """All-equal costs give the identity (lowest column first); a problem's answer does not
    depend on its neighbours in the batch."""
    total, assign = min_cost_assignment(torch.ones(2, 6, 6))
    assert (assign == torch.arange(6)).all() and (total == 6).all()
    g = torch.Generator().manual_seed(7)
    cost = torch.randint(0, 2, (50, 8, 8), generator=g).float()
    _, full = min_cost_assignment(cost)
    _, alone = min_cost_assignment(cost[13:14])
    _, again = min_cost_assignment(cost)
    assert (full[13] == alone[0]).all() and (full == again).all()


def test_leading_dims_and_known_answer() -> None:
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    total, assign = min_cost_assignment(cost.expand(2, 3, 3, 3))
    assert total.shape == (2, 3) and (total == 5.0).all()
    assert (assign == torch.tensor([1, 0, 2])).all()


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="1..8"):
        min_cost_assignment(torch.zeros(2, 9, 9))
    with pytest.raises(ValueError, match="floating"):
        min_cost_assignment(torch.zeros(2, 3, 3, dtype=torch.long))
