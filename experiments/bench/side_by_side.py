"""Runs jmandril's benchmarks beside the peers in ../shared/peers, in alternating
rounds on one machine, and prints the ratios (the only figures that survive noise).

    python3 -m venv /tmp/imitref && /tmp/imitref/bin/pip install torch==2.13.0 imitation==1.0.1
    .venv/bin/python experiments/bench/side_by_side.py --peer-python /tmp/imitref/bin/python

Each round runs the peer in its own process, then jmandril in its own process (so
neither warms the other's caches), and reports peer_time / jmandril_time per round
and the median over rounds. The meta-step cases also report each process's peak
resident memory: jmandril's rounds load the step from a persistent compilation cache
(what every run after a user's first does), filled by one compiling run before the
rounds, whose memory is reported too (cold_rss_*: a first run's). Use --cases to pick
planner, meta-step-1, meta-step-3 (the paper CNN), cpu-meta-step-1, cpu-meta-step-3 (the
cpu config's CNN, 64-64-32-32; the peer's widths replaced by torch_peer_widths.py).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[2]
PEERS = ROOT.parent / "shared" / "peers"
JMANDRIL = [sys.executable, "-m", "jmandril.cli"]


def _run_json(cmd: list[str], env: dict | None = None) -> dict:
    """The last JSON line `cmd` prints, with "peak_rss_gb": its process's peak resident
    memory (from wait4, as /usr/bin/time -v reads it)."""
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.PIPE, text=True,
                                env=None if env is None else {**os.environ, **env})
        err = proc.stderr.read()
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode:
            raise subprocess.CalledProcessError(proc.returncode, cmd, stderr=err)
        out.seek(0)
        result = json.loads(out.read().strip().splitlines()[-1])
    return {**result, "peak_rss_gb": usage.ru_maxrss / 1e6}  # ru_maxrss is in KiB


def _planner_round(peer_python: str, tmp: str) -> dict:
    occ = f"{tmp}/imitation_D.npy"
    peer = _run_json([peer_python, str(PEERS / "imitation_solver.py"), "--json",
                      "--save-occupancy", occ])
    ours = _run_json(JMANDRIL + ["bench", "planner", "--json", "--imitation-occupancy", occ])
    peer_ms = peer["median_ms_per_task"]
    return {
        "imitation_ms": peer_ms,
        "single_ms": ours["median_ms_per_task_single"],
        "batched_ms": ours["median_ms_per_task_batched"],
        "vmap_ms": ours["median_ms_per_task_vmap"],
        "speedup_single": peer_ms / ours["median_ms_per_task_single"],
        "speedup_batched": peer_ms / ours["median_ms_per_task_batched"],
        "speedup_vmap": peer_ms / ours["median_ms_per_task_vmap"],
        "max_abs_diff_vs_imitation": max(ours["max_abs_diff_vs_imitation"],
                                         ours["max_abs_diff_batched_vs_imitation"]),
        "max_abs_diff_vs_imitation_float64": ours["max_abs_diff_vs_imitation_float64"],
    }


CPU_WIDTHS = "64,64,32,32"  # the cpu config's CNN (configs/cpu.json)


def _meta_step_args(inner_steps: int, tasks: int, widths: str | None) -> list[str]:
    args = ["bench", "meta-step", "--tasks", str(tasks), "--inner-steps", str(inner_steps),
            "--json"]
    return args + ([] if widths is None else ["--widths", widths])


def _meta_step_round(peer_python: str, inner_steps: int, tasks: int,
                     widths: str | None, cache: str) -> dict:
    args = ["--tasks", str(tasks), "--inner-steps", str(inner_steps), "--json"]
    if widths is None:
        peer = _run_json([peer_python, str(PEERS / "torch_mandril_step.py")] + args)
    else:  # the same peer, its CNN's widths replaced (torch_peer_widths.py)
        shim = pathlib.Path(__file__).with_name("torch_peer_widths.py")
        peer = _run_json([peer_python, str(shim), "--widths", widths] + args)
    ours = _run_json(JMANDRIL + _meta_step_args(inner_steps, tasks, widths),
                     {"JMANDRIL_COMPILE_CACHE": cache})
    peer_s = peer.get("median_s", peer.get("median_seconds"))
    return {"torch_s": peer_s, "jmandril_s": ours["median_s"],
            "time_ratio_jmandril_over_torch": ours["median_s"] / peer_s,
            "torch_rss_gb": peer["peak_rss_gb"], "jmandril_rss_gb": ours["peak_rss_gb"],
            "rss_ratio_jmandril_over_torch": ours["peak_rss_gb"] / peer["peak_rss_gb"],
            "jmandril_compile_s": ours["compile_s"]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer-python", required=True,
                        help="python of a venv with torch==2.13.0 imitation==1.0.1")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cases", default="planner,meta-step-1,meta-step-3")
    parser.add_argument("--tasks", type=int, default=16, help="tasks per meta-step")
    args = parser.parse_args(argv)
    if not (PEERS / "imitation_solver.py").exists():
        sys.exit(f"peers not found at {PEERS}")
    summary = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases.split(","):
            rounds = []
            for i in range(args.rounds):
                if case == "planner":
                    r = _planner_round(args.peer_python, tmp)
                elif case in ("meta-step-1", "meta-step-3", "cpu-meta-step-1",
                              "cpu-meta-step-3"):
                    step = (int(case.rsplit("-", 1)[1]), args.tasks,
                            CPU_WIDTHS if case.startswith("cpu-") else None)
                    cache = f"{tmp}/xla-{case}"
                    if i == 0:  # compiles into a fresh cache: the first run's memory
                        cold = _run_json(JMANDRIL + _meta_step_args(*step),
                                         {"JMANDRIL_COMPILE_CACHE": cache})
                        print(json.dumps({"case": case, "compiling_run": {
                            "jmandril_rss_gb": cold["peak_rss_gb"],
                            "jmandril_compile_s": cold["compile_s"]}}), flush=True)
                    r = _meta_step_round(args.peer_python, *step, cache)
                    r["jmandril_cold_rss_gb"] = cold["peak_rss_gb"]
                    r["cold_rss_ratio_jmandril_over_torch"] = (cold["peak_rss_gb"]
                                                              / r["torch_rss_gb"])
                else:
                    sys.exit(f"unknown case {case!r}: use planner, meta-step-1, meta-step-3, "
                             "cpu-meta-step-1, cpu-meta-step-3")
                print(json.dumps({"case": case, "round": i, **r}), flush=True)
                rounds.append(r)
            summary[case] = {k: statistics.median(r[k] for r in rounds) for k in rounds[0]}
    print(json.dumps({"median_over_rounds": summary}, indent=1))


if __name__ == "__main__":
    main()
