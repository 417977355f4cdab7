import os
import subprocess
import sys

from jmandril import io

# A program JAX compiles, whose result the second run must repeat from the cache.
PROGRAM = """
from jmandril.io import enable_compile_cache
print(enable_compile_cache())
import jax, jax.numpy as jnp
print(float(jax.jit(lambda x: jnp.sum(jnp.sin(x) * jnp.arange(7.0)))(jnp.ones(7))))
"""


def _run(env):
    out = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True,
                         text=True, check=True, timeout=120)
    return out.stdout.split()


def test_the_compile_cache_is_kept_where_asked_and_a_later_run_loads_it(tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", io.COMPILE_CACHE_ENV)}
    env.update(XDG_CACHE_HOME=str(tmp_path / "home"),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    folder = tmp_path / "home" / "jmandril" / "xla"
    first = _run(env)
    assert first[0] == str(folder)
    entries = sorted(p.name for p in folder.iterdir())
    assert entries  # the jitted program was written
    second = _run(env)
    assert second == first  # the same folder and, loaded from it, the same value
    assert sorted(p.name for p in folder.iterdir()) == entries  # nothing compiled anew
    # JMANDRIL_COMPILE_CACHE names another folder, or turns the cache off.
    other = tmp_path / "other"
    assert _run({**env, io.COMPILE_CACHE_ENV: str(other)})[0] == str(other)
    assert any(other.iterdir())
    assert _run({**env, io.COMPILE_CACHE_ENV: "0"})[0] == "None"


def test_the_compile_cache_defers_to_jax_and_skips_an_unwritable_folder(tmp_path,
                                                                       monkeypatch):
    monkeypatch.delenv(io.COMPILE_CACHE_ENV, raising=False)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert io.enable_compile_cache() == str(tmp_path / "jax")  # JAX's own, left to JAX
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(io.COMPILE_CACHE_ENV, str(blocker / "xla"))
    assert io.enable_compile_cache() is None  # no folder there: it compiles as without
    monkeypatch.setenv(io.COMPILE_CACHE_ENV, "off")
    assert io.enable_compile_cache() is None
