"""The multi-seed experiment (`make reproduce`, `make reproduce-houses`): each method's
runs trained at every seed (`train_runs`), tuned at the first (`tune_runs`, protocol v2
rule 3), packed to resume on another machine (`pack_runs`, `Carry`), evaluated and kept
seed by seed (`reproduce`), so that it completes in parts.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
from pathlib import Path

from jmandril import config as config_lib
from jmandril import evaluate
from jmandril import family as family_lib
from jmandril.config import Config
from jmandril.io import write_json, write_text

RunSpec = family_lib.RunSpec

TUNE_RULE = ("each outer rate is trained at the config's first seed; the rate with the "
             "lowest best validation score (the family's val_key, the checkpoint kept) is "
             "used at every seed; ties go to the first rate listed")


def _spec_config(base: Config, spec: RunSpec, seed: int, outer_lr: float | None) -> Config:
    cfg = base if not spec.overrides else config_lib.from_dict(
        _merged(base.to_json(), spec.overrides), source=f"run {spec.name}")
    cfg = cfg.replace(seed=seed)
    return cfg if outer_lr is None else cfg.replace(outer_lr=outer_lr)


def _merged(raw: dict, overrides: dict) -> dict:
    out = dict(raw)
    for k, v in overrides.items():
        out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def _run_dir(root: Path, spec: RunSpec, outer_lr: float | None) -> Path:
    return root / (spec.name if outer_lr is None else f"{spec.name}-lr{outer_lr:g}")


PACK_SKIP = ("tb",)  # TensorBoard logs: rewritten from metrics.jsonl's numbers anyway


@dataclasses.dataclass(frozen=True)
class Carry:
    """Where runs travel between machines: each run directory under `out` packed as
    DIR/RELPATH.tar.gz (`pack_runs`), unpacked before training where the run is
    absent here, so that a run interrupted on one machine resumes on another."""

    out: Path
    dir: Path

    def path(self, run: Path) -> Path | None:
        try:
            rel = Path(run).resolve().relative_to(self.out.resolve())
        except ValueError:  # a run outside `out` does not travel
            return None
        return self.dir / f"{rel.as_posix()}.tar.gz"

    def unpack(self, run: Path) -> bool:
        """Unpacks `run`'s pack where the run is not here (no run.json); whether it did."""
        from jmandril.io import unpack_dir

        packed = self.path(run)
        if packed is None or not packed.is_file() or (Path(run) / "run.json").is_file():
            return False
        if Path(run).exists() and not any(Path(run).iterdir()):
            Path(run).rmdir()
        unpack_dir(packed, Path(run))  # carried from another machine: resume it here
        return True


def pack_runs(out: str, carry_dir: str, *, finished: bool = False,
              picked: dict[str, str] | None = None) -> list[Path]:
    """Packs every run under `out` that is not finished (and, with `finished`, the
    finished ones too, but for the first rung of tuning, whose record is all that is
    kept) into `carry_dir`; returns the packs written. Stop the training first: a run
    is packed as it stands on disk. A finished run already packed is not packed again.
    `picked` ({tuned run name: its pick's run directory}, from KEEP/tuning/picks.json):
    a finished tuning run of a name tuned already is packed only if it is the pick (the
    others' records are all that is needed)."""
    picked = {name: Path(run).resolve() for name, run in (picked or {}).items()}
    from jmandril.io import pack_dir

    carry = Carry(Path(out), Path(carry_dir))
    written = []
    for run_file in sorted(Path(out).rglob("run.json")):
        run = run_file.parent
        done = (run / "summary.json").is_file()
        if done and (not finished or run.name.startswith("r1-")):
            continue
        tuned = run.parent.name if run.parent.parent.name == "tune" else None
        if done and tuned in picked and run.resolve() != picked[tuned]:
            continue  # tuning is done, and this candidate is not its pick
        dest = carry.path(run)
        if done and dest.is_file() and _packed_finished(dest):
            continue  # a finished run does not change: its pack stands (no new bytes)
        pack_dir(run, dest, skip=PACK_SKIP)
        written.append(dest)
    return written


def _packed_finished(pack: Path) -> bool:
    """Whether a pack holds a finished run (its summary.json)."""
    import tarfile

    try:
        with tarfile.open(pack, "r:gz") as tar:
            return "summary.json" in tar.getnames()
    except (tarfile.TarError, OSError, EOFError):
        return False  # damaged: pack it again


