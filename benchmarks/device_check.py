"""The GPU path, checked in one short run: smoke studies on the device, the CPU's decisions beside the
device's, PPO's speed there, one attacked evaluation's throughput and the peak device memory.

    python -m benchmarks.device_check [--device cuda] [--out DIR] [--programs A.kpr,B.kpr] [--ppo-updates 8]

(``benchmarks/device_check.sh`` runs it with the settings for an 8-minute lease on one GPU.) What it
measures, printed as one table and written to ``DIR/device_check.json``:

1. ``kprc run FILE --budget smoke --device D`` of every program (default: the gridworld and the three
   Atari games): its wall time and rows. A study trained on the device is not the CPU's study: float
   rounding differs between the two (cuDNN's convolutions, reduction orders), and a few thousand steps of
   training amplify it, so its rows are not compared with a CPU run's.
2. **Where the computation is the same, the results must be**: each study's main policy, as that study
   trained it, plays the same evaluation episodes on the CPU and on the device, benign and under FGSM at
   the study's eps computed on itself (one forward and one backward pass: the attack path). Printed: the
   largest logit difference on the first observations, the decisions that differ, and both mean returns.
   A decision differs only at a near-tie of two logits (the difference is at float rounding, ~1e-5);
   once one does, the episode goes elsewhere, so the returns are compared with that said.
3. PPO's agent steps/s on Road Runner (CleanRL's settings, ``--ppo-updates`` updates) on the device and
   on the CPU (one torch thread, as the study trains), and `bench_ppo.CLEANRL_SPS` (CleanRL's
   ``ppo_atari_envpool.py`` on a 2-core CPU machine, measured here: CleanRL publishes no GPU figure that
   this check could quote).
4. One attacked evaluation: PGD (the study's settings) on the PPO policy of 3, ``--episodes`` Road Runner
   episodes in one batch: decisions/s on the device and on the CPU.
5. Peak device memory (``torch.cuda.max_memory_allocated``) over 2-4; a study's own workers are other
   processes, their memory is not in it.

On a machine without CUDA, ``--device cpu`` runs every step against itself (tests/test_device_check.py
does, on a small program, so the check cannot rot); its step-2 differences must then be exactly zero.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import torch

from benchmarks.bench_ppo import CLEANRL_SPS, SCORE
from kprlang import compile_file
from kprlang.files import write_text_atomic
from kprlang.vocab import ROADRUNNER
from runtime.api import load_policy
from runtime.attacks import make_attack
from runtime.envs import ADAPTERS, to_unit_float
from runtime.study.episodes import run_episodes
from runtime.learn.ppo import PPOConfig, train_ppo
from runtime.fusion.methods import PolicyMethod
from runtime.study import run_study
from runtime.study.plan import make_plan

ROOT = Path(__file__).resolve().parents[1]
PROGRAMS = ("knowledge/goalgrid.kpr", "knowledge/roadrunner.kpr", "knowledge/spaceinvaders.kpr", "knowledge/riverraid.kpr")


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def smoke_study(path: Path, device: str, out: Path) -> dict[str, Any]:
    """Step 1: ``kprc run PATH --budget smoke --device D``; rows and wall time."""
    program = compile_file(path).program
    if program is None:
        raise SystemExit(f"device_check: {path} does not compile: run `kprc check {path}`")
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        results = run_study(program, out=out, budget="smoke", device=device, progress=False)
    return {"program": str(path), "seconds": time.perf_counter() - t0, "rows": len(results.rows), "run_dir": str(out)}


def same_computation(path: Path, run_dir: Path, device: str, episodes: int) -> dict[str, Any]:
    """Step 2: the run's main policy on the CPU and on ``device``, on the same episodes and attack draws."""
    program = compile_file(path).program
    plan = make_plan(program, out=run_dir, budget="smoke")
    adapter, reward, eps = plan.adapter, program.main.reward, program.experiment.eps
    figures: dict[str, Any] = {}
    policies = {d: load_policy(run_dir, "main", device=d) for d in ("cpu", device)}
    cpu = policies["cpu"]
    batch, _ = adapter.make(reward, 32, 0).reset()  # 32 first observations of seeded episodes
    logits = {d: p.logits(batch).detach().cpu() for d, p in policies.items()}
    figures["max_logit_diff"] = float((logits["cpu"] - logits[device]).abs().max())
    for attack in ("none", "fgsm"):
        per_device = {}
        for d, p in policies.items():
            perturb = None
            if attack != "none":
                attacker = make_attack(attack, eps, torch.Generator(device=d).manual_seed(0))
                net = p.decider.net
                perturb = lambda x, a=attacker, n=net: a(n, x)
            stats = run_episodes(p.decider, adapter.make(reward, episodes, 0, autoreset=False), adapter.success,
                                 perturb, d)
            per_device[d] = stats
        x = to_unit_float(batch, cpu.observation_space, "cpu")
        acts = {d: p.decider.act(x.to(d)).cpu() for d, p in policies.items()}
        figures[attack] = {"cpu_mean": per_device["cpu"].mean, "device_mean": per_device[device].mean,
                           "decisions_differ_on_batch": int((acts["cpu"] != acts[device]).sum())}
    return figures


