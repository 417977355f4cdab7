"""The training driver: one jitted step function, a loop that logs, validates,
checkpoints (orbax: latest and best) and resumes.

A run directory holds:
  run.json         method, config and data set it was started with
  metrics.jsonl    one JSON object per logged step (train loss, validation EVD)
  tb/              TensorBoard event files
  checkpoints/latest, checkpoints/best   orbax checkpoints
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import struct
from tqdm.auto import tqdm

from jmandril import config as config_lib
from jmandril import family as family_lib
from jmandril import parallel
from jmandril.config import Config
from jmandril.io import DataError, write_json


class TrainingError(RuntimeError):
    """A run stopped: NaN loss or gradients, or an inconsistent run directory."""


@struct.dataclass
class TrainState:
    """What a training step carries from one step to the next.

    Attributes:
      step: [] int32, the updates applied so far.
      params: the net's parameters (replicated over the mesh).
      opt_state: the outer optimiser's state.
    """

    step: jax.Array
    params: chex.ArrayTree
    opt_state: optax.OptState


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """The outer optimiser: Adam at alpha, after optional global-norm clipping and l2
    weight decay."""
    parts = [optax.clip_by_global_norm(cfg.clip_norm)] if cfg.clip_norm else []
    parts += [optax.add_decayed_weights(cfg.l2)] if cfg.l2 else []
    parts.append(optax.adam(cfg.outer_lr))
    return optax.chain(*parts)


def init_state(fam: family_lib.Family, method: str, cfg: Config, key: jax.Array,
               mesh) -> TrainState:
    """The Glorot-initialised state, replicated over the mesh."""
    params = parallel.replicate(fam.init_params(method, cfg, key), mesh)
    opt_state = jax.jit(make_optimizer(cfg).init,
                        out_shardings=parallel.replicated(mesh))(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state)


def make_train_step(fam: family_lib.Family, method: str, cfg: Config, data, mesh):
    """Returns step(state, key) -> (state, metrics): one outer update of `method`.

    The meta-batch's B slots draw their tasks from `data` (the family's training
    strata) inside `jit`, split over the mesh's devices (`parallel.make_value_and_grad`).
    metrics holds the scalars "loss" and "grad_norm" (on the device).
    """
    # Every leaf of the strata leads with the batch's B slots.
    chex.assert_tree_shape_prefix(data, (cfg.batch_size,))
    tx = make_optimizer(cfg)
    value_and_grad = parallel.make_value_and_grad(
        fam.slot_loss(method, cfg), mesh, batch_size=cfg.batch_size, chunk=cfg.task_chunk,
        task_map=cfg.task_map)

    @jax.jit
    def apply_update(state: TrainState, grads):
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        new = TrainState(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                         opt_state=opt_state)
        return new, optax.tree.norm(grads)

    def step(state: TrainState, key: jax.Array):
        chex.assert_shape(state.step, ())
        if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
            raise TypeError(f"train_step takes a typed PRNG key (jax.random.key), got "
                            f"{key.dtype}.")
        loss, grads = value_and_grad(state.params, key, data)
        state, grad_norm = apply_update(state, grads)
        return state, {"loss": loss, "grad_norm": grad_norm}

    return step


def _run_differences(stored: dict, meta: dict) -> list[str]:
    """What differs between a stored run.json and this run, as "key: stored vs now".

    Config keys added to jmandril after the run was started count as their defaults,
    so an older run directory still resumes when nothing it used has changed; the
    free-text `description` and the evaluation-only keys (config.EVAL_ONLY,
    SECTION_EVAL_ONLY) do not count (they change no training).
    """
    out = []
    for key in sorted(set(stored) | set(meta)):
        if key == "config":
            continue
        if stored.get(key) != meta.get(key):
            out.append(f"{key}: {stored.get(key)!r} vs {meta.get(key)!r}")
    return out + training_differences(stored.get("config"), meta["config"])


def training_differences(raw, now: dict) -> list[str]:
    """The training keys, "key: stored vs now", in which a stored config (JSON) differs
    from `now` (a config's JSON form): keys added since count as their defaults, and the
    description and the evaluation- and reproduce-only keys, which change no training,
    do not count."""
    try:
        old = json.loads(json.dumps(config_lib.from_dict(raw).to_json()))
    except (TypeError, ValueError):
        return [f"config: {raw!r} is not a valid config"]
    now = json.loads(json.dumps(now))
    out = []
    free = ("description",) + config_lib.EVAL_ONLY + config_lib.REPRODUCE_ONLY
    for section, keys in (*config_lib.SECTION_REPRODUCE_ONLY.items(),
                          *config_lib.SECTION_EVAL_ONLY.items()):
        for cfg in (old, now):
            if isinstance(cfg.get(section), dict):
                cfg[section] = {k: v for k, v in cfg[section].items() if k not in keys}
    out += [f"{k}: {old.get(k)!r} vs {now.get(k)!r}" for k in sorted(set(old) | set(now))
            if k not in free and old.get(k) != now.get(k)]
    return out


def _check_run_dir(out: Path, meta: dict, resume: bool) -> None:
    run_file = out / "run.json"
    if run_file.exists():
        try:
            existing = json.loads(run_file.read_text())
        except json.JSONDecodeError as err:
            raise TrainingError(f"{run_file} is corrupt ({err}); use another --out.") from err
        diffs = _run_differences(existing, json.loads(json.dumps(meta)))
        if diffs:
            raise TrainingError(
                f"{out} already holds another run ({'; '.join(diffs)}); choose another "
                "--out or remove it."
            )
        if not resume:
            raise TrainingError(f"{out} already holds this run; pass --resume to continue it.")
    elif out.exists() and any(out.iterdir()):
        raise TrainingError(f"{out} exists and is not a jmandril run directory.")


def train(
    method: str,
    cfg: Config,
    *,
    data_dir: str,
    out: str,
    resume: bool = False,
    progress: bool = True,
    config_name: str = "",
    stop_after: int | None = None,
    devices: int | str = 1,
    divergence: str = "raise",
) -> dict:
    """Trains `method` on the training split of cfg.env's data; returns the summary.

    The loop around `make_train_step` logs (metrics.jsonl, TensorBoard), validates
    every cfg.eval_every steps (the family's score, lower is better; the best is
    checkpointed as "best"), checkpoints "latest" every cfg.checkpoint_every steps,
    resumes from it, and stops on a non-finite loss or gradient, or (cfg.patience) once
    the best validation score is cfg.patience steps old.

    Args:
      stop_after: stop (as if killed) after this many steps; for tests of resume.
      devices: how many devices share each meta-batch, or "auto" for all of them
        (every process's, after `parallel.initialize`). Not part of the run: a run
        may be resumed on another device count.
      divergence: at a non-finite loss or gradient, "raise" a TrainingError, or "stop":
        the run ends there as finished (protocol v2's rule 4), its best checkpoint
        standing, the summary's `diverged_at` naming the step.
    """
    if divergence not in ("raise", "stop"):
        raise ValueError(f"divergence must be 'raise' or 'stop', got {divergence!r}.")
    fam = family_lib.get(cfg.env)
    if method not in fam.methods:
        raise ValueError(f"unknown method {method!r} for env {cfg.env!r}; choose one of "
                         f"{', '.join(fam.methods)}.")
    try:  # a clear error before anything compiles
        manifest = fam.read_manifest(data_dir)
    except DataError as err:
        raise DataError(f"config env {cfg.env!r} needs a {cfg.env} data set: {err} (or pass "
                        "--data with the right data set).") from err
    mesh = parallel.make_mesh(devices, cfg.batch_size)
    primary = jax.process_index() == 0  # the one process that writes logs
    out = Path(out)
    meta = {"method": method, "config": cfg.to_json(), "config_name": config_name,
            "data": str(Path(data_dir).resolve()), "data_seed": manifest["seed"]}
    if primary:
        _check_run_dir(out, meta, resume)
    if resume and (out / "summary.json").is_file():
        # Finished, and run.json matched this run: nothing to train.
        return json.loads((out / "summary.json").read_text())
    train_data = fam.load_train_strata(data_dir, cfg, mesh)
    val_data = fam.load_val(data_dir, cfg)
    if primary:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "run.json", meta)

    key = jax.random.key(cfg.seed)
    state = init_state(fam, method, cfg, jax.random.fold_in(key, 0), mesh)
    train_step = make_train_step(fam, method, cfg, train_data, mesh)
    step_keys = jax.random.fold_in(key, 1)

    def manager(which):
        # Each manager's own barrier names: with several processes, two managers
        # saving the same step would otherwise meet at one barrier.
        options = ocp.CheckpointManagerOptions(
            max_to_keep=1, create=True,
            multiprocessing_options=ocp.options.MultiprocessingOptions(
                barrier_sync_key_prefix=which))
        return ocp.CheckpointManager((out / "checkpoints" / which).resolve(), options=options)

    latest, best = manager("latest"), manager("best")
    start, best_val = 0, math.inf
    if resume and latest.latest_step() is not None:
        start = latest.latest_step()
        # The target's shardings (this run's mesh) say where to restore: a run saved
        # on any number of devices resumes on any other.
        try:
            saved = latest.restore(start, args=ocp.args.StandardRestore(
                _saved(state, best_val, mesh)))
        except Exception as err:  # orbax and tensorstore raise many kinds on damaged files
            text = str(err).strip()
            first = text.splitlines()[0][:160] if text else type(err).__name__
            latest.close()
            best.close()  # a failed restore leaves orbax's threads, which print at exit
            raise ValueError(
                f"{out}: the latest checkpoint (step {start}) cannot be resumed ({first}); "
                "it is damaged or of another net. Remove the run to train it again, or "
                "evaluate its best checkpoint if that one is intact.") from None
        state = TrainState(step=jnp.asarray(start, jnp.int32), params=saved["params"],
                           opt_state=saved["opt_state"])
        best_val = float(parallel.to_host(saved["best_evd"]))
    best_step = best.latest_step() or 0  # for cfg.patience: when the best was set
    if primary:
        _truncate_metrics(out / "metrics.jsonl", start)

    writer = _tensorboard(out / "tb", start, progress) if primary else None
    summary = {"method": method, "steps": cfg.meta_steps, "devices": mesh.size,
               "processes": jax.process_count()}
    end = cfg.meta_steps if stop_after is None else min(cfg.meta_steps, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=cfg.meta_steps,
               disable=not (progress and primary), desc=f"training {method}",
               dynamic_ncols=True, mininterval=1.0)
    val = None  # the family's validation score (lower is better), once validated
    stopped = 0  # the step at which cfg.patience stopped the run (0: it did not)
    diverged = 0  # the step whose loss or gradient was non-finite, with divergence="stop"
    t0 = time.perf_counter()
    for step in bar:
        new_state, metrics = train_step(state, jax.random.fold_in(step_keys, step))
        loss, grad_norm = (float(x) for x in parallel.to_host(
            (metrics["loss"], metrics["grad_norm"])))
        if not (math.isfinite(loss) and math.isfinite(grad_norm)):
            what = "loss" if not math.isfinite(loss) else "gradient"
            if divergence == "stop":
                diverged = step + 1
                bar.write(f"step {diverged}: non-finite {what}; the run ends at step {step} "
                          f"(its best {fam.val_key}: {best_val:.3f}, step {best_step}).")
                if latest.latest_step() != step:  # keep the last good state
                    latest.save(step, args=ocp.args.StandardSave(
                        _saved(state, best_val, mesh)), force=True)
                break
            good = latest.latest_step()
            kept = (f"the last good checkpoint (step {good}) is intact" if good is not None
                    else "no checkpoint was saved before it")
            raise TrainingError(f"non-finite {what} at step {step + 1}; {kept}.")
        state = new_state
        done = step + 1
        row = {"step": done, "loss": loss, "grad_norm": grad_norm}
        if done % cfg.eval_every == 0 or done == cfg.meta_steps:
            # Every process validates (on its own first device) and gets the same score,
            # so all of them agree on when to save the best checkpoint.
            val = fam.validate(method, cfg, parallel.to_host(state.params), val_data)
            row[fam.val_key] = val
            if not math.isfinite(val) and primary:
                # NaN never compares below the best, so this step cannot become "best".
                bar.write(f"step {done}: {fam.val_key} is {val} (an adaptation diverged "
                          "on a validation task); not a best-checkpoint candidate.")
            if val < best_val:
                best_val, best_step = val, done
                best.save(done, args=ocp.args.StandardSave(_saved(state, best_val, mesh)),
                          force=True)
            if cfg.patience and done - best_step >= cfg.patience and done < end:
                stopped = done  # the budget rule: the best is `patience` steps old
        if done % cfg.checkpoint_every == 0 or done == end or stopped:
            latest.save(done, args=ocp.args.StandardSave(_saved(state, best_val, mesh)),
                        force=True)
        if primary:
            _append_metrics(out / "metrics.jsonl", row)
            for k, v in row.items():
                if k != "step" and writer is not None:
                    writer.add_scalar(k, v, done)
        post = {"loss": f"{loss:.3f}"}
        if val is not None:  # nothing to show before the first validation
            post[fam.val_key] = f"{val:.3f}"
        bar.set_postfix(post)
        if stopped:
            bar.write(f"step {done}: the best {fam.val_key} ({best_val:.3f}, step "
                      f"{best_step}) is {cfg.patience} steps old; stopping (patience).")
            break
    latest.wait_until_finished()
    best.wait_until_finished()
    summary.update({"finished_step": stopped or (diverged - 1 if diverged else end),
                    f"best_{fam.val_key}": best_val, "best_step": best_step,
                    "seconds": time.perf_counter() - t0})
    if stopped:
        summary["stopped_early"] = stopped
    if diverged:
        summary["diverged_at"] = diverged
    if writer is not None:
        writer.close()
    if primary:
        if end == cfg.meta_steps or stopped or diverged:
            write_json(out / "summary.json", summary)
    return summary


def _tensorboard(path: Path, start: int, progress: bool):
    """A TensorBoard writer at `path` (`tensorboard --logdir RUN/tb`), or None where
    tensorboardX is not installed (`pip install 'jmandril[tb]'`): metrics.jsonl holds the
    same numbers either way."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        if progress:
            print("tensorboardX is not installed: no TensorBoard logs, metrics.jsonl only "
                  "(pip install 'jmandril[tb]' brings it).", flush=True)
        return None
    return SummaryWriter(str(path), purge_step=start if start else None)


def _saved(state: TrainState, best_val: float, mesh) -> dict:
    """The checkpointed tree. Orbax saves from every process (it coordinates them); a
    replicated array's bytes are written once, by the primary process."""
    return {"params": state.params, "opt_state": state.opt_state,
            "best_evd": parallel.replicate(np.float32(best_val), mesh)}


def _append_metrics(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """Drops logged rows after `step` (a killed run may have logged past its checkpoint)."""
    if not path.exists():
        return
    rows = [line for line in path.read_text().splitlines()
            if line.strip() and _row_step(line) is not None and _row_step(line) <= step]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(r + "\n" for r in rows))
    tmp.replace(path)


def _row_step(line: str):
    try:
        return json.loads(line)["step"]
    except (json.JSONDecodeError, KeyError, TypeError):
        return None  # a line cut short by a kill


def _why_no_best(run_dir: Path) -> str:
    """Says why a run has validated but saved no best checkpoint, if it has."""
    path = run_dir / "metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()
            if _row_step(line) is not None] if path.exists() else []
    vals = [v for row in rows for k, v in row.items() if k.startswith("val_")]
    if vals and not any(math.isfinite(v) for v in vals):
        return (f" Every one of its {len(vals)} validations was non-finite (an adaptation "
                "diverged on a validation task): lower inner_lr, or load 'latest'.")
    return ""


def load_state(run_dir: str, which: str = "best") -> tuple[str, Config, dict]:
    """Restores a run's checkpoint ('best' or 'latest') on the default device.

    Returns:
      method, config, and the state dict {"params", "opt_state", "best_evd"}.
    """
    from jmandril import config as config_lib

    run_dir = Path(run_dir)
    run_file = run_dir / "run.json"
    if not run_file.is_file():
        raise ValueError(f"{run_dir} is not a jmandril run directory (no run.json).")
    try:
        meta = json.loads(run_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{run_file} is damaged ({err}); it cannot be evaluated or "
                         "resumed: retrain into a fresh directory.") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict) \
            or not isinstance(meta.get("method"), str):
        raise ValueError(f"{run_file} is not a jmandril run file (it needs a 'method' string "
                         "and a 'config' object).")
    cfg = config_lib.from_dict(meta["config"], source=str(run_file))
    if meta["method"] not in family_lib.get(cfg.env).methods:
        raise ValueError(f"{run_file}: unknown method {meta['method']!r} for env {cfg.env!r}.")
    manager = ocp.CheckpointManager((run_dir / "checkpoints" / which).resolve())
    step = manager.latest_step()
    if step is None:
        why = _why_no_best(run_dir) if which == "best" else ""
        raise ValueError(f"{run_dir} has no {which} checkpoint yet.{why}")
    template = family_lib.get(cfg.env).init_params(meta["method"], cfg, jax.random.key(0))
    tx = make_optimizer(cfg)
    target = {"params": template, "opt_state": tx.init(template),
              "best_evd": jnp.asarray(0.0, jnp.float32)}
    try:
        state = manager.restore(step, args=ocp.args.StandardRestore(target))
    except Exception as err:  # orbax and tensorstore raise many kinds on damaged files
        first = str(err).strip().splitlines()[0][:160] if str(err).strip() else type(err).__name__
        other = "latest" if which == "best" else "best"
        raise ValueError(
            f"{run_dir}: the {which} checkpoint (step {step}) cannot be read ({first}); "
            f"evaluate the {other} one if it is intact, resume the run from latest "
            f"(`jmandril train ... --resume`), or retrain.") from None
    finally:
        manager.close()  # a failed restore leaves orbax's threads, which print at exit
    return meta["method"], cfg, state


def load_params(run_dir: str, which: str = "best"):
    """Restores a run's parameters ('best' or 'latest') with its method and config."""
    method, cfg, state = load_state(run_dir, which)
    return method, cfg, state["params"]