BUDGET_KEYS = ("meta_steps", "patience")  # what a longer run of the same training changes


def _warm_start(src: Path, run: Path, cfg: Config) -> int:
    """Seeds `run` with `src`, a finished shorter run of the same training (its config
    differs from `cfg` in BUDGET_KEYS only, it ran its whole budget without diverging,
    and it validated at its last step as `cfg` would): its checkpoints and logs are
    copied, so that `run` resumes from `src`'s last step. The steps are the same either
    way (a resume is bitwise an uninterrupted run); tuning's rung 2 thus does not train
    rung 1's steps again. Returns the step `run` goes on from, or 0 (nothing done) where
    `src` is not such a run."""
    try:
        meta = json.loads((src / "run.json").read_text())
        summary = json.loads((src / "summary.json").read_text())
    except (OSError, ValueError):
        return 0
    theirs = {k: v for k, v in meta.get("config", {}).items() if k not in BUDGET_KEYS}
    ours = {k: v for k, v in json.loads(json.dumps(cfg.to_json())).items()
            if k not in BUDGET_KEYS}
    end = summary.get("finished_step")
    latest = src / "checkpoints" / "latest" / str(end)
    if (theirs != ours or summary.get("diverged_at") or summary.get("stopped_early")
            or end != meta["config"].get("meta_steps") or not end or end % cfg.eval_every
            or end >= cfg.meta_steps or not latest.is_dir() or run.exists()):
        return 0
    from jmandril.io import atomic_dir

    with atomic_dir(run) as tmp:
        for entry in ("checkpoints", "metrics.jsonl", "tb"):
            if (src / entry).is_dir():
                shutil.copytree(src / entry, tmp / entry)
            elif (src / entry).is_file():
                shutil.copy2(src / entry, tmp / entry)
        write_json(tmp / "run.json", {**meta, "config": cfg.to_json()})
    return end


def _train_one(method, cfg, run: Path, data_dir, config_name, progress,
               carry: Carry | None = None, start_from: str | None = None):
    from jmandril import train as train_lib

    if start_from is not None and not (run / "run.json").is_file():
        step = _warm_start(Path(start_from), run, cfg)
        if step and progress:
            print(f"{run}: continues {start_from} from its step {step}", flush=True)
    if carry is not None and carry.unpack(run) and progress:
        print(f"{run}: unpacked from {carry.path(run)}", flush=True)

    if progress:
        done = (run / "summary.json").is_file()  # train() checks and reuses it
        print(f"{run} is finished; reusing it" if done
              else f"training {method}, seed {cfg.seed} -> {run}", flush=True)
    # A run that diverges ends there, its best checkpoint standing (protocol v2 rule 4;
    # no v1 run diverged, so v1's kept runs are the same under this rule).
    return train_lib.train(method, cfg, data_dir=data_dir, out=str(run),
                           resume=(run / "run.json").is_file(), config_name=config_name,
                           progress=progress, divergence="stop")


