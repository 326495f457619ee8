"""The store of exported computations (`jaxslam.exported`): reuse without tracing, keys that
separate what must differ, fallbacks, damaged entries, and equal results."""

from __future__ import annotations

import functools
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import exported

TRACES: list[str] = []


class Model(eqx.Module):
    """An argument with arrays and static parts (a function, a name), as the library's cores."""

    w: jax.Array
    f: object = eqx.field(static=True)
    label: str = eqx.field(static=True)


class Out(eqx.Module):
    """An output Module with a static field (its treedef is stored with the computation)."""

    y: jax.Array
    label: str = eqx.field(static=True)


def _affine(scale: float):
    def f(x):
        return scale * x + 1.0

    return f


def _body(m: Model, x, n):
    TRACES.append(m.label)
    y = m.f(x) * m.w + n
    return {"y": y, "s": (jnp.sum(y), Out(y, m.label))}


def _filter_fn():
    return exported.Persistent(eqx.filter_jit(_body), "test_body", static_nonarrays=True)


@jax.jit
def _plain(a, b, k):
    TRACES.append("plain")
    return jnp.cumsum(a * k) + b


@pytest.fixture
def store(tmp_path):
    with exported.enabled(tmp_path / "exported"):
        yield tmp_path / "exported"


def _files(folder: Path) -> list[Path]:
    return sorted(folder.glob(f"*{exported.SUFFIX}")) if folder.exists() else []


def _equal(a, b) -> None:
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_new_wrapper_loads_the_stored_computation_without_tracing(store):
    m, x = Model(jnp.arange(3.0), _affine(2.0), "a"), jnp.linspace(0.0, 1.0, 3)
    ref = eqx.filter_jit(_body)(m, x, 0.5)  # plain path, for the values
    before = exported.stats()
    TRACES.clear()
    out = _filter_fn()(m, x, 0.5)
    assert TRACES == ["a"] and len(_files(store)) == 1
    assert exported.stats()["exported"] == before["exported"] + 1
    _equal(out, ref)
    assert isinstance(out["s"][1], Out) and out["s"][1].label == "a"

    # a fresh wrapper (as a fresh process has): read from the file, the body is not traced
    TRACES.clear()
    out2 = _filter_fn()(m, x, 0.5)
    assert TRACES == [] and exported.stats()["loaded"] == before["loaded"] + 1
    _equal(out2, ref)
    # the in-process table: no second load
    fn = _filter_fn()
    fn(m, x, 0.5)
    fn(m, x + 1.0, 0.5)
    assert exported.stats()["loaded"] == before["loaded"] + 2 and TRACES == []


def test_keys_separate_shapes_dtypes_statics_and_closures(store):
    x = jnp.ones(3)
    fn = _filter_fn()
    TRACES.clear()
    outs = [
        fn(Model(jnp.ones(3), _affine(2.0), "a"), x, 0.5),
        fn(Model(jnp.ones(3), _affine(3.0), "a"), x, 0.5),  # another captured constant
        fn(Model(jnp.ones(3), _affine(2.0), "b"), x, 0.5),  # another static string
        fn(Model(jnp.ones(4), _affine(2.0), "a"), jnp.ones(4), 0.5),  # another shape
        fn(Model(jnp.ones(3), _affine(2.0), "a"), x, 1.5),  # a static Python scalar
    ]
    # two lambdas on one line differ only by their constants
    f2, f3 = (lambda v: 2.0 * v[..., :]), (lambda v: 3.0 * v[..., :])  # noqa: E731
    outs += [fn(Model(jnp.ones(3), f2, "a"), x, 0.0), fn(Model(jnp.ones(3), f3, "a"), x, 0.0)]
    np.testing.assert_allclose(outs[5]["y"], 2.0)
    np.testing.assert_allclose(outs[6]["y"], 3.0)
    assert len(TRACES) == 7 and len(_files(store)) == 7
    np.testing.assert_allclose(outs[0]["y"], 3.5)
    np.testing.assert_allclose(outs[1]["y"], 4.5)
    np.testing.assert_allclose(outs[4]["y"], 4.5)
    # jax.jit flavour: Python scalars are weakly typed arrays, int and float keyed apart
    a = jnp.arange(4.0)
    ref1, ref2 = _plain(a, 1.0, 2.0), _plain(a, 1.0, 3.0)
    TRACES.clear()
    p = exported.Persistent(_plain, "test_plain")
    r1, r2 = p(a, 1.0, 2.0), p(a, 1.0, 3.0)
    assert TRACES == ["plain"]  # dynamic scalars: one signature
    np.testing.assert_array_equal(r1, ref1)
    np.testing.assert_array_equal(r2, ref2)
    p(a.astype(jnp.float32), 1.0, 2.0)
    p(a, 1, 2.0)
    assert TRACES == ["plain"] * 3


