"""Shared helpers of the training, evaluation and report tests: the tiny SpriteWorld
config, fake results and a toy family."""

import dataclasses

import jax
import numpy as np

from jmandril import config, evaluate, report
from jmandril.envs.spriteworld import methods

TINY = dict(batch_size=4, meta_steps=6, eval_every=3, checkpoint_every=2, val_tasks=4,
            inner_lr=0.05, outer_lr=0.01, spriteworld={"widths": [4, 4, 4, 4]})
SECTION = tuple(f.name for f in dataclasses.fields(config.SpriteWorldConfig))


def tiny_cfg(**kw):
    """The tiny config; SpriteWorld's own keys go to its section."""
    sw = {**TINY["spriteworld"], **{k: kw.pop(k) for k in list(kw) if k in SECTION}}
    return config.from_dict({**TINY, **kw, "spriteworld": sw})


def leaves(params):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]


def fake_results(seed: int, shift: float, n: int = 6) -> dict:
    """A SpriteWorld results dict of evaluate_runs's layout, with made-up task scores."""
    rng = np.random.default_rng(seed)
    splits = report.TEST_SPLITS
    refs = {s: {f"{r}_{e}{k}": rng.uniform(5, 20, n).tolist() for r in report.REFERENCES
                for e in ("train", "test") for k in ("", "_soft")} for s in splits}
    res = {"env": "spriteworld", "demos": [1, 2], "data": "d", "data_seed": 0, "seed": seed,
           "code_version": "x", "measured": {"date": "2026-01-01", "machine": "2-core test"},
           "reference_tasks": refs, "groups": {s: {} for s in splits},
           "references": {s: {k: list(evaluate.mean_ci(v)) for k, v in refs[s].items()}
                          for s in splits}, "methods": {}}
    for j, name in enumerate(("mandril_expert", "scratch", "democond")):
        cells = {}
        for s in splits:
            cells[s] = {}
            for d in ("1", "2"):
                cell = {}
                for m in methods.METRICS:
                    tasks = (rng.uniform(0, 20, n) + shift * j).tolist()
                    cell[m], cell[f"tasks_{m}"] = list(evaluate.mean_ci(tasks)), tasks
                    cell[f"prior_{m}"] = [10.0, 1.0]
                cells[s][d] = cell
        lr = None if name == "democond" else 0.01
        res["methods"][name] = {
            "run": f"r{seed}/{name}", "method": name.split("_")[0], "config": {},
            "rates_tried": [] if lr is None else [lr], "splits": cells, "meta_val": {},
            "chosen_lr": {"1": lr, "2": lr}, "chosen_steps": {"1": seed, "2": 3},
            "chosen_lr_soft": {"1": lr, "2": lr}, "chosen_steps_soft": {"1": 1, "2": 2}}
    return res


def toy_family(curves: dict, grid):
    """A Family whose adaptation returns fixed curves: {lr: (val [N, K], test [N, K],
    diverged [N, K])}; val and test splits are just task counts."""
    from jmandril import family

    def adapt(method, cfg, params, data, *, num_demos, lr, score_steps=None, seed=0,
              split_index=0, test_only=False, resume=None):
        val, test, diverged = (np.asarray(c, np.float64) for c in curves[lr])
        full = val if split_index < 0 else test
        at = list(range(full.shape[1])) if score_steps is None else list(score_steps)
        cols = [grid.index(t) for t in at] if split_index < 0 and score_steps is not None \
            else at
        return {"evd_test_hard": full[:, cols], "diverged": diverged[:, cols].astype(bool)}

    scoring = family.Scoring(
        val_split="val", test_splits=("test",), metrics=("evd_test_hard",),
        picks={"hard": "evd_test_hard"}, metric_kind={"evd_test_hard": "hard"},
        higher_is_better=False, baselines=("toy",), load=lambda *a: 2,
        max_demos=lambda d: 5, rates=lambda m, c: list(curves),
        adapt=adapt, references=lambda *a: {}, groups=lambda d: {},
        score_grid=lambda m, c: grid)
    return family.Family(name="toy", methods=(), val_key="v", default_data="",
                         read_manifest=lambda d: {"seed": 0}, load_train_strata=None,
                         load_val=None, init_params=None, slot_loss=None, validate=None,
                         scoring=scoring)

