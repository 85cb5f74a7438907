"""C code generation of the linearisation: same numbers, clean fallback without a compiler."""

import shutil

import casadi as ca
import numpy as np

from planner.backends import codegen


def _function() -> ca.Function:
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2)
    return ca.Function("cg_probe", [x, p], [ca.sin(x) * p[0] + p[1], ca.jacobian(x**3, x)])


def test_compiled_function_gives_the_same_numbers(tmp_path, monkeypatch):
    monkeypatch.setenv("PLANNER_CACHE_DIR", str(tmp_path))
    f = _function()
    g = codegen.compiled(f)
    assert g is not f  # CI has a C compiler
    assert list(tmp_path.glob("cc-cg_probe-*.bundle"))
    x, p = np.array([0.1, -2.0, 3.0]), np.array([1.5, -0.5])
    for a, b in zip(f(x, p), g(x, p), strict=True):
        assert a.sparsity() == b.sparsity()
        np.testing.assert_array_equal(np.array(a), np.array(b))
    monkeypatch.setattr(codegen, "start", None)  # a second call must not compile
    h = codegen.compiled(f)  # loaded from the cache
    assert h.is_a("External")
    np.testing.assert_array_equal(np.array(h(x, p)[0]), np.array(f(x, p)[0]))


def test_no_compiler_keeps_the_interpreted_function(tmp_path, monkeypatch):
    monkeypatch.setenv("PLANNER_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(codegen, "compiler", lambda: None)
    f = _function()
    assert codegen.compiled(f) is f
    monkeypatch.setattr(codegen, "compiler", lambda: str(tmp_path / "no-such-cc"))
    assert codegen.compiled(f) is f  # a missing compiler binary is no error either
    monkeypatch.setattr(codegen, "compiler", lambda: shutil.which("false"))
    assert codegen.compiled(f) is f  # nor one that fails
    assert not list(tmp_path.glob("*.bundle")) and not list(tmp_path.glob(".cc-*"))


def test_planner_with_and_without_codegen_agree():
    from dataclasses import replace

    from planner import Planner, PlannerConfig
    cfg = PlannerConfig(max_obstacles=1, fallback_backends=())
    a = Planner(cfg)
    b = Planner(replace(cfg, rti_codegen_slots=0))
    for fa, fb in zip(_compiled_parts(a.backends[0].variants[1]),
                      _compiled_parts(b.backends[0].variants[1]), strict=True):
        assert fa.is_a("External") and not fb.is_a("External")
    n = cfg.horizon_steps
    x = np.array([0.2, -0.1, 0.9, 0.0, 0.1, 0.0, 0.0, 0.0])
    ref = np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0])
    obs = np.tile([1.2, 0.0, 1.0], (1, n + 1, 1))
    clr = np.full((1, n + 1), 0.5)
    for act in (np.array([False]), np.array([True])):
        pa = a.solve(x, np.array(cfg.u_ref), ref, obs, clr, act)
        pb = b.solve(x, np.array(cfg.u_ref), ref, obs, clr, act)
        assert pa.status == pb.status == "ok"
        np.testing.assert_allclose(pa.u_traj, pb.u_traj, atol=1e-9)


def _compiled_parts(var) -> list[ca.Function]:
    """The Functions a variant runs compiled: its linearisation and plan evaluation, and
    the shared Riccati recursion of the empty-active-set fast path."""
    return [var.lin.f, var.eval.f, var.ric.fn.f]


def test_a_warm_start_loads_the_compiled_twins_without_the_interpreted_ones(monkeypatch):
    from planner import Planner, PlannerConfig
    cfg = PlannerConfig(max_obstacles=1, fallback_backends=())
    Planner(cfg)  # the cache holds the variant and its libraries from here on
    seen: list[str] = []
    real = ca.Function.deserialize

    def recording(text: str) -> ca.Function:
        f = real(text)
        seen.append(f.name())
        return f

    monkeypatch.setattr(ca.Function, "deserialize", staticmethod(recording))
    warm = Planner(cfg).backends[0].variants[1]
    assert all(f.is_a("External") for f in _compiled_parts(warm))
    assert not {"rti_lin_1", "rti_riccati"} & set(seen)  # (evaluate is, once: the shifted plan's)
    # a library that does not load: the interpreted twins are deserialised and compiled
    # again (the constructor waits for the compiler)
    monkeypatch.setattr(codegen, "load", lambda name, library: None)
    seen.clear()
    cold = Planner(cfg).backends[0].variants[1]
    assert {"rti_lin_1", "rti_riccati"} <= set(seen)
    assert all(f.is_a("External") for f in _compiled_parts(cold))
    v = np.zeros(cold.lin.ins[0].size)
    p = np.linspace(0.0, 1.0, cold.lin.ins[1].size)
    for var in (warm, cold):
        var.lin.ins[0][:] = v
        var.lin.ins[1][:] = p
        var.lin()
    for a, b in zip(warm.lin.outs, cold.lin.outs, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_a_failing_compiler_leaves_the_variant_interpreted_and_ready(tmp_path, monkeypatch):
    from planner import Planner, PlannerConfig
    from planner.backends import rti
    monkeypatch.setenv("PLANNER_CACHE_DIR", str(tmp_path))
    cfg = PlannerConfig(horizon_steps=10, max_obstacles=1, fallback_backends=())
    monkeypatch.setattr(codegen, "compiler", lambda: shutil.which("false"))
    broken = Planner(cfg)
    var = broken.backends[0].variants[1]
    assert var.ready and not var.lin.f.is_a("External")
    assert broken.solve(np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0]), np.array(cfg.u_ref),
                        np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0]), np.zeros((1, 11, 3)),
                        np.zeros((1, 11)), np.array([False])).status == "ok"
    # the next start compiles what is cached, without building the expressions again
    monkeypatch.undo()
    monkeypatch.setenv("PLANNER_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(rti, "_variant_functions", None)
    again = Planner(cfg).backends[0].variants[1]
    assert all(f.is_a("External") for f in _compiled_parts(again))