def train_runs(base: Config, specs: list[RunSpec], seeds: list[int], *, data_dir: str,
               out: str, config_name: str = "", progress: bool = True,
               tuned: dict | None = None, picks: dict | None = None,
               carry: Carry | None = None) -> dict[int, list[str]]:
    """Trains every spec at every seed into OUT/seedN/NAME (finished runs are kept,
    interrupted ones resumed); returns {seed: run directories, in spec order}.

    A spec with outer rates is tuned first (`TUNE_RULE`) at the config's first seed,
    into OUT/seedF/NAME-lrR; the picks are written to OUT/tuning.json. `tuned` (a
    tuning.json written earlier, `check_tuning`) gives the picks instead, so that later
    seeds need not retrain the first seed's rates.

    `picks` ({spec name: `tuning.successive_halving`'s result}, protocol v2) gives a
    spec's tuned config keys: every seed trains with them, and the first seed's run is
    the pick's own rung-2 run.
    """
    fam = family_lib.get(base.env)
    first = base.train_seeds[0]
    picked, tuning = {}, dict(tuned or {})
    for spec in specs:
        if spec.method not in fam.methods:
            raise ValueError(f"unknown method {spec.method!r} for env {base.env!r}; choose "
                             f"from {', '.join(fam.methods)}.")
        if len(spec.outer_lrs) < 2:
            picked[spec.name] = spec.outer_lrs[0] if spec.outer_lrs else None
            continue
        if tuned and spec.name in tuned:
            picked[spec.name] = tuned[spec.name]["picked"]
            continue
        scores = {}
        for lr in spec.outer_lrs:
            cfg = _spec_config(base, spec, first, lr)
            summary = _train_one(spec.method, cfg, _run_dir(Path(out) / f"seed{first}", spec, lr),
                                 data_dir, config_name, progress, carry)
            scores[lr] = float(summary[f"best_{fam.val_key}"])
        best = min(spec.outer_lrs, key=lambda lr: (scores[lr], spec.outer_lrs.index(lr)))
        picked[spec.name] = best
        tuning[spec.name] = {"seed": first, "val_key": fam.val_key, "rule": TUNE_RULE,
                             "scores": {f"{lr:g}": v for lr, v in scores.items()},
                             "picked": best}
    if tuning:
        write_json(Path(out) / "tuning.json", tuning)
    runs = {}
    for seed in seeds:
        root = Path(out) / f"seed{seed}"
        runs[seed] = []
        for spec in specs:
            lr = picked[spec.name]
            run = _run_dir(root, spec, lr if len(spec.outer_lrs) > 1 else None)
            cfg = _spec_config(base, spec, seed, lr)
            if picks and spec.name in picks:
                cfg = config_lib.from_dict({**cfg.to_json(), **picks[spec.name]["picked"]},
                                           source=f"run {spec.name}")
                if seed == first:
                    run = Path(picks[spec.name]["run"])
            _train_one(spec.method, cfg, run, data_dir, config_name, progress, carry)
            runs[seed].append(str(run))
    return runs


def tune_runs(base: Config, specs: list[RunSpec], grids: dict[str, dict], *, data_dir: str,
              out: str, keep: str, config_name: str = "", progress: bool = True,
              carry: Carry | None = None) -> dict:
    """Tunes each spec that has a grid ({spec name: {config key: values}}) at the
    config's first seed by successive halving (`tuning.successive_halving`, protocol v2
    rule 3): candidates train into OUT/seedF/tune/NAME/, their records are kept in
    KEEP/NAME/, and the picks in KEEP/picks.json. Returns {spec name: its result}."""
    from jmandril import tuning

    fam = family_lib.get(base.env)
    first = base.train_seeds[0]
    picks_path = Path(keep) / "picks.json"
    picks = evaluate.read_kept(picks_path, "readable JSON", "tune again") if picks_path.is_file() \
        else {}
    for spec in specs:
        if not grids.get(spec.name):
            continue
        cfg = _spec_config(base, spec, first, None)
        picks[spec.name] = tuning.successive_halving(
            cfg, spec.name, grids[spec.name], keep=keep, out=str(Path(out) / f"seed{first}" /
                                                                  "tune"),
            train_fn=functools.partial(_train_at, spec.method, data_dir=data_dir,
                                       config_name=config_name, progress=progress,
                                       carry=carry),
            val_key=fam.val_key, code_version=evaluate.code_version(), progress=progress)
        # Read again before writing: another process may be tuning other runs into the
        # same KEEP (the picks are each derived from their records, so none is lost).
        fresh = evaluate.read_kept(picks_path, "readable JSON", "tune again") \
            if picks_path.is_file() else {}
        write_json(picks_path, {**fresh, spec.name: picks[spec.name]})
    return picks


def _train_at(method: str, cfg: Config, run: str, *, data_dir: str, config_name: str,
              progress: bool, carry: Carry | None = None,
              start_from: str | None = None) -> dict:
    return _train_one(method, cfg, Path(run), data_dir, config_name, progress, carry,
                      start_from)


def check_tuning(tuning: dict, specs: list[RunSpec], first: int, source: str) -> dict:
    """Checks a tuning.json against the specs it is to pick for; returns it."""
    for spec in specs:
        if len(spec.outer_lrs) < 2:
            continue
        entry = tuning.get(spec.name)
        if not isinstance(entry, dict) or entry.get("picked") not in spec.outer_lrs:
            raise ValueError(f"{source} holds no pick of {spec.name!r} among its rates "
                             f"{list(spec.outer_lrs)}; remove it to tune again.")
        if entry.get("seed") != first:
            raise ValueError(f"{source} tuned {spec.name!r} at seed {entry.get('seed')}, "
                             f"not at the config's first seed {first}.")
    return tuning


