"""The Aero 2 pitch dynamics and their RK4 integrator, written once.

The equations are written over *components* (theta, q, w0, w1) and a small array
namespace (:class:`Ops`), so the same lines serve three kinds of number:

* Python floats: the light path of the single Gymnasium environment (no array overhead);
* NumPy arrays: SciPy checks and analysis;
* PyTorch tensors: the batched environment and the differentiable safety lookahead.

Model (Quanser 1-DoF pitch model with the nonlinear gravity term)::

    theta'   = q
    Jp q'    = Dt (F(w0) - F(w1)) - Dp q - Ksp sin(theta)
    tau w_i' = K V_i - w_i,          V_i saturated to [-v_max, v_max]

with F(w) = Kpp w (nominal) and an inelastic end stop at |theta| = theta_stop
applied after every RK4 micro-step (theta is clamped and the outward rate removed).

Plant effects (fields of :class:`~physafe.dynamics.params.Aero2Params`, neutral by default,
and skipped in Python when neutral, so the nominal model runs exactly the lines it always
ran): rotor 1's own gain and time constant (``K1_scale``, ``tau1_scale``), a voltage dead
zone ``V - clip(V, -v_deadzone, v_deadzone)`` after saturation, Coulomb friction
``- Dc tanh(q / coulomb_rate)`` in the pitch torque (a smoothed sign: an exact sign makes a
fixed-step RK4 chatter around q = 0 and has no derivative for identification), and the
quadratic / asymmetric thrust of :func:`_thrust`. Parameters may also be torch tensors (the
fit of :mod:`physafe.identification`): a tensor-valued effect always takes the general path.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from physafe.dynamics.params import Aero2Params

CONTROL_DT = 0.1  # s, 10 Hz control (paper, Methodology)
SUBSTEPS = 5  # RK4 micro-steps per control step (paper, Methodology)


class Ops:
    """The handful of array operations the model needs, for one kind of number."""

    __slots__ = ("sin", "clip", "where", "abs", "stack", "logical_and", "logical_or", "tanh")

    def __init__(self, sin, clip, where, abs_, stack, logical_and, logical_or, tanh=None):
        self.sin, self.clip, self.where, self.abs, self.stack = sin, clip, where, abs_, stack
        self.logical_and, self.logical_or = logical_and, logical_or
        self.tanh = tanh  # only the Coulomb friction effect needs it


SCALAR_OPS = Ops(
    math.sin,
    lambda x, lo, hi: lo if x < lo else (hi if x > hi else x),
    lambda c, a, b: a if c else b,
    abs,
    tuple,
    lambda a, b: a and b,
    lambda a, b: a or b,
    math.tanh,
)
NUMPY_OPS = Ops(np.sin, np.clip, np.where, np.abs, lambda xs: np.stack(xs, axis=-1),
                np.logical_and, np.logical_or, np.tanh)
TORCH_OPS = Ops(torch.sin, torch.clamp, torch.where, torch.abs,
                lambda xs: torch.stack(xs, dim=-1), torch.logical_and, torch.logical_or,
                torch.tanh)


def ops_for(x: Any) -> Ops:
    """The namespace matching ``x`` (tensor, ndarray or float)."""
    if isinstance(x, torch.Tensor):
        return TORCH_OPS
    if isinstance(x, np.ndarray):
        return NUMPY_OPS
    return SCALAR_OPS


def _active(value, neutral: float) -> bool:
    """Whether an effect is on: an array parameter (being fitted) always is, and so is a
    symbolic one (a CasADi symbol: the shield's compiled certificate passes the parameters
    of the effects that are on as inputs)."""
    if isinstance(value, float):  # the light path first
        return value != neutral
    return isinstance(value, (torch.Tensor, np.ndarray)) or \
        type(value).__module__.startswith("casadi") or value != neutral


def _effects(p: Aero2Params) -> tuple[bool, bool, bool]:
    """Which optional effects are on: reverse thrust, Coulomb friction, rotor-1 asymmetry
    (decided once per integration: on floats these checks cost as much as the maths)."""
    return (_active(p.reverse_thrust_ratio, 1.0), _active(p.Dc, 0.0),
            _active(p.K1_scale, 1.0) or _active(p.tau1_scale, 1.0))


def _thrust(w, p: Aero2Params, ops: Ops, reverse: bool | None = None):
    """Rotor thrust in N for rotor speed ``w`` in rad/s."""
    force = p.kf * w * ops.abs(w) if p.thrust_quadratic else p.Kpp * w
    if _active(p.reverse_thrust_ratio, 1.0) if reverse is None else reverse:
        force = ops.where(w < 0, p.reverse_thrust_ratio * force, force)
    return force


def _derivatives(theta, q, w0, w1, v0, v1, p: Aero2Params, ops: Ops,
                 effects: tuple[bool, bool, bool] | None = None):
    """Time derivatives of the four state components; voltages already saturated.
    ``effects``: :func:`_effects` of ``p`` (computed here when None)."""
    reverse, coulomb, asymmetric = _effects(p) if effects is None else effects
    torque = p.Dt * (_thrust(w0, p, ops, reverse) - _thrust(w1, p, ops, reverse))
    dq = (torque - p.Dp * q - p.Ksp * ops.sin(theta)) / p.Jp
    if coulomb:
        dq = dq - p.Dc * ops.tanh(q / p.coulomb_rate) / p.Jp
    dw0 = (p.K * v0 - w0) / p.tau
    if asymmetric:
        dw1 = (p.K * p.K1_scale * v1 - w1) / (p.tau * p.tau1_scale)
    else:
        dw1 = (p.K * v1 - w1) / p.tau
    return q, dq, dw0, dw1


def effective_voltages(v0, v1, p: Aero2Params, ops: Ops):
    """Saturated voltages after the dead zone: what the motors act on, V."""
    v0 = ops.clip(v0, -p.v_max, p.v_max)
    v1 = ops.clip(v1, -p.v_max, p.v_max)
    if _active(p.v_deadzone, 0.0):
        v0 = v0 - ops.clip(v0, -p.v_deadzone, p.v_deadzone)
        v1 = v1 - ops.clip(v1, -p.v_deadzone, p.v_deadzone)
    return v0, v1


def _end_stop(theta, q, p: Aero2Params, ops: Ops):
    """Inelastic mechanical stop: clamp theta, drop the rate that points outward."""
    stop = p.theta_stop
    outward = ops.logical_or(ops.logical_and(theta >= stop, q > 0),
                             ops.logical_and(theta <= -stop, q < 0))
    return ops.clip(theta, -stop, stop), ops.where(outward, q * 0.0, q)


def rk4_components(
    state: tuple,
    voltages: tuple,
    p: Aero2Params,
    dt: float = CONTROL_DT,
    substeps: int = SUBSTEPS,
    ops: Ops | None = None,
) -> tuple:
    """Advance ``(theta, q, w0, w1)`` by ``dt`` seconds with zero-order-hold ``(V0, V1)``.

    Components may be floats, arrays or tensors of one common shape. Returns the new
    4-tuple. This is the single integrator behind every user of the physics.
    """
    if ops is None:
        ops = ops_for(state[0])
    v0, v1 = effective_voltages(voltages[0], voltages[1], p, ops)
    h = dt / substeps
    half, sixth = 0.5 * h, h / 6.0
    th, q, w0, w1 = state
    fx = _effects(p)
    for _ in range(substeps):
        a = _derivatives(th, q, w0, w1, v0, v1, p, ops, fx)
        b = _derivatives(
            th + half * a[0], q + half * a[1], w0 + half * a[2], w1 + half * a[3],
            v0, v1, p, ops, fx,
        )
        c = _derivatives(
            th + half * b[0], q + half * b[1], w0 + half * b[2], w1 + half * b[3],
            v0, v1, p, ops, fx,
        )
        d = _derivatives(
            th + h * c[0], q + h * c[1], w0 + h * c[2], w1 + h * c[3], v0, v1, p, ops, fx
        )
        th = th + sixth * (a[0] + 2.0 * (b[0] + c[0]) + d[0])
        q = q + sixth * (a[1] + 2.0 * (b[1] + c[1]) + d[1])
        w0 = w0 + sixth * (a[2] + 2.0 * (b[2] + c[2]) + d[2])
        w1 = w1 + sixth * (a[3] + 2.0 * (b[3] + c[3]) + d[3])
        th, q = _end_stop(th, q, p, ops)
    return th, q, w0, w1


def f(x, u, p: Aero2Params | None = None):
    """Continuous-time dynamics x' = f(x, u).

    x: (..., 4) [theta rad, theta_dot rad/s, omega0 rad/s, omega1 rad/s];
    u: (..., 2) motor voltages in V (saturated to +/-v_max). Returns (..., 4).
    The end stop is a constraint on the state and is applied by the integrator.
    """
    p = p or Aero2Params()
    ops = ops_for(x)
    v0, v1 = effective_voltages(u[..., 0], u[..., 1], p, ops)
    return ops.stack(
        _derivatives(x[..., 0], x[..., 1], x[..., 2], x[..., 3], v0, v1, p, ops)
    )


def rk4_step(x, u, p: Aero2Params | None = None, dt: float = CONTROL_DT,
             substeps: int = SUBSTEPS):
    """One control step of RK4 for arrays or tensors.

    x: (..., 4), u: (..., 2) volts, held constant over ``dt``. Returns (..., 4).
    Differentiable when given tensors that require grad.
    """
    if not dt > 0:
        raise ValueError(f"dt = {dt!r}: must be > 0 seconds")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps = {substeps!r}: must be an integer >= 1")
    p = p or Aero2Params()
    ops = ops_for(x)
    state = (x[..., 0], x[..., 1], x[..., 2], x[..., 3])
    out = rk4_components(state, (u[..., 0], u[..., 1]), p, dt, int(substeps), ops)
    return ops.stack(out)


def torch_integrator(p: Aero2Params, dt: float = CONTROL_DT, substeps: int = SUBSTEPS,
                     compile: bool = False, dynamic: bool = False):
    """``step(theta, q, w0, w1, v0, v1) -> (theta, q, w0, w1)`` on (B,) tensors.

    The same :func:`rk4_components`; with ``compile=True`` it is wrapped in ``torch.compile``
    (fused forward and backward kernels, ~30x faster here for the differentiable lookahead).
    Shapes are static: one graph per batch size and grad mode (a training run needs three;
    TorchDynamo keeps at most 8 per function, shared by equal-valued params, and runs
    eagerly beyond that). ``dynamic=True`` measured 1.7x slower for the lookahead's backward.
    ``dynamic=True`` compiles one graph for every batch size (the screened lookahead,
    whose batch changes from minibatch to minibatch).
    If compilation fails (no C++ compiler, unsupported platform) it warns once and runs
    eagerly.
    """

    def step(theta, q, w0, w1, v0, v1):
        return rk4_components((theta, q, w0, w1), (v0, v1), p, dt, substeps, TORCH_OPS)

    def step_any_batch(theta, q, w0, w1, v0, v1):
        # a code object of its own: dynamo's graphs (and their limit) are per code object,
        # so the static graphs of ``step`` never meet the dynamic ones
        return rk4_components((theta, q, w0, w1), (v0, v1), p, dt, substeps, TORCH_OPS)

    if not compile:
        return step
    return compile_with_fallback(step_any_batch if dynamic else step, dynamic=dynamic)


def compile_with_fallback(fn, dynamic: bool = False, options: dict | None = None,
                          specialize_float: bool = False):
    """``torch.compile(fn)``, falling back to ``fn`` itself (with one warning) when the
    backend fails (no C++ compiler, unsupported platform); the eager function computes the
    same values up to floating-point rounding.

    ``dynamic``, ``options``: as :func:`torch.compile`. ``specialize_float``: TorchDynamo
    keeps Python floats (the model's parameters) as constants instead of symbolic inputs,
    which spares a dynamic-shape compile a ~1 s restart of its analysis per graph and
    process; but kernels with constant floats round differently from the symbolic ones
    (it changed a 1M-step run's numbers when tried on every graph), so only for graphs
    whose exact bits no result depends on.
    Two torch compile-time flags are set around each call and then put back to their
    previous values (not thread-safe: concurrent first calls from several threads of one
    process may see each other's settings).
    """
    state = {"fn": torch.compile(fn, dynamic=dynamic, options=options)}
    import torch._dynamo.config as dynamo_config
    import torch._functorch.config as functorch_config

    def guarded(*args):
        # AOTAutograd's on-disk cache refuses graphs with a custom autograd.Function (the
        # lookahead's straight-through clip) unless this flag is set; its cache key hashes
        # the function's traced forward and backward, so an edited function misses, never a
        # stale hit (checked). Without it every process re-traced the whole unroll (~35 s).
        # Both flags are set around the call (compiles happen lazily, inside it) and
        # restored, so user code in the same process keeps its own settings.
        allow = functorch_config.autograd_cache_allow_custom_autograd_functions
        specialize = dynamo_config.specialize_float
        functorch_config.autograd_cache_allow_custom_autograd_functions = True
        if specialize_float:
            dynamo_config.specialize_float = True
        try:
            return state["fn"](*args)
        except Exception as err:  # noqa: BLE001 - any backend failure falls back to eager
            if state["fn"] is fn:
                raise
            import warnings

            warnings.warn(f"torch.compile failed ({type(err).__name__}: {err}); running "
                          f"{fn.__name__} eagerly", RuntimeWarning, stacklevel=2)
            state["fn"] = fn
            return fn(*args)
        finally:
            functorch_config.autograd_cache_allow_custom_autograd_functions = allow
            dynamo_config.specialize_float = specialize

    return guarded


def compile_static(fn, options: dict | None = None):
    """``fn`` compiled by Inductor without TorchDynamo, for a function called many times with
    the same tensor layouts (an environment's step); falls back to ``fn`` (one warning)
    when the backend fails.

    ``fn(*args)``: each argument a tensor or None; returns a dict of tensors or None. On
    the first call with a new signature (which arguments are None, and every tensor's
    shape, stride, dtype and device) ``fn`` is traced with ``make_fx`` and compiled by
    Inductor's ``compile_fx`` (its on-disk graph cache makes later processes fast: ~2 s). A
    call then only looks its signature up: no Dynamo frame and no guards, ~1/3 of a
    ``torch.compile``'d call of the Aero 2 step (about 37 against 116 us for 10 envs,
    measured on 2 busy cores). The trace is one straight-line graph: ``fn`` must not branch
    on tensor values. Forward only: inputs that require grad run ``fn`` eagerly. The
    kernels are Inductor's, as under ``torch.compile``: the same values up to rounding.
    """
    cache: dict = {}
    state = {"failed": False}

    def trace(args):
        from torch._guards import TracingContext, tracing
        from torch._inductor.compile_fx import compile_fx
        from torch._subclasses.fake_tensor import FakeTensorMode
        from torch.fx import config as fx_config
        from torch.fx.experimental.proxy_tensor import make_fx
        from torch.fx.experimental.symbolic_shapes import ShapeEnv

        present = [i for i, a in enumerate(args) if a is not None]
        layout: dict = {}

        def flat(*tensors):
            full = list(args)
            for i, t in zip(present, tensors):
                full[i] = t
            out = fn(*full)
            layout["keys"] = [k for k, v in out.items() if v is not None]
            layout["none"] = [k for k, v in out.items() if v is None]
            return tuple(out[k] for k in layout["keys"])

        tensors = [args[i] for i in present]
        # without FX's per-node stack traces (error messages only): ~5 s of a group step's
        # trace
        emit = fx_config.do_not_emit_stack_traces
        fx_config.do_not_emit_stack_traces = True
        try:
            graph = make_fx(flat)(*tensors)
        finally:
            fx_config.do_not_emit_stack_traces = emit
        # a tracing context with a shape environment: without one Inductor bypasses its
        # on-disk graph cache and every process compiles again (~40 s for the Aero 2 step)
        with tracing(TracingContext(FakeTensorMode(shape_env=ShapeEnv()))):
            compiled = compile_fx(graph, tensors, config_patches=options)
        return compiled, present, layout["keys"], layout["none"]

    def call(*args):
        if state["failed"]:
            return fn(*args)
        key = tuple(None if a is None else (a.shape, a.stride(), a.dtype, a.device,
                                            a.requires_grad) for a in args)
        entry = cache.get(key)
        if entry is None:
            if any(a is not None and a.requires_grad for a in args):
                return fn(*args)
            try:
                entry = cache[key] = trace(args)
            except Exception as err:  # noqa: BLE001 - any backend failure falls back to eager
                import warnings

                warnings.warn(f"Inductor compile failed ({type(err).__name__}: {err}); "
                              f"running {fn.__name__} eagerly", RuntimeWarning, stacklevel=2)
                state["failed"] = True
                return fn(*args)
        compiled, present, keys, none = entry
        out = dict(zip(keys, compiled(*[args[i] for i in present])))
        for k in none:
            out[k] = None
        return out

    call.signatures, call.state = cache, state  # what was compiled (tests, diagnostics)
    return call