def test_values_without_a_stable_token_fall_back_to_the_jitted_function(store):
    class Local:  # a class defined in a function: no module-level name, keyed by address only
        def __call__(self, x):
            return x * 2.0

    fn = _filter_fn()
    before = exported.stats()["fallback"]
    out = fn(Model(jnp.ones(2), Local(), "c"), jnp.ones(2), 0.0)
    np.testing.assert_allclose(out["y"], 2.0)
    assert _files(store) == [] and exported.stats()["fallback"] == before + 1


def test_inside_a_trace_and_without_a_folder_the_call_is_the_jitted_one(tmp_path):
    p = exported.Persistent(_plain, "test_plain_off")
    a = jnp.arange(3.0)
    with exported.enabled(tmp_path / "ex"):
        out = jax.jit(lambda v: p(v, 0.0, 1.0))(a)  # tracers: not exported
        np.testing.assert_array_equal(out, jnp.cumsum(a))
        assert _files(tmp_path / "ex") == []
    assert exported.store_dir() is None
    np.testing.assert_array_equal(p(a, 0.0, 1.0), jnp.cumsum(a))
    assert _files(tmp_path / "ex") == []


def test_a_damaged_entry_is_traced_again_and_replaced(store):
    a = jnp.arange(5.0)
    exported.Persistent(_plain, "test_damaged")(a, 1.0, 1.0)
    (path,) = _files(store)
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 3])  # truncated
    before = exported.stats()
    TRACES.clear()
    out = exported.Persistent(_plain, "test_damaged")(a, 1.0, 1.0)
    np.testing.assert_array_equal(out, jnp.cumsum(a) + 1.0)
    assert TRACES == ["plain"]
    after = exported.stats()
    assert after["unreadable"] == before["unreadable"] + 1 and after["exported"] == before["exported"] + 1
    assert exported._read(path) is not None  # whole again
    assert sorted(store.iterdir()) == sorted([path] + _executables(store))  # no temporaries
    TRACES.clear()
    np.testing.assert_array_equal(exported.Persistent(_plain, "test_damaged")(a, 1.0, 1.0), out)
    assert TRACES == []


def _executables(folder: Path) -> list[Path]:
    return sorted(folder.glob(f"*{exported.EXE_SUFFIX}")) if folder.exists() else []