def _kept_runs(parts: str, specs: list[RunSpec]) -> dict[str, tuple[str, str, Config]]:
    """{spec name: (run, method, config)} of the specs whose evaluation is kept whole in
    `parts` (NAME.json); `evaluate_entries` checks that each still matches."""
    out = {}
    for spec in specs:
        path = Path(parts) / f"{spec.name}.json"
        if not path.is_file():
            continue
        _, run, method, raw = evaluate.read_kept(
            path, "a kept evaluation (unreadable, or no run and config)",
            "evaluate that method again", "per/run", "per/method", "per/config")
        if run is not None:
            out[spec.name] = (run, method, config_lib.from_dict(raw, source=str(path)))
    return out


def _protocol(config: str, base: Config, specs: list[RunSpec], demos: list[int] | None,
              eval_limit: int) -> dict:
    """What a kept seed's results were made with; a later run reuses them only if equal."""
    return {"config_name": config, "config": base.replace(seed=0).to_json(),
            "runs": [dataclasses.asdict(s) for s in specs], "demos": demos,
            "eval_limit": eval_limit}


def _config_differences(stored: dict, new: dict, default: dict, where: str) -> list[str]:
    """Keys whose value differs between a kept seed's config and the new one. A key the
    kept config lacks (one added to `Config` since) counts as the same where the new
    config holds its default: what the kept seed ran with, before the key existed."""
    out = []
    for k in sorted(set(stored) | set(new)):
        if k in stored and k in new:
            if isinstance(stored[k], dict) and isinstance(new[k], dict):
                out += _config_differences(stored[k], new[k], default.get(k) or {},
                                           f"{where}{k}.")
            elif stored[k] != new[k]:
                out.append(where + k)
        elif k not in new or k not in default or new[k] != default[k]:
            out.append(where + k)
    return out


def _kept(path: Path, protocol: dict) -> dict | None:
    """A seed's results kept at `path` by an earlier run, if they match `protocol`."""
    if not path.is_file():
        return None
    kept, stored = evaluate.read_kept(path, "a kept seed's results (unreadable or no protocol)",
                              "recompute that seed", "protocol")
    stored = json.loads(json.dumps(stored))  # the same normal form as the new protocol
    new = json.loads(json.dumps(protocol))
    differ = sorted(k for k in new if k != "config" and stored.get(k) != new[k])
    if isinstance(stored.get("config"), dict):
        differ += _config_differences(stored["config"], new["config"],
                                      json.loads(json.dumps(config_lib.Config().to_json())),
                                      "config.")
    elif stored.get("config") != new["config"]:
        differ.append("config")
    if differ:
        raise ValueError(f"{path} was made with another protocol ({', '.join(differ)} "
                         "differ); remove it to recompute that seed, or keep the seeds in another "
                         "directory.")
    return kept


