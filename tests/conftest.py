"""Shared fixtures: float64 is enabled so brute-force checks are exact to ~1e-12;
float32 behaviour is tested by building MDPs and rewards with dtype=float32."""

import itertools
import os
from pathlib import Path

# XLA compiles dominate the suite's time, and many tests compile the same programs (the
# tiny training config, the planners). JAX's persistent compilation cache lets later
# tests, the other xdist worker and the subprocess checks reuse them; set before jax is
# imported so that subprocesses inherit it. An entry's key holds the program, the
# compile options and the jax version, so a stale one is never used.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(__file__).resolve().parents[1] / ".cache" / "jax-tests"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The tests' programs are tiny, so LLVM's optimisation passes cost more than they save.
# JAX_TEST_XLA_OPT=1 keeps the default code generation.
if os.environ.get("JAX_TEST_XLA_OPT") != "1":
    os.environ["XLA_FLAGS"] = " ".join(
        filter(None, [os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0"]))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


def reference_soft_vi(P, r, horizon, discount, mask=None):
    """Independent float64 loop implementation: returns V [T+1, S], logpi [T, S, A]."""
    S, A, _ = P.shape
    r = np.broadcast_to(r[:, None], (S, A)) if r.ndim == 1 else r
    V = np.zeros((horizon + 1, S))
    logpi = np.zeros((horizon, S, A))
    for t in reversed(range(horizon)):
        for s in range(S):
            q = np.array([r[s, a] + discount * P[s, a] @ V[t + 1] for a in range(A)])
            if mask is not None:
                q = np.where(mask[s], q, -np.inf)
            m = q.max()
            V[t, s] = m + np.log(np.exp(q - m).sum())
            logpi[t, s] = q - V[t, s]
    return V, logpi


def enumerate_trajectories(P, init, logpi, mask=None):
    """Yields (prob, states, actions) for every trajectory with non-zero probability."""
    T, S, A = logpi.shape
    for s0 in range(S):
        if init[s0] == 0:
            continue
        for acts in itertools.product(range(A), repeat=T):
            for nexts in itertools.product(range(S), repeat=T):
                states = (s0,) + nexts
                p = init[s0]
                for t in range(T):
                    s, a, s2 = states[t], acts[t], states[t + 1]
                    if mask is not None and not mask[s, a]:
                        p = 0.0
                        break
                    p *= np.exp(logpi[t, s, a]) * P[s, a, s2]
                    if p == 0.0:
                        break
                if p > 0:
                    yield p, np.array(states), np.array(acts)


def counts(states, S, discount):
    """Discounted visitation counts mu_tau over t = 0..T-1, [S]."""
    mu = np.zeros(S)
    for t, s in enumerate(states[:-1]):
        mu[s] += discount**t
    return mu


@pytest.fixture
def tiny_stochastic():
    rng = np.random.default_rng(3)
    S, A = 3, 2
    P = rng.dirichlet(np.ones(S) * 0.7, size=(S, A))
    init = rng.dirichlet(np.ones(S))
    r = rng.normal(size=S)
    return P, init, r


@pytest.fixture
def tiny_deterministic():
    rng = np.random.default_rng(4)
    S, A = 4, 3
    nxt = rng.integers(0, S, size=(S, A))
    init = np.zeros(S)
    init[1] = 1.0
    r = rng.normal(size=S)
    return nxt, init, r


@pytest.fixture(scope="package")
def data_dir(tmp_path_factory):
    """A tiny SpriteWorld data set shared by the training tests."""
    from jmandril.envs import spriteworld as sw

    root = tmp_path_factory.mktemp("tiny") / "data"
    sizes = {"meta_train": 12, "meta_val": 4, "test_new_positions": 4, "test_new_sprites": 4}
    sw.generate(root, seed=11, sizes=sizes, num_demos=4, progress=False)
    return root


@pytest.fixture
def rejects_mutated_manifests():
    """check(root, manifest, cases, load): for each {message: mutate} case, writes a
    mutated copy of `manifest` to root/manifest.json and asserts that load(root) raises
    a DataError matching the message."""
    import json

    from jmandril.io import DataError

    def check(root, manifest, cases, load):
        for message, mutate in cases.items():
            broken = json.loads(json.dumps(manifest))
            mutate(broken)
            (root / "manifest.json").write_text(json.dumps(broken))
            with pytest.raises(DataError, match=message):
                load(root)

    return check


# Types a JSON value is swapped to; a float field takes ints, so ints never replace floats.
_SWAPS = {"str": [3, None, ["x"], {"a": 1}, True], "int": ["3", 1.5, None, [1], True],
          "float": ["0.5", None, [0.5], True], "bool": ["yes", None, 1.5],
          "dict": [[], "x", 3, None], "list": [{}, "x", 3], "null": [3, "x", [1]]}


def _kind(value) -> str:
    return {bool: "bool", int: "int", float: "float", str: "str", dict: "dict",
            list: "list", type(None): "null"}[type(value)]


def _leaves(obj, prefix=()):
    """Every (path, value) of a JSON object, containers included."""
    for key, value in obj.items():
        yield (*prefix, key), value
        if isinstance(value, dict):
            yield from _leaves(value, (*prefix, key))


def _at(obj, path):
    for key in path[:-1]:
        obj = obj[key]
    return obj


def json_mutations(manifest: dict, shape_fields: set[str] = frozenset(),
                   read: tuple[str, ...] = ()) -> list[tuple[str, callable]]:
    """Every mutation of a manifest that must be refused: each key dropped, each value
    swapped to every other type, each number out of range (-1, or NaN for a float), and
    each count that fixes the shape of an array the entry point reads (files `read`)
    moved by one."""
    out = []
    splits = {f.removesuffix(".npz") for f in read}
    for path, value in _leaves(manifest):
        name = ".".join(path)
        out.append((f"drop {name}", lambda m, p=path: _at(m, p).pop(p[-1])))
        for bad in _SWAPS[_kind(value)]:
            out.append((f"{name} = {bad!r}", lambda m, p=path, b=bad: _at(m, p).update(
                {p[-1]: b})))
        if _kind(value) == "int":
            out.append((f"{name} = -1", lambda m, p=path: _at(m, p).update({p[-1]: -1})))
        if _kind(value) == "float":
            out.append((f"{name} = nan", lambda m, p=path: _at(m, p).update(
                {p[-1]: float("nan")})))
            out.append((f"{name} = -0.5", lambda m, p=path: _at(m, p).update({p[-1]: -0.5})))
        if path[-1] in shape_fields and (path[0] != "splits" or path[1] in splits):
            out.append((f"{name} + 1", lambda m, p=path: _at(m, p).update(
                {p[-1]: _at(m, p)[p[-1]] + 1})))
        if path[-1] == "format":
            out.append(("foreign format", lambda m: m.update(format="something-else")))
    return out


@pytest.fixture
def footers(monkeypatch):
    """The footers `plotting.save_png` is given, in order; it still writes the file."""
    from jmandril import plotting

    seen = []
    real = plotting.save_png
    monkeypatch.setattr(plotting, "save_png", lambda fig, out, dpi=110, footer=None: (
        seen.append(footer), real(fig, out, dpi, footer)))
    return seen
