"""benchmarks/device_check.py on the CPU (`--device cpu`), so that the GPU check cannot rot: every step
runs, and where the computation is the same (the CPU against itself) the figures agree exactly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT
from benchmarks import device_check


@pytest.mark.e2e
def test_device_check_on_the_cpu(tmp_path):
    text = (ROOT / "tests" / "data" / "tiny.kpr").read_text()
    assert text.count("methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]") == 1
    program = tmp_path / "tiny_main.kpr"  # the main policy alone: the check needs a study, not its methods
    program.write_text(text.replace("methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]", "methods = [main]"))
    out = tmp_path / "out"
    device_check.main(["--device", "cpu", "--programs", str(program), "--ppo-updates", "1", "--episodes", "2", "--out", str(out)])
    report = json.loads((out / "device_check.json").read_text())
    (study,) = report["studies"]
    assert study["rows"] > 0 and Path(study["run_dir"], "results.json").exists()
    same = report["same_computation"]["tiny_main"]
    assert same["max_logit_diff"] == 0.0
    for attack in ("none", "fgsm"):
        assert same[attack]["cpu_mean"] == same[attack]["device_mean"]
        assert same[attack]["decisions_differ_on_batch"] == 0
    assert report["ppo_sps"]["cpu"] > 0 and report["pgd_decisions_per_s"]["cpu"] > 0
    assert report["machine"]["device"] == "cpu" and "peak_device_memory_mib" not in report


@pytest.mark.e2e
def test_the_shell_script_refuses_cuda_without_a_gpu_in_one_line():
    """CI has no GPU: the script says so and what to run instead (the check is never skipped silently)."""
    done = subprocess.run([str(ROOT / "benchmarks" / "device_check.sh"), "--device", "cuda:0"], capture_output=True,
                          text=True, env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable})
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert "sees no CUDA device" in done.stderr and "--device cpu" in done.stderr