def reproduce(
    config: str, *, data_dir: str, out: str, seeds: list[int] | None = None,
    methods: list[str] | None = None, specs: list[RunSpec] | None = None,
    demos: list[int] | None = None, eval_limit: int = 0, overrides: dict | None = None,
    progress: bool = True, train_only: bool = False, keep: str | None = None,
    only: list[str] | None = None, grids: dict[str, dict] | None = None,
) -> list[dict]:
    """Trains every run (`specs`, else one per method of the config's family) at each
    seed (default: the config's `seeds`) with `train_runs`, and evaluates each seed's
    runs beside the baselines (seeded alike); returns each seed's results, kept in
    OUT/seedN/eval/results.json so that a rerun reads them back.

    `keep` (a directory) makes the experiment complete in parts across machines: each
    evaluated seed's results are also written to KEEP/seedN.json, and the first seed's
    tuning picks to KEEP/tuning.json; a seed found there (made with the same protocol)
    is neither trained nor evaluated again, and later seeds take the tuning picks from
    there instead of retraining the first seed's rates. The seeds returned are then
    every one of the config's seeds that is in, kept or computed, so that the pooled
    results grow as the parts come in.

    Within a seed, each finished method's results are kept too, in KEEP/seedN-parts/
    until the seed is whole. `only` (names of runs or baselines) trains and evaluates
    those alone, a part of each seed not yet kept: the baselines, which need no
    training, can then run on one machine and the rest on another.

    `grids` ({spec name: {config key: values}}, protocol v2) tunes those specs first
    (`tune_runs`, records kept in KEEP/tuning, else OUT/tuning); every seed then trains
    with the picks. With `train_only`, `only` trains those runs alone (their tuning, then
    the seeds), so that runs tuned already train their later seeds while others tune.
    """
    base = config_lib.load(config, **(overrides or {}))
    fam = family_lib.get(base.env)
    if specs is None:
        methods = list(methods or fam.methods)
        specs = [RunSpec(m, m) for m in methods]
    seeds = list(base.train_seeds if seeds is None else seeds)
    protocol = _protocol(config, base, specs, demos, eval_limit)
    keep_dir = Path(keep) if keep else None
    kept = {s: _kept(keep_dir / f"seed{s}.json", protocol) for s in seeds} if keep_dir else {}
    tuned = None
    first = base.train_seeds[0]
    if keep_dir and (keep_dir / "tuning.json").is_file() and first not in [
            s for s in seeds if kept.get(s) is None]:
        path = keep_dir / "tuning.json"
        tuned = evaluate.read_kept(path, "readable JSON", "tune again")
        tuned = check_tuning(tuned, specs, first, str(path))
    carry = Carry(Path(out), keep_dir / "carried") if keep_dir else None
    picks = None
    if grids and any(kept.get(s) is None for s in seeds):
        todo = [spec for spec in specs if only is None or spec.name in only]
        picks = tune_runs(base, todo, grids, data_dir=data_dir, out=out,
                          keep=str((keep_dir or Path(out)) / "tuning"), config_name=config,
                          progress=progress, carry=carry)
    if train_only:  # `only`: those runs alone (others may be tuning elsewhere meanwhile)
        todo = specs if only is None else [spec for spec in specs if spec.name in only]
        train_runs(base, todo, [s for s in seeds if kept.get(s) is None], data_dir=data_dir,
                   out=out, config_name=config, progress=progress, tuned=tuned, picks=picks,
                   carry=carry)
        return []
    names = [spec.name for spec in specs]
    if only is not None:
        known = names + list(fam.scoring.baselines)
        unknown = sorted(set(only) - set(known))
        if unknown or not only:
            raise ValueError(f"only: no run or baseline named {unknown or only}; choose "
                             f"from {', '.join(known)}.")
    done = {}  # seed -> its whole results
    for seed in seeds:  # each seed evaluated once trained, so that parts finish early
        if kept.get(seed) is not None:
            if progress:
                print(f"seed {seed}: its results are kept in {keep_dir}; reusing them",
                      flush=True)
            done[seed] = kept[seed]
            continue
        parts = None if keep_dir is None else str(keep_dir / f"seed{seed}-parts")
        todo = specs if only is None else [spec for spec in specs if spec.name in only]
        # A run whose evaluation is kept whole needs no training (nor its checkpoint).
        unloaded = _kept_runs(parts, todo) if parts else {}
        runs = train_runs(base, [spec for spec in todo if spec.name not in unloaded], [seed],
                          data_dir=data_dir, out=out, config_name=config, progress=progress,
                          tuned=tuned, picks=picks, carry=carry)[seed]
        trained = iter(runs)
        runs = [unloaded[spec.name][0] if spec.name in unloaded else next(trained)
                for spec in todo]
        unloaded = {run: (method, cfg) for run, method, cfg in unloaded.values()}
        root = Path(out) / f"seed{seed}"
        saved = root / "eval" / "results.json"
        if only is not None:  # a part of this seed, kept until the rest comes in
            evaluate.evaluate_runs(runs, names=[spec.name for spec in todo], data_dir=data_dir,
                          out=str(root / "eval"), demos=demos,
                          baseline_config=base.replace(seed=seed), seed=seed,
                          eval_limit=eval_limit, progress=progress, only=list(only),
                          kept_parts=parts, unloaded=unloaded)
            continue
        if saved.is_file():
            results = evaluate.read_kept(saved, "readable JSON", "evaluate that seed again")
            if not isinstance(results, dict) or results.get("runs") != runs or (
                    demos and results.get("demos") != demos):
                raise ValueError(f"{saved} holds another evaluation (runs or demos differ); "
                                 "remove it or choose another --out.")
        else:
            results = evaluate.evaluate_runs(runs, names=names, data_dir=data_dir,
                                    out=str(root / "eval"), demos=demos,
                                    baseline_config=base.replace(seed=seed), seed=seed,
                                    eval_limit=eval_limit, progress=progress,
                                    kept_parts=parts, unloaded=unloaded)
        if keep_dir:
            # The CPU it was evaluated on.
            results.setdefault("measured", {}).setdefault("cpu", evaluate.cpu_model())
            # Unsorted keys: the methods', splits' and demo counts' order is the tables'.
            write_text(keep_dir / f"seed{seed}.json",
                       json.dumps({**results, "protocol": protocol}, indent=1) + "\n")
            tuning = Path(out) / "tuning.json"
            if seed == first and tuning.is_file():
                write_json(keep_dir / "tuning.json", json.loads(tuning.read_text()))
            if Path(parts).is_dir():  # whole now: seedN.json holds every part
                shutil.rmtree(parts)
        done[seed] = results
    per_seed = list(done.values())
    if keep_dir:  # pool every seed that is in, in the config's order, not only these
        for s in base.train_seeds:
            if s not in done:
                found = _kept(keep_dir / f"seed{s}.json", protocol)
                if found is not None:
                    done[s] = found
        order = list(base.train_seeds) + [s for s in seeds if s not in base.train_seeds]
        per_seed = [done[s] for s in order if s in done]
    return per_seed


