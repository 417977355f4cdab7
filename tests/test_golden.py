"""Golden files: numbers a change must not move unless it means to.

Each case trains or adapts a tiny run of one family and compares what it computes with
`tests/golden/NAME.json`. The cases run in a fresh process with the library's own
settings: float32 (the suite enables float64) and XLA's default code generation (the
suite turns LLVM's optimisation off, which also turns off the fusion of a multiply and an
add into one rounding, so that a change can be bitwise neutral there and not in the runs
the results pages report). On the CPU model and core count the file was written on, the
comparison is exact; elsewhere to a relative 1e-2: XLA:CPU splits its work by the cores
it has, which moves float rounding (one core against two: up to 7.7e-4 relative, in
democond's gradient norm after two steps). A
change that moves a number on purpose regenerates the files,
`JMANDRIL_UPDATE_GOLDEN=1 pytest tests/test_golden.py`, and says so in its commit.

    python tests/test_golden.py NAME DIR   # one case's values as JSON (DIR: scratch space)
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

GOLDEN = Path(__file__).with_name("golden")
UPDATE = os.environ.get("JMANDRIL_UPDATE_GOLDEN") == "1"
CASES = ("spriteworld", "houses", "minigrid_prior")
TINY = dict(batch_size=4, meta_steps=2, eval_every=2, checkpoint_every=2, val_tasks=4,
            inner_lr=0.05, outer_lr=0.01)


def _spriteworld(tmp: Path) -> dict:
    import jax

    from jmandril import config, train
    from jmandril.envs import spriteworld
    from jmandril.envs.spriteworld import methods as sw

    data = tmp / "data"
    sizes = {"meta_train": 12, "meta_val": 4, "test_new_positions": 4, "test_new_sprites": 4}
    spriteworld.generate(data, seed=11, sizes=sizes, num_demos=4, progress=False)
    values = {}
    for method, section in (("mandril", {"d_tr": "expert"}), ("mandril", {"d_tr": "demos"}),
                            ("pretrain", {}), ("democond", {}), ("lstm_paper", {})):
        name = f"{method}_{section.get('d_tr', '')}".rstrip("_")
        cfg = config.from_dict({**TINY, "spriteworld": {"widths": [4, 4, 4, 4], **section}})
        train.train(method, cfg, data_dir=str(data), out=str(tmp / name), progress=False)
        rows = [json.loads(r) for r in (tmp / name / "metrics.jsonl").read_text().splitlines()]
        values.update({f"{name}/loss": [r["loss"] for r in rows],
                       f"{name}/grad_norm": [r["grad_norm"] for r in rows],
                       f"{name}/val": [r[sw.VAL_KEY] for r in rows if sw.VAL_KEY in r]})
    _, cfg, params = train.load_params(str(tmp / "mandril_expert"), "latest")
    val = sw.load_val(str(data), cfg)
    sgd = sw.adapt_and_score("mandril", cfg, params, val, num_demos=2, steps=2, lr=0.05)
    adam = sw.adapt_and_score("mandril", cfg, None, val, num_demos=1, steps=2, lr=0.01,
                              optimizer="adam", key=jax.random.key(3))
    values.update({f"adapt_sgd/{k}": v for k, v in sgd.items() if k.startswith("evd")})
    values.update({f"adapt_adam/{k}": v for k, v in adam.items() if k.startswith("evd")})
    return values


def _houses(tmp: Path) -> dict:
    import jax

    from jmandril import config
    from jmandril.envs.houses import dataset as houses_dataset
    from jmandril.envs.houses import methods as houses

    houses_dataset.generate(tmp / "tiny", seed=1, preset="tiny", progress=False)
    base = config.load("houses_cpu").to_json()
    base.update(adapt_steps=2, scratch_steps=2, val_tasks=2)
    base["houses"].update(bc_steps=2, dagger_steps=1)
    cfg = config.from_dict(base)
    data = houses.load_eval(str(tmp / "tiny"), "test", cfg, 2)
    values = {}
    for method, lr in (("scratch", 1e-3), ("bc", 3e-3), ("dagger", 3e-3)):
        out = houses.adapt(method, cfg, None, data, num_demos=2, lr=lr, seed=0)
        values[f"{method}/success"] = out["success"]
    params = houses.init_params("mandril", cfg, jax.random.key(0))
    values["mandril/success"] = houses.adapt("mandril", cfg, params, data, num_demos=2,
                                             lr=1e-3, seed=0)["success"]
    return values


def _minigrid_prior(tmp: Path) -> dict:
    import jax

    from jmandril import prior
    from jmandril.examples import minigrid as ex

    tasks = ex.make_tasks(0, 4, 5)
    net = ex.RewardNet()
    cfg = prior.PriorConfig(meta_steps=2, batch_size=2, inner_steps=1, inner_lr=0.1,
                            outer_lr=3e-3, train_demos=1, clip_norm=10.0)
    p = prior.fit_prior([t["demo"] for t in tasks], net, cfg, jax.random.key(0),
                        progress=False)
    task = tasks[0]["demo"]
    phi, sgd = prior.adapt(p, task, task.demos, steps=5, lr=0.03, trace=True,
                           on=tasks[0]["scored"][1])
    theta, adam = prior.maxent_irl(net, task, task.demos[:1], key=jax.random.key(1), steps=5,
                                   lr=1e-2, trace=True)
    leaves = {f"{name}/{jax.tree_util.keystr(path)}": leaf for name, tree in
              (("phi", phi), ("theta", theta))
              for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}
    return {"losses": p.losses, "adapt_sgd": sgd, "scratch_adam": adam, **leaves}


def _values(name: str, tmp: Path) -> dict:
    """Runs one case in a fresh process with the library's settings (see above)."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_backend_optimization_level")]
    env["XLA_FLAGS"] = " ".join(flags)
    env.pop("JAX_ENABLE_X64", None)
    out = subprocess.run([sys.executable, __file__, name, str(tmp)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.splitlines()[-1])


@pytest.mark.parametrize("name", CASES)
def test_the_numbers_match_the_golden_file(name, tmp_path):
    values = _values(name, tmp_path)
    path = GOLDEN / f"{name}.json"
    if UPDATE:
        path.write_text(json.dumps(values, indent=1) + "\n")
        return
    kept = json.loads(path.read_text())
    assert sorted(kept["values"]) == sorted(values["values"])
    exact = kept["cpu"] == values["cpu"]
    for k, want in kept["values"].items():
        np.testing.assert_allclose(values["values"][k], want, rtol=0 if exact else 1e-2,
                                   atol=0, err_msg=f"{name}: {k} moved (written on "
                                   f"{kept['cpu']}, checked on {values['cpu']})")


if __name__ == "__main__":
    import jax

    from jmandril import evaluate

    case, scratch = sys.argv[1], Path(sys.argv[2])
    assert not jax.config.jax_enable_x64
    values = {"spriteworld": _spriteworld, "houses": _houses,
              "minigrid_prior": _minigrid_prior}[case](scratch)
    values = {k: np.asarray(v, np.float64).ravel().tolist() for k, v in values.items()}
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(json.dumps({"cpu": f"{evaluate.cpu_model()}, {cores} cores", "values": values}))