def test_a_new_wrapper_loads_the_stored_executable_without_lowering(store, monkeypatch):
    """Beside the computation the store keeps its executable for this host: a fresh wrapper (a
    fresh process) loads it and neither lowers nor compiles; a damaged one is compiled again and
    replaced; the results are the plain jit's, bit for bit."""
    a = jnp.linspace(0.0, 2.0, 7)
    ref = _plain(a, 0.25, 3.0)
    before = exported.stats()
    out = exported.Persistent(_plain, "test_exe")(a, 0.25, 3.0)
    np.testing.assert_array_equal(out, ref)
    (exe,) = _executables(store)
    assert exported.stats()["compiled"] == before["compiled"] + 1
    assert exe.name.startswith(_files(store)[0].name.removesuffix(exported.SUFFIX) + "-")

    lowered = []
    real_lower = jax.stages.Traced.lower
    monkeypatch.setattr(jax.stages.Traced, "lower", lambda self, *a, **k: lowered.append(1) or real_lower(self, *a, **k))
    TRACES.clear()
    out2 = exported.Persistent(_plain, "test_exe")(a, 0.25, 3.0)
    np.testing.assert_array_equal(out2, ref)
    assert TRACES == [] and lowered == []
    assert exported.stats()["executables"] == before["executables"] + 1

    good = exe.read_bytes()
    exe.write_bytes(good[: len(good) // 2])  # truncated
    np.testing.assert_array_equal(exported.Persistent(_plain, "test_exe")(a, 0.25, 3.0), ref)
    after = exported.stats()
    assert after["unreadable"] == before["unreadable"] + 1 and after["compiled"] == before["compiled"] + 2
    assert exe.read_bytes() != good[: len(good) // 2] and _executables(store) == [exe]

    # another host (CPU flags, XLA flags): another executable, never the stored one
    monkeypatch.setenv("XLA_FLAGS", (__import__("os").environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_fast_math=false").strip())
    exported._host_digest.cache_clear()
    try:
        np.testing.assert_array_equal(exported.Persistent(_plain, "test_exe")(a, 0.25, 3.0), ref)
        assert len(_executables(store)) == 2
    finally:
        monkeypatch.undo()
        exported._host_digest.cache_clear()


def test_the_environment_variable_turns_the_store_off(tmp_path, monkeypatch):
    monkeypatch.setenv(exported.ENV_VAR, "off")
    with exported.enabled(tmp_path / "ex"):
        assert exported.store_dir() is None


def test_the_library_functions_give_bit_identical_results_through_the_store(store):
    """The three stored library computations on small inputs: equal to their jitted path."""
    from jaxslam.smoother import mission

    rng = np.random.default_rng(0)
    k, n = 3, 8
    pp = mission.PreintegrationParams.make_shared_u(
        9.81, accelerometer_covariance=1e-4 * np.eye(3), gyroscope_covariance=1e-6 * np.eye(3),
        integration_covariance=1e-8 * np.eye(3))
    args = (pp, jnp.asarray(rng.normal(size=(k, 6)) * 1e-3), jnp.asarray(rng.normal(size=(k, n, 3))),
            jnp.asarray(rng.normal(size=(k, n, 3)) * 0.1), jnp.full((k, n), 0.005),
            jnp.asarray(np.arange(n)[None, :] < np.array([[8], [5], [1]])))
    ref = mission._integrate.jitted(*args)
    _equal(mission._integrate(*args), ref)
    assert any(p.name.startswith("mission_preintegration-") for p in _files(store))


def test_a_store_name_belongs_to_one_function():
    exported.Persistent(_plain, "test_unique")
    exported.Persistent(_plain, "test_unique")  # the same function again: a fresh wrapper
    with pytest.raises(ValueError, match="test_unique"):
        exported.Persistent(jax.jit(lambda a: a), "test_unique")


_STORE_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
import jaxslam  # float64
from jaxslam import exported
from jaxslam.batch.runner import enable_compilation_cache

@jax.jit
def f(a, k):  # a fusion feeding a dot: the kernel the re-serialized copy loses
    return jnp.concatenate([jnp.sin(a), jnp.cos(a)]).reshape(2, -1).T @ jnp.full(2, k)

enable_compilation_cache(sys.argv[1])
if sys.argv[2] == "jax-cache-only":  # exported and run, its executable left to JAX's cache
    def no_host():
        raise RuntimeError("no host description")
    exported._host_digest = no_host
out = exported.Persistent(f, "test_exe_subprocess")(jnp.linspace(0.0, 1.0, 50), 2.0)
print(json.dumps({"out": np.asarray(out).tolist(), "stats": exported.stats()}))
"""


def test_a_stored_executable_runs_when_the_jax_cache_was_warm(tmp_path):
    """The executable is stored from a fresh compilation even when JAX's compilation cache
    already holds it (an executable the cache returned cannot be serialized again in jaxlib
    0.10.2: the copy fails when run), and a third process runs the stored one: three fresh
    processes sharing one cache folder, equal results."""
    import json
    import os
    import subprocess
    import sys

    def run(mode):
        r = subprocess.run([sys.executable, "-c", _STORE_SCRIPT, str(tmp_path / "cache"), mode],
                           capture_output=True, text=True, timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    warm = run("jax-cache-only")  # the computation stored, its executable in JAX's cache only
    assert warm["stats"]["exported"] == 1 and warm["stats"]["compiled"] == 0, warm
    assert list((tmp_path / "cache" / "exported").glob(f"*{exported.EXE_SUFFIX}")) == []
    first = run("store")  # JAX's cache warm: the executable is compiled outside it and stored
    assert first["stats"]["loaded"] == 1 and first["stats"]["compiled"] == 1, first
    second = run("store")
    assert second["stats"]["executables"] == 1 and second["stats"]["compiled"] == 0, second
    a = np.linspace(0.0, 1.0, 50)
    ref = 2.0 * (np.sin(a) + np.cos(a))
    assert warm["out"] == first["out"] == second["out"]
    np.testing.assert_allclose(second["out"], ref, rtol=1e-14, atol=1e-15)