def ablate(config: str, spec: RunSpec, like: str, *, data_dir: str, out: str, keep: str,
           demos: list[int] | None = None, overrides: dict | None = None,
           progress: bool = True) -> tuple[dict, dict | None]:
    """An ablation at the config's first seed: `spec` trained with the tuned config keys
    of run `like` (its pick in KEEP/tuning/picks.json) and evaluated alone, as that
    seed's evaluation does (the same splits, demo counts, rule and seed; no baselines).
    Its results are kept in KEEP/ablations/NAME.json, with the protocol they were made
    with, and reused. Returns (its results, `like`'s results at that seed from
    KEEP/seedF.json, or None while that seed is not in)."""
    base = config_lib.load(config, **(overrides or {}))
    first = base.train_seeds[0]
    keep_dir = Path(keep)
    picks_path = keep_dir / "tuning" / "picks.json"
    if not picks_path.is_file():
        raise ValueError(f"the ablation trains with {like}'s tuned pick, and {picks_path} "
                         "does not exist yet: tune first (--tune-only).")
    picks = evaluate.read_kept(picks_path, "tuning picks", "tune again")
    if not isinstance(picks, dict) or not isinstance(picks.get(like), dict) or \
            "picked" not in picks[like]:
        raise ValueError(f"{picks_path} holds no pick for {like!r} yet: tune it first "
                         f"(--tune-only --only {like}).")
    protocol = {**_protocol(config, base, [spec], demos, 0), "like": like,
                "picked": picks[like]["picked"]}
    path = keep_dir / "ablations" / f"{spec.name}.json"
    results = _kept(path, protocol)
    if results is None:
        run = Path(out) / f"seed{first}" / spec.name
        carry = Carry(Path(out), keep_dir / "carried")
        train_runs(base, [spec], [first], data_dir=data_dir, out=out, config_name=config,
                   progress=progress, carry=carry,
                   picks={spec.name: {"picked": picks[like]["picked"], "run": str(run)}})
        results = evaluate.evaluate_runs(
            [str(run)], names=[spec.name], data_dir=data_dir, baselines=False,
            out=str(Path(out) / f"seed{first}" / f"eval-{spec.name}"), demos=demos,
            baseline_config=base.replace(seed=first), seed=first, progress=progress)
        results.setdefault("measured", {}).setdefault("cpu", evaluate.cpu_model())
        write_text(path, json.dumps({**results, "protocol": protocol}, indent=1) + "\n")
    seed_path = keep_dir / f"seed{first}.json"
    against = None
    if seed_path.is_file():
        against = evaluate.read_kept(seed_path, "a kept seed's results", "recompute that seed")
    return results, against
