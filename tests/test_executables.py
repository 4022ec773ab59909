"""`jaxscan._executables`: compiled programs kept on disk under keys that need no tracing."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxscan import _executables

TRACES = []


class Scale(eqx.Module):
    """A module with an array field and a static one (a static changes the program)."""

    weights: jax.Array
    power: int = eqx.field(static=True)


def scaled_sum(scale: Scale, x, offset):
    TRACES.append(x.shape)
    return {"sum": jnp.sum(scale.weights * x**scale.power) + offset, "x": x}


kept = _executables.filter_jit(scaled_sum)
plain = eqx.filter_jit(scaled_sum)


def with_callback(x):
    jax.debug.callback(lambda value: None, x)
    return x + 1.0


kept_with_callback = _executables.filter_jit(with_callback)


def _fresh(monkeypatch):
    """Forget what this process loaded, as a new process would."""
    monkeypatch.setattr(_executables, "_loaded", {})
    TRACES.clear()


def test_outside_enabled_it_is_equinox_filter_jit(monkeypatch):
    _fresh(monkeypatch)
    scale = Scale(jnp.arange(3.0), 2)
    got = kept(scale, jnp.ones(3), 1.5)
    assert _executables.folder() is None
    np.testing.assert_array_equal(got["sum"], plain(scale, jnp.ones(3), 1.5)["sum"])


def test_a_stored_program_runs_again_without_tracing_and_gives_the_same_bits(
    tmp_path, monkeypatch, rng
):
    scale = Scale(jnp.asarray(rng.normal(size=5)), 3)
    x = jnp.asarray(rng.normal(size=5))
    want = plain(scale, x, 0.25)
    _fresh(monkeypatch)
    with _executables.enabled(tmp_path):
        first = kept(scale, x, 0.25)
        assert TRACES == [(5,)]
        assert len(list(tmp_path.glob("*.bin"))) == 1
        _fresh(monkeypatch)
        # Other values of the arrays: the same program, loaded from disk, not traced.
        again = kept(scale, 2.0 * x, 0.25)
        assert TRACES == []
        np.testing.assert_array_equal(again["sum"], plain(scale, 2.0 * x, 0.25)["sum"])
    for name in ("sum", "x"):
        np.testing.assert_array_equal(first[name], want[name])
    assert _executables.folder() is None


def test_what_decides_the_program_is_in_the_key(tmp_path, monkeypatch):
    x = jnp.arange(4.0)
    cases = [
        (Scale(jnp.ones(4), 2), x, 0.5),
        (Scale(jnp.ones(4), 3), x, 0.5),  # a static field
        (Scale(jnp.ones(4), 2), x, 1.5),  # a static (Python float) argument
        (Scale(jnp.ones(5), 2), jnp.arange(5.0), 0.5),  # shapes
        (Scale(jnp.ones(4, jnp.float32), 2), x.astype(jnp.float32), 0.5),  # dtypes
    ]
    _fresh(monkeypatch)
    with _executables.enabled(tmp_path):
        for case in cases:
            kept(*case)
        assert len(list(tmp_path.glob("*.bin"))) == len(cases)
        _fresh(monkeypatch)
        got = [kept(*case)["sum"] for case in cases]
        assert TRACES == []
    for case, value in zip(cases, got, strict=True):
        np.testing.assert_array_equal(value, plain(*case)["sum"])


def test_a_damaged_file_is_compiled_again_and_replaced(tmp_path, monkeypatch):
    scale, x = Scale(jnp.ones(3), 1), jnp.arange(3.0)
    _fresh(monkeypatch)
    with _executables.enabled(tmp_path):
        kept(scale, x, 0.0)
        (path,) = tmp_path.glob("*.bin")
        path.write_bytes(b"not an executable")
        _fresh(monkeypatch)
        np.testing.assert_array_equal(kept(scale, x, 0.0)["sum"], 3.0)
        assert TRACES == [(3,)]
        assert path.stat().st_size > 100
    assert not list(tmp_path.glob("*.tmp"))


def test_traced_calls_and_host_callbacks_are_never_stored(tmp_path, monkeypatch):
    scale = Scale(jnp.ones(3), 2)
    _fresh(monkeypatch)
    with _executables.enabled(tmp_path):
        gradient = jax.grad(lambda x: kept(scale, x, 0.0)["sum"])(jnp.arange(3.0))
        np.testing.assert_allclose(gradient, 2.0 * np.arange(3.0))
        np.testing.assert_array_equal(kept_with_callback(jnp.ones(2)), 2.0)
        assert not list(tmp_path.glob("*.bin"))


def test_a_file_that_fails_when_it_runs_is_compiled_again(tmp_path, monkeypatch):
    # XLA reports an incomplete executable only when it runs (`_without_jax_cache`).
    class Broken:
        def __call__(self, dynamic):
            raise jax.errors.JaxRuntimeError("Function select_rsqrt_fusion.1 not found")

    scale, x = Scale(jnp.ones(3), 1), jnp.arange(3.0)
    _fresh(monkeypatch)
    with _executables.enabled(tmp_path):
        kept(scale, x, 0.0)
        (path,) = tmp_path.glob("*.bin")
        _fresh(monkeypatch)
        monkeypatch.setattr(_executables, "_load", lambda path, dynamic: Broken())
        np.testing.assert_array_equal(kept(scale, x, 0.0)["sum"], 3.0)
        assert TRACES == [(3,)] and path.exists()


def test_closures_are_never_stored(tmp_path):
    def make(c):
        return _executables.filter_jit(lambda x: x * c)

    double, triple = make(2.0), make(3.0)
    with _executables.enabled(tmp_path):
        np.testing.assert_array_equal(double(jnp.ones(2)), 2.0)
        np.testing.assert_array_equal(triple(jnp.ones(2)), 3.0)
    assert not list(tmp_path.glob("*.bin"))


def test_the_fingerprint_follows_the_configuration(monkeypatch):
    before = _executables._fingerprint(None)
    _executables._fingerprint.cache_clear()
    monkeypatch.setenv("EQX_ON_ERROR", "nan")
    try:
        assert _executables._fingerprint(None) != before
    finally:
        _executables._fingerprint.cache_clear()


def test_a_folder_that_cannot_be_made_turns_the_store_off(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with _executables.enabled(blocker / "store") as store:
        assert store is None and _executables.folder() is None
    assert "executable store off" in capsys.readouterr().err
