"""Golden files: numbers a change must not move unless it means to.

Each case trains or adapts a tiny run of one family and compares what it computes with
`tests/golden/NAME.json`. On the CPU model the file was written on, the comparison is
exact (a speed-up that claims to be bitwise neutral is held to that); on another CPU,
where XLA's float rounding may differ, to a relative 1e-4. A change that moves a number
on purpose regenerates the files, `JMANDRIL_UPDATE_GOLDEN=1 pytest tests/test_golden.py`,
and says so in its commit.
"""

import json
import os
from pathlib import Path

import jax
import numpy as np
import pytest

from jmandril import config, evaluate, train
from jmandril.envs.houses import dataset as houses_dataset
from jmandril.envs.houses import methods as houses
from jmandril.envs.spriteworld import methods as sw

GOLDEN = Path(__file__).with_name("golden")
UPDATE = os.environ.get("JMANDRIL_UPDATE_GOLDEN") == "1"


def _check(name: str, values: dict[str, np.ndarray]) -> None:
    values = {k: np.asarray(v, np.float64).ravel().tolist() for k, v in values.items()}
    path = GOLDEN / f"{name}.json"
    cpu = evaluate._cpu_model()
    if UPDATE:
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps({"cpu": cpu, "values": values}, indent=1) + "\n")
        return
    kept = json.loads(path.read_text())
    assert sorted(kept["values"]) == sorted(values)
    exact = kept["cpu"] == cpu
    for k, want in kept["values"].items():
        np.testing.assert_allclose(values[k], want, rtol=0 if exact else 1e-4, atol=0,
                                   err_msg=f"{name}: {k} moved (written on {kept['cpu']})")


TINY = dict(batch_size=4, meta_steps=2, eval_every=2, checkpoint_every=2, val_tasks=4,
            inner_lr=0.05, outer_lr=0.01)


def _sw_cfg(**section):
    return config.from_dict({**TINY, "spriteworld": {"widths": [4, 4, 4, 4], **section}})


def _metrics(run: Path) -> dict[str, list[float]]:
    rows = [json.loads(r) for r in (run / "metrics.jsonl").read_text().splitlines()]
    return {"loss": [r["loss"] for r in rows], "grad_norm": [r["grad_norm"] for r in rows],
            "val": [r[sw.VAL_KEY] for r in rows if sw.VAL_KEY in r]}


def test_spriteworld_training_and_adaptation_match_the_golden_file(data_dir, tmp_path):
    values = {}
    for method, section in (("mandril", {"d_tr": "expert"}), ("mandril", {"d_tr": "demos"}),
                            ("pretrain", {}), ("democond", {}), ("lstm_paper", {})):
        name = f"{method}_{section.get('d_tr', '')}".rstrip("_")
        run = tmp_path / name
        train.train(method, _sw_cfg(**section), data_dir=str(data_dir), out=str(run),
                    progress=False)
        values.update({f"{name}/{k}": v for k, v in _metrics(run).items()})
    _, cfg, params = train.load_params(str(tmp_path / "mandril_expert"), "latest")
    val = sw.load_val(str(data_dir), cfg)
    sgd = sw.adapt_and_score("mandril", cfg, params, val, num_demos=2, steps=2, lr=0.05)
    adam = sw.adapt_and_score("mandril", cfg, None, val, num_demos=1, steps=2, lr=0.01,
                              optimizer="adam", key=jax.random.key(3))
    values.update({f"adapt_sgd/{k}": v for k, v in sgd.items() if k.startswith("evd")})
    values.update({f"adapt_adam/{k}": v for k, v in adam.items() if k.startswith("evd")})
    _check("spriteworld", values)


@pytest.fixture(scope="module")
def houses_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("houses") / "tiny"
    houses_dataset.generate(root, seed=1, preset="tiny", progress=False)
    return str(root)


def test_houses_adaptation_matches_the_golden_file(houses_data):
    base = config.load("houses_cpu").to_json()
    base.update(adapt_steps=2, scratch_steps=2, val_tasks=2)
    base["houses"].update(bc_steps=2, dagger_steps=1)
    cfg = config.from_dict(base)
    data = houses.load_eval(houses_data, "test", cfg, 2)
    values = {}
    for method, lr in (("scratch", 1e-3), ("bc", 3e-3), ("dagger", 3e-3)):
        out = houses.adapt(method, cfg, None, data, num_demos=2, lr=lr, seed=0)
        values[f"{method}/success"] = out["success"]
    params = houses.init_params("mandril", cfg, jax.random.key(0))
    values["mandril/success"] = houses.adapt("mandril", cfg, params, data, num_demos=2,
                                             lr=1e-3, seed=0)["success"]
    _check("houses", values)


def test_the_minigrid_prior_matches_the_golden_file():
    from jmandril import prior
    from jmandril.examples import minigrid as ex

    tasks = ex.make_tasks(0, 4, 3)
    net = ex.RewardNet(features=4)
    cfg = prior.PriorConfig(meta_steps=2, batch_size=2, inner_steps=1, inner_lr=0.1,
                            outer_lr=3e-3, train_demos=1, clip_norm=10.0)
    p = prior.fit_prior([t["demo"] for t in tasks], net, cfg, jax.random.key(0),
                        progress=False)
    task = tasks[0]["demo"]
    _, sgd = prior.adapt(p, task, task.demos[:2], steps=3, lr=0.1, trace=True,
                         on=tasks[0]["scored"][1])
    _, adam = prior.maxent_irl(net, task, task.demos[:1], key=jax.random.key(1), steps=3,
                               lr=1e-2, trace=True)
    _check("minigrid_prior", {"losses": p.losses, "adapt_sgd": sgd, "scratch_adam": adam})
