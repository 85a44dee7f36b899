"""compile_static (physafe.dynamics.model): Inductor without Dynamo guards, so the cache
key (which arguments are None, shapes, strides, dtypes) is what keeps a call sound."""

from __future__ import annotations

import warnings

import pytest
import torch

from physafe.dynamics.model import compile_static


def _fn(x, y, z):
    out = x * 2.0 + y.sum(dim=0)
    return {"out": out, "extra": None if z is None else z + out[:1], "first": x[:, 0]}


@pytest.mark.compile
def test_compile_static_matches_eager_and_keys_on_layout():
    step = compile_static(_fn)
    x = torch.arange(12.0).reshape(3, 4)
    y = torch.ones(2, 4)
    got = step(x, y, None)
    assert got["extra"] is None
    torch.testing.assert_close(got["out"], x * 2 + 2, rtol=0, atol=0)
    torch.testing.assert_close(got["first"], torch.tensor([0.0, 4.0, 8.0]), rtol=0, atol=0)
    # the same shape, another stride (a transposed view): a signature of its own, right
    xt = torch.arange(12.0).reshape(4, 3).T
    torch.testing.assert_close(step(xt, y, None)["out"], xt * 2 + 2, rtol=0, atol=0)
    # a present optional argument, another shape, another dtype: each compiled anew
    z = torch.full((1, 4), 10.0)
    torch.testing.assert_close(step(x, y, z)["extra"], z + (x * 2 + 2)[:1], rtol=0, atol=0)
    torch.testing.assert_close(step(x[:2], y, None)["out"], x[:2] * 2 + 2, rtol=0, atol=0)
    xd = x.double()
    assert step(xd, y.double(), None)["out"].dtype == torch.float64
    assert len(step.signatures) == 5 and not step.state["failed"]
    # inputs that need a gradient run eagerly (the trace is forward only)
    xg = x.clone().requires_grad_(True)
    assert step(xg, y, None)["out"].grad_fn is not None
    assert len(step.signatures) == 5


@pytest.mark.compile
def test_compile_static_falls_back_with_a_warning():
    def data_dependent(x):
        return {"out": x[: int(x.sum().item()) % 3 + 1] * 2}  # a shape read from values

    step = compile_static(data_dependent)
    x = torch.ones(4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = step(x)["out"]
    torch.testing.assert_close(out, torch.full((2,), 2.0))
    assert step.state["failed"] and any("compile failed" in str(w.message) for w in caught)