def ppo_speed(device: str, updates: int) -> tuple[dict[str, float], torch.nn.Module]:
    """Step 3: PPO's agent steps/s on Road Runner on ``device`` and on the CPU; the device's actor."""
    adapter = ADAPTERS["roadrunner"]({p.name: p.default for p in ROADRUNNER.params})
    config = PPOConfig(total_steps=updates * PPOConfig().batch_size)
    speeds, actor = {}, None
    for d in dict.fromkeys((device, "cpu")):
        net, info = train_ppo(lambda n, g: adapter.make(SCORE, n, g), config, d)
        speeds[d] = info["global_step"] / (info["rollout_seconds"] + info["learn_seconds"])
        actor = net if d == device else actor
    return speeds, actor


def attacked_throughput(actor: torch.nn.Module, device: str, episodes: int) -> dict[str, float]:
    """Step 4: PGD decisions/s in one batch of Road Runner episodes (capped at 4,000 frames)."""
    adapter = ADAPTERS["roadrunner"]({**{p.name: p.default for p in ROADRUNNER.params}, "max_episode_frames": 4_000})
    speeds = {}
    for d in dict.fromkeys((device, "cpu")):
        net = actor.to(d).eval()
        attacker = make_attack("pgd", 0.002, torch.Generator(device=d).manual_seed(0))
        t0 = time.perf_counter()
        stats = run_episodes(PolicyMethod("main", net), adapter.make(SCORE, episodes, 0, autoreset=False), adapter.success,
                             lambda x, a=attacker, n=net: a(n, x), d)
        _sync(d)
        speeds[d] = stats.decisions / (time.perf_counter() - t0)
    return speeds


def describe(device: str) -> dict[str, Any]:
    info = {"torch": torch.__version__, "python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "device": device}
    if device.startswith("cuda"):
        info["gpu"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    return info


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--out", type=Path, default=Path(os.environ.get("OUT") or "runs/device-check"))
    ap.add_argument("--programs", default=",".join(PROGRAMS))
    ap.add_argument("--ppo-updates", type=int, default=8, help="PPO updates of 1024 agent steps (step 3)")
    ap.add_argument("--episodes", type=int, default=8, help="episodes of steps 2 and 4")
    args = ap.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"device_check: --device {args.device}, but torch {torch.__version__} sees no CUDA device "
                         "(--device cpu runs the check against the CPU)")
    torch.set_num_threads(1)
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(args.device)
    report: dict[str, Any] = {"machine": describe(args.device), "studies": [], "same_computation": {}}
    t_all = time.perf_counter()
    for rel in args.programs.split(","):
        path = (ROOT / rel) if not Path(rel).is_absolute() else Path(rel)
        study = smoke_study(path, args.device, args.out / "runs" / path.stem)
        report["studies"].append(study)
        print(f"smoke study {path.name} on {args.device}: {study['rows']} rows in {study['seconds']:.0f} s", flush=True)
        same = same_computation(path, Path(study["run_dir"]), args.device, args.episodes)
        report["same_computation"][path.stem] = same
        print(f"  main policy, cpu vs {args.device}: max |logit diff| {same['max_logit_diff']:.2e}; "
              + "; ".join(f"{a}: mean {same[a]['cpu_mean']:.2f} vs {same[a]['device_mean']:.2f}, "
                          f"{same[a]['decisions_differ_on_batch']}/32 decisions differ" for a in ("none", "fgsm")), flush=True)
    speeds, actor = ppo_speed(args.device, args.ppo_updates)
    report["ppo_sps"] = {**speeds, "cleanrl_cpu_reference": CLEANRL_SPS}
    print("PPO on Road Runner, agent steps/s: " + ", ".join(f"{d} {s:.0f}" for d, s in speeds.items())
          + f"; CleanRL's ppo_atari_envpool.py on a 2-core CPU: {CLEANRL_SPS:.0f}", flush=True)
    throughput = attacked_throughput(actor, args.device, args.episodes)
    report["pgd_decisions_per_s"] = throughput
    print("PGD evaluation, decisions/s: " + ", ".join(f"{d} {s:.0f}" for d, s in throughput.items()), flush=True)
    if args.device.startswith("cuda"):
        report["peak_device_memory_mib"] = torch.cuda.max_memory_allocated(args.device) / 2**20
        print(f"peak device memory (this process): {report['peak_device_memory_mib']:.0f} MiB")
    report["seconds"] = time.perf_counter() - t_all
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out / "device_check.json", json.dumps(report, indent=2) + "\n")
    print(f"device check done in {report['seconds']:.0f} s: {args.out / 'device_check.json'}")


if __name__ == "__main__":
    main()
