"""The on-disk compile cache covers the lookahead's graph (a custom autograd.Function).

AOTAutograd refuses to cache graphs that contain a custom ``autograd.Function`` unless a
flag is set; without it every new process re-traced the whole compiled unroll (~35 s of a
1M-step run's first update). :func:`~physafe.dynamics.model.compile_with_fallback` sets
the flag around each call and restores it. Checked here in two fresh processes sharing a
fresh cache directory: the second loads the graph (a cache hit, no bypass) and computes
the eager gradient of :func:`~physafe.safety.lookahead.clip_straight_through`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

SCRIPT = r"""
import json, torch
import torch._functorch.config as functorch_config
from torch._dynamo.utils import counters
from physafe.dynamics.model import compile_with_fallback
from physafe.safety.lookahead import clip_straight_through

def loss(a):
    return ((clip_straight_through(3.0 * a) - 2.0) ** 2).sum()

a = torch.tensor([-0.5, -0.2, 0.1, 0.3, 0.6], requires_grad=True)
compile_with_fallback(loss, dynamic=True)(a).backward()
print(json.dumps({"grad": a.grad.tolist(), "aot": dict(counters["aot_autograd"]),
                  "flag_after": functorch_config.autograd_cache_allow_custom_autograd_functions}))
"""


def _run(cache_dir):
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(cache_dir), OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=600, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.compile
@pytest.mark.slow
def test_second_process_loads_the_custom_function_graph_from_the_disk_cache(tmp_path):
    first, second = _run(tmp_path), _run(tmp_path)
    assert first["aot"].get("autograd_cache_bypass", 0) == 0, first
    assert first["aot"].get("autograd_cache_saved", 0) >= 1, first
    assert second["aot"].get("autograd_cache_hit", 0) >= 1, second
    assert second["aot"].get("autograd_cache_miss", 0) == 0, second
    # by hand: d/da (clip(3a) - 2)^2 = 6 (3a - 2) inside |3a| <= 1; at a = -0.5 (3a = -1.5,
    # clipped to -1) the gradient 3 * 2 * (-1 - 2) = -18 passes (descent moves 3a back
    # up into the range); at a = 0.6 (3a = 1.8, clipped to 1) descent would push 3a further
    # out, so the straight-through rule blocks it: 0
    expected = [-18.0, 6 * (-0.6 - 2), 6 * (0.3 - 2), 6 * (0.9 - 2), 0.0]
    for g in (first["grad"], second["grad"]):
        assert g == pytest.approx(expected, rel=1e-6)
    # the process's own setting is back after every call
    assert first["flag_after"] is False and second["flag_after"] is False


EDITED = r"""
import json, torch
from torch._dynamo.utils import counters
from physafe.dynamics.model import compile_with_fallback

class Scaled(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a):
        return 2.0 * a

    @staticmethod
    def backward(ctx, grad):
        return grad * BACKWARD_FACTOR

a = torch.tensor([0.5, -1.0], requires_grad=True)
compile_with_fallback(lambda x: Scaled.apply(x).sum(), dynamic=True)(a).backward()
print(json.dumps({"grad": a.grad.tolist(), "aot": dict(counters["aot_autograd"])}))
"""


@pytest.mark.compile
@pytest.mark.slow
def test_an_edited_backward_misses_the_cache_instead_of_loading_the_old_graph(tmp_path):
    def run(factor):
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path), OMP_NUM_THREADS="1")
        code = EDITED.replace("BACKWARD_FACTOR", repr(factor))
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=600, check=True).stdout
        return json.loads(out.strip().splitlines()[-1])

    first, again, edited = run(1.0), run(1.0), run(3.0)
    assert first["grad"] == again["grad"] == [1.0, 1.0]
    assert again["aot"].get("autograd_cache_hit", 0) >= 1, again
    assert edited["grad"] == [3.0, 3.0]  # the edited backward ran, not the cached one
    assert edited["aot"].get("autograd_cache_hit", 0) == 0, edited
    assert edited["aot"].get("autograd_cache_miss", 0) >= 1, edited


def test_flags_are_restored_after_a_call_and_after_a_backend_failure(monkeypatch):
    import torch._dynamo.config as dynamo_config
    import torch._functorch.config as functorch_config

    from physafe.dynamics import model

    before = (functorch_config.autograd_cache_allow_custom_autograd_functions,
              dynamo_config.specialize_float)
    seen = []

    def broken_backend(fn, **kwargs):
        def run(*args):
            seen.append((functorch_config.autograd_cache_allow_custom_autograd_functions,
                         dynamo_config.specialize_float))
            raise RuntimeError("no C++ compiler")
        return run

    monkeypatch.setattr(model.torch, "compile", broken_backend)
    for specialize in (False, True):
        seen.clear()
        wrapped = model.compile_with_fallback(lambda x: 2.0 * x, specialize_float=specialize)
        with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
            out = wrapped(torch.ones(2))
        assert out.tolist() == [2.0, 2.0]  # the eager function's result
        # set while the compiled function ran (floats specialised only where asked)
        assert seen == [(True, specialize or before[1])]
        after = (functorch_config.autograd_cache_allow_custom_autograd_functions,
                 dynamo_config.specialize_float)
        assert after == before
        assert wrapped(torch.ones(1)).tolist() == [2.0]  # eager from now on
        assert seen == [(True, specialize or before[1])]

    def working_backend(fn, **kwargs):
        def run(*args):
            seen.append((functorch_config.autograd_cache_allow_custom_autograd_functions,
                         dynamo_config.specialize_float))
            return fn(*args)
        return run

    monkeypatch.setattr(model.torch, "compile", working_backend)
    seen.clear()
    wrapped = model.compile_with_fallback(lambda x: 3.0 * x, specialize_float=True)
    assert wrapped(torch.ones(2)).tolist() == [3.0, 3.0]
    assert seen == [(True, True)]
    assert (functorch_config.autograd_cache_allow_custom_autograd_functions,
            dynamo_config.specialize_float) == before
