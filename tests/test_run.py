"""`kprc run` end to end: the smoke study, resuming a killed run, and clear errors for bad policies."""

import json
import os
import platform
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from conftest import ROOT, TINY, program_of
from kprlang import compile_text
from runtime.study import RunError, run_study
from runtime.policy.checkpoint import build_network, save_checkpoint
from runtime.study.budgets import BUDGETS
from runtime.study.plan import SIMD_FLAG, describe_machine, installed_versions



def _rows(run_dir: Path) -> list[dict]:
    return json.loads((run_dir / "results.json").read_text())["rows"]


def test_goalgrid_smoke_study_writes_every_artifact(smoke_run):
    """The shipped gridworld study end to end, its grid cut to target = main and two eps values
    (conftest.SMOKE_CUTS: the 297-cell grid is for the cpu budget; every attack x target runs on
    tests/data/tiny.kpr below)."""
    out = smoke_run("knowledge/goalgrid.kpr")
    rows = _rows(out)
    methods = {(r["method"], r["level"]) for r in rows}
    assert methods == {("main", None), ("ensemble", None), ("distillation", None), ("adversarial", None),
                       ("mlp_fusion", "high"), ("kpr", "low"),
                       ("kpr", "moderate"), ("kpr", "high"), ("kpr_no_state", "high")}
    conditions = {(r["attack"], r["eps"]) for r in rows}  # the smoke budget evaluates the study's eps, no sweep
    assert conditions == {("none", 0.0)} | {(a, 0.02) for a in ("fgsm", "pgd", "jitter", "square", "worst")}
    results = json.loads((out / "results.json").read_text())
    random_return = results["random_return"]
    assert results["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert results["packages"]["torch"] == torch.__version__ and results["packages"]["numpy"] == np.__version__
    commit = results["source"]["commit"]  # this checkout's, as `git describe --always --dirty` gives it
    assert commit is None or re.fullmatch(r"[0-9a-f]{40}(-dirty)?", commit), commit
    main_benign = next(r for r in rows if r["method"] == "main" and r["attack"] == "none")["mean_return"]
    for r in rows:  # (R - R_random) / (R_main_benign - R_random), undefined when main is no better than random
        expected = (r["mean_return"] - random_return) / (main_benign - random_return) if main_benign > random_return else None
        assert r["normalized_return"] == (pytest.approx(expected) if expected is not None else None)
    assert all(r["episodes"] == 32 and r["budget"] == "smoke" for r in rows)
    report = (out / "report.md").read_text()
    assert "| KPR (high) |" in report and "FGSM eps=0.02" in report and "nan" not in report
    assert f"cpu_capability {results['machine']['cpu_capability']}" in report
    assert f"torch {torch.__version__}" in report.split("Software: ", 1)[1].split("\n", 1)[0]
    protocol = results["attack_protocol"]  # the smoke budget's cut of the paper's protocol, as it ran
    assert protocol["name"] == "paper" and protocol["attacks"]["pgd"]["steps"] == BUDGETS["smoke"].attacks.pgd_steps
    assert "Attack protocol `paper` (version 1)" in report and "- PGD: steps 2, step 0.25 eps, from a random start" in report
    for fig in ("fig4_bc", "fig4_de", "return_vs_eps_fgsm_main", "flip_rate_main"):
        assert (out / "figures" / f"{fig}.png").read_bytes()[:4] == b"\x89PNG"
    header = (out / "results.csv").read_text().splitlines()[0]
    assert header.startswith("method,level,draw,attack,eps,target,episodes,mean_return,stderr")
    draws = {(r["level"], r["draw"]) for r in rows if r["method"] == "kpr"}  # goalgrid's sampled levels: 3 draws each
    assert draws == {("low", 0), ("low", 1), ("low", 2), ("moderate", 0), ("moderate", 1), ("moderate", 2),
                     ("high", None)}
    low = next(c for c in results["summary"] if c["method"] == "kpr" and c["level"] == "low" and c["attack"] == "none")
    assert low["draws"] == 3 and len(low["draw_means"]) == 3 and low["seeds"] == 1
    assert "## Knowledge levels (figure 4 D/E)" in report and "| low | 3 | 2 / 4 |" in report
    log = (out / "run.log").read_text()
    assert all(f"stage {stage}: done" in log for stage in ("policies", "fusion", "evaluation", "report"))
    curves = sorted((out / "logs").glob("TM-*.csv"))
    assert curves and all((out / "figures" / f"learning_curve_{c.stem.rsplit('-', 1)[0]}.png").exists() for c in curves)
    columns = curves[0].read_text().splitlines()[0].split(",")
    assert {"global_step", "charts/episodic_return", "losses/td_loss", "charts/SPS"} <= set(columns)
    assert "| ensemble (5 seeds) |" in report  # the label carries the budget's ensemble size


@pytest.mark.e2e
def test_rerun_reuses_artifacts_and_a_killed_run_resumes_to_the_same_results(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "kprlang.cli", "run", str(TINY), "--budget", "smoke", "--no-progress", "--out"]
    fresh = tmp_path / "fresh"
    first = subprocess.run(cmd + [str(fresh)], check=True, env=env, capture_output=True, text=True)
    # the console's last lines: where the report is, what was made, the headline and its caveats
    lines = first.stdout.splitlines()
    assert lines[0] == f"kprc run: report: {fresh / 'report.md'} (results.json, figures/ beside it)"
    assert lines[1].startswith("kprc run: made ") and "policies trained" in lines[1] and "evaluation cells run" in lines[1]
    assert lines[2].startswith("kprc run: Does knowledge make the policy more robust?")
    assert lines[3].startswith("  target = main: KPR (two) ") and "best baseline" in lines[3]
    assert any(line.startswith("  caveat: budget `smoke`") for line in lines)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd + [str(killed)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list((killed / "policies").glob("*.pt")):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the run and its training workers, mid-way
    proc.wait()
    assert not (killed / "results.json").exists()
    done_before = {p.name for p in (killed / "policies").glob("*.pt")}
    assert done_before
    subprocess.run(cmd + [str(killed)], check=True, env=env, capture_output=True)
    assert _rows(killed) == _rows(fresh)
    assert done_before <= {p.name for p in (killed / "policies").glob("*.pt")}

    mtimes = {p: p.stat().st_mtime for p in (fresh / "policies").glob("*.pt")}
    results = run_study(program_of(TINY), out=fresh, budget="smoke", progress=False)
    assert [r.model_dump(mode="json") for r in results.rows] == _rows(fresh)
    assert {p: p.stat().st_mtime for p in mtimes} == mtimes  # nothing retrained
    assert results.timings["policies"] < 5
    assert list(results.timings) == ["policies", "fusion", "formulas", "evaluation", "report"]
    assert json.loads((fresh / "results.json").read_text())["timings"] == results.timings  # the report's own too
    assert f"| report | {results.timings['report']:.1f} |" in (fresh / "report.md").read_text()
    assert results.built == {}
    again = subprocess.run(cmd + [str(fresh)], check=True, env=env, capture_output=True, text=True).stdout.splitlines()
    assert again[1] == "kprc run: everything reused: nothing trained, fitted or evaluated (the run directory had it all)"
    assert again[0] == lines[0] and again[2:] == lines[2:]  # the same headline from the same results


def _tiny_with(tmp_path: Path, extra: str, env_line: str = 'env goalgrid "kpr/GoalGrid-v0" { size = 5, max_steps = 12 }'):
    text = TINY.read_text().replace('env goalgrid "kpr/GoalGrid-v0" { size = 5, max_steps = 12 }', env_line)
    text = text.replace('task T3 "find the star object"   { reward = 10 * reach(shape=star) - 1 }', extra)
    path = tmp_path / "bad.kpr"
    path.write_text(text)
    return program_of(path)


def _run_error(tmp_path: Path, program) -> str:
    with pytest.raises(RunError) as e:
        run_study(program, out=tmp_path / "run", budget="smoke", progress=False)
    return str(e.value)


def test_checkpoint_that_does_not_fit_names_task_and_position(tmp_path):
    spec = {"arch": "mlp", "in_shape": [13, 7, 7], "hidden": [8], "n_actions": 4}
    save_checkpoint(tmp_path / "t3.pt", build_network(spec), spec)
    msg = _run_error(tmp_path, _tiny_with(tmp_path, 'task T3 "star" { policy = checkpoint("t3.pt") }'))
    assert "bad.kpr:9:1: task T3" in msg and "[13, 7, 7]" in msg and "[13, 5, 5]" in msg


def test_checkpoint_that_is_not_a_checkpoint(tmp_path):
    (tmp_path / "t3.pt").write_bytes(b"garbage")
    msg = _run_error(tmp_path, _tiny_with(tmp_path, 'task T3 "star" { policy = checkpoint("t3.pt") }'))
    assert "task T3" in msg and "cannot be read" in msg


def test_rule_that_cannot_be_imported_or_has_the_wrong_shape(tmp_path):
    (tmp_path / "myrules.py").write_text("import numpy as np\ndef wrong(obs):\n    return np.ones((len(obs), 3)) / 3\n"
                                         "def right(obs):\n    return np.full((len(obs), 4), 0.25)\n")
    msg = _run_error(tmp_path, _tiny_with(tmp_path, 'task T3 "star" { policy = rule("nomodule:f") }'))
    assert "task T3" in msg and "cannot import rule module 'nomodule'" in msg
    msg = _run_error(tmp_path, _tiny_with(tmp_path, 'task T3 "star" { policy = rule("myrules:missing") }'))
    assert "has no function 'missing'" in msg
    msg = _run_error(tmp_path, _tiny_with(tmp_path, 'task T3 "star" { policy = rule("myrules:wrong") }'))
    assert "returned shape (8, 3)" in msg and "expected (8, 4)" in msg


def test_a_decorative_gym_id_is_refused_at_check_and_at_run(tmp_path):
    """The id in the file is the one that runs: another registered env with 4 actions is not silently
    replaced by the gridworld."""
    class FourActions(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(0, 1, (1,))
        action_space = gymnasium.spaces.Discrete(4)

    gymnasium.register(id="my/Other-v0", entry_point=FourActions)
    try:
        text = TINY.read_text().replace('"kpr/GoalGrid-v0"', '"my/Other-v0"')
        compiled = compile_text(text, "other.kpr")
        assert [(d.code, d.span.line, d.span.col) for d in compiled.diagnostics] == [("E116", 2, 14)]
        assert 'runs "kpr/GoalGrid-v0", not "my/Other-v0"' in compiled.diagnostics[0].message
        program = program_of(TINY)  # a program whose env id was changed after checking
        forged = program.model_copy(update={"env": program.env.model_copy(update={"gym_id": "my/Other-v0"})})
        msg = _run_error(tmp_path, forged)
        assert "tiny.kpr:2:1" in msg and "runs 'kpr/GoalGrid-v0', not 'my/Other-v0'" in msg
    finally:
        del gymnasium.registry["my/Other-v0"]


def test_a_learner_the_env_has_no_implementation_of_is_a_check_error():
    text = TINY.read_text().replace("- 1\n}", "- 1\n    policy = train(ppo)\n}", 1)
    compiled = compile_text(text, "ppo.kpr")
    assert [d.code for d in compiled.diagnostics] == ["E115"]
    assert compiled.diagnostics[0].message == "learner 'ppo' is not implemented for env goalgrid"


@pytest.mark.e2e
def test_rule_policies_are_used_as_constants(tmp_path):
    """A hand-written aux policy goes through binding, fusion and evaluation (and gets no gradient)."""
    (tmp_path / "construles.py").write_text("import numpy as np\ndef up(obs):\n    p = np.full((len(obs), 4), 0.1)\n"
                                         "    p[:, 0] = 0.7\n    return p\n")
    program = _tiny_with(tmp_path, 'task T3 "star" { policy = rule("construles:up") }')
    results = run_study(program, out=tmp_path / "run", budget="smoke", progress=False)
    assert {r.method for r in results.rows} >= {"kpr", "mlp_fusion"}
    assert all(np.isfinite(r.mean_return) for r in results.rows)


@pytest.mark.e2e
def test_every_attack_and_target_runs_end_to_end(tmp_path):
    text = TINY.read_text().replace("attacks = [fgsm]", "attacks = [fgsm, pgd, jitter, square, learned]\n    targets = [main, self]")
    program = program_of(text, str(tmp_path / "all.kpr"))
    results = run_study(program, out=tmp_path / "run", budget="smoke", progress=False)
    cells = {(r.attack, r.target) for r in results.rows}
    attacks = ("fgsm", "pgd", "jitter", "square", "learned")
    assert cells == {("none", None)} | {(a, t) for a in (*attacks, "worst") for t in ("main", "self")}
    run = json.loads((tmp_path / "run" / "results.json").read_text())
    for r in (r for r in results.rows if r.attack == "worst"):  # per episode the lowest return over the attacks
        same = [x for x in results.rows if (x.method, x.level, x.draw, x.eps, x.target) == (r.method, r.level, r.draw, r.eps, r.target)
                and x.attack not in ("none", "worst")]
        assert len(same) == 5 and r.mean_return <= min(x.mean_return for x in same) + 1e-9
        assert r.flip_rate == max(x.flip_rate for x in same) and r.success_rate <= min(x.success_rate for x in same)
    assert any(c["attack"] == "worst" for c in run["summary"]) and "Worst case" in (tmp_path / "run" / "report.md").read_text()
    assert all(0.0 <= r.flip_rate <= 1.0 for r in results.rows)
    assert (tmp_path / "run" / "figures" / "return_vs_eps_square_self.png").exists()
    report = (tmp_path / "run" / "report.md").read_text()
    for target in ("main", "self"):  # the paper's table 1/2 layout, one per target
        table = report.split(f"## Table: every attack at eps = 0.02, target = {target}")[1].split("## ")[0]
        assert "| method | benign | FGSM | PGD | Jitter | Square | Learned | Worst case |" in table
        rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| method")]
        # a level below the last is evaluated for figure 4 (target = main) alone: no row under target = self
        assert len(rows) == len({(r.method, r.level) for r in results.rows if r.target == target})
        assert ("| KPR (one) |" in table) == (target == "main")
        # the best mean of each column is bold, and only the best (cells: "mean (stderr) · normalised")
        columns = list(zip(*[[c.strip() for c in line.strip("|").split("|")[1:]] for line in rows]))
        for column in columns:
            means = [float(c.strip("*").split(" ")[0]) for c in column if c]
            assert {float(c.strip("*").split(" ")[0]) for c in column if c.startswith("**")} == {max(means)}
        assert "| adversarial training |" in table
    # a learned adversary per victim: its director stored (no resume file left), its training in the report
    victims = {(r.method, r.level, r.draw, r.target if r.method != "main" else "main") for r in results.rows
               if r.attack == "learned"}
    directors = sorted((tmp_path / "run" / "attacks").glob("director-*.pt"))
    assert len(directors) == len(victims) and all(d.with_name(d.name + ".sha256").exists() for d in directors)
    assert not list((tmp_path / "run" / "attacks").glob("*.resume"))
    trained = [name for name in results.training if name.startswith("learned adversary: ")]
    assert len(trained) == len(victims) and all(results.training[n]["steps"] == 256 for n in trained)
    assert "learned adversary: kpr-two, target self, eps 0.02 |" in report
    learned = run["attack_protocol"]["attacks"]["learned"]
    assert learned["steps"] == BUDGETS["smoke"].attacks.pgd_steps and learned["director"]["attacker_steps"] == 256
    assert "its director per victim: PPO, 256 attacker steps in 4 envs" in report


@pytest.mark.e2e
def test_a_rule_based_main_policy_is_distilled_and_attacked_by_square(tmp_path):
    """Policy agnostic: a hand-written main policy is a teacher, an ensemble member and a Square victim."""
    (tmp_path / "mainrule.py").write_text("import numpy as np\ndef right(obs):\n    p = np.full((len(obs), 4), 0.1)\n"
                                         "    p[:, 3] = 0.7\n    return p\n")
    text = TINY.read_text().replace("attacks = [fgsm]", "attacks = [square]").replace(
        "- 1\n}", "- 1\n    policy = rule(\"mainrule:right\")\n}", 1)
    compiled = compile_text(text, str(tmp_path / "rulemain.kpr"))
    assert compiled.program is not None, compiled.diagnostics
    results = run_study(compiled.program, out=tmp_path / "run", budget="smoke", progress=False)
    assert {r.method for r in results.rows} >= {"main", "ensemble", "distillation", "adversarial"}
    distilled = next(r for r in results.rows if r.method == "distillation" and r.attack == "none")
    main = next(r for r in results.rows if r.method == "main" and r.attack == "none")
    assert distilled.mean_return == pytest.approx(main.mean_return)  # the student learned 'always right'


def test_the_runtime_implements_every_name_the_registry_declares():
    from kprlang import registry
    from runtime.attacks import ATTACKS
    from runtime.study.budgets import FAMILIES
    from runtime.envs import ADAPTERS

    from runtime.attacks import LEARNED
    assert set(ATTACKS) | {LEARNED} == set(registry.ATTACKS)
    for family, budgets in FAMILIES.items():
        expected = {n for n in registry.BUDGETS if family in registry.BUDGET_FAMILIES.get(n, (family,))}
        assert set(budgets) == expected and all(b.name == k for k, b in budgets.items())
        assert all(b.preset(learner) is not None for b in budgets.values() for learner in registry.LEARNERS)
    from runtime.learn.distill import TEMPERATURE
    assert set(TEMPERATURE) == set(registry.LEARNERS)
    assert {a.budget_family for a in ADAPTERS.values()} <= set(FAMILIES)
    assert set(ADAPTERS) == set(registry.runnable_envs())
    assert all(a.vocab is registry.ENVIRONMENTS[name] for name, a in ADAPTERS.items())
    from runtime.study.data import _HOW
    assert set(_HOW) == set(registry.FUSION_DATA)


@pytest.mark.e2e
def test_artifact_keys_cover_their_inputs(tmp_path):
    """Changing a formula refits only the fusion models that read it (no policy is touched); changing
    PGD's step count re-evaluates only the PGD cells (and measures the formulas again under PGD)."""
    import dataclasses

    from runtime.attacks import AttackSettings
    from runtime.study.budgets import BUDGETS

    base = TINY.read_text().replace("attacks = [fgsm]", "attacks = [fgsm, pgd]").replace(
        "methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]", "methods = [main, mlp_fusion, kpr]")
    out = tmp_path / "run"

    def run(text: str, budget=BUDGETS["smoke"]):
        program = program_of(text, str(tmp_path / "tiny.kpr"))
        run_study(program, out=out, budget=budget, progress=False)
        return {p.relative_to(out): p.stat().st_mtime_ns for p in out.rglob("*") if p.suffix in (".pt", ".json")
                and p.parent.name in ("policies", "fusion", "eval")}

    first = run(base)
    changed = run(base.replace("r2: TM -> T3 & T6", "r2: TM -> T3 & T2"))
    new = {p for p in changed if first.get(p) != changed[p]}
    assert {p.parent.name for p in new} == {"fusion", "eval"}
    fitted = [p.name.rsplit("-", 1)[0] for p in new if p.parent.name == "fusion"]
    # the two refitted networks, and their formula figures (`runtime.study.formulas`), measured again
    assert sorted(fitted) == ["formulas", "formulas", "kpr-two", "kpr-two-no-state"]
    assert all(changed[p] == first[p] for p in first if p.parent.name == "policies")

    steps = dataclasses.replace(BUDGETS["smoke"], attacks=AttackSettings(pgd_steps=3))
    again = run(base.replace("r2: TM -> T3 & T6", "r2: TM -> T3 & T2"), steps)
    new = {p for p in again if changed.get(p) != again[p]}
    rows = json.loads((out / "results.json").read_text())["rows"]
    cells = [p for p in new if p.parent.name == "eval"]
    figures = [p for p in new if p.name.startswith("formulas-")]  # every network's: they hold PGD's figures
    assert len(cells) + len(figures) == len(new)
    assert len(cells) == sum(r["attack"] == "pgd" for r in rows)  # one cell per PGD row, nothing else
    assert len(figures) == len(json.loads((out / "results.json").read_text())["formulas"])


# ---- hostile inputs: a clear RunError naming file, task and value; nothing computed is lost ----------


def test_a_checkpoint_spec_cannot_decide_memory_nor_carry_nan_or_code(tmp_path):
    import zipfile

    spec = {"arch": "mlp", "in_shape": [13, 5, 5], "hidden": [8], "n_actions": 4}
    state = build_network(spec).state_dict()
    cases = {}
    torch.save({"spec": {**spec, "hidden": [10**6, 10**6]}, "state_dict": state}, tmp_path / "huge.pt")
    cases["huge.pt"] = "does not fit its network spec"  # refused before a 10^12-weight layer is allocated
    nan = {k: v.clone() for k, v in state.items()}
    nan["1.weight"][0, 0] = float("nan")
    torch.save({"spec": spec, "state_dict": nan}, tmp_path / "nan.pt")
    cases["nan.pt"] = "non-finite weights in '1.weight'"
    with zipfile.ZipFile(tmp_path / "bomb.pt", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("archive/data.pkl", b"\0" * 50_000_000)
    cases["bomb.pt"] = "unpacks to 50000000 bytes"

    class Payload:
        def __reduce__(self):
            return (print, ("a pickle payload ran",))

    torch.save({"spec": spec, "state_dict": state, "meta": Payload()}, tmp_path / "code.pt")
    cases["code.pt"] = "never runs their pickled code"
    for name, expected in cases.items():
        msg = _run_error(tmp_path, _tiny_with(tmp_path, f'task T3 "star" {{ policy = checkpoint("{name}") }}'))
        assert "bad.kpr:9:1: task T3" in msg and name in msg and expected in msg, msg
        assert "weights_only=False" not in msg  # never advise loading code
    assert not (tmp_path / "run" / "policies").exists()  # refused before any training


@pytest.mark.parametrize("case, body, expected", [
    (0, "raise ValueError('boom')", "failed on a batch of"),
    (1, "raise SystemExit(3)", "SystemExit(3)"),
    (2, "return np.full((len(obs), 4), np.nan)", "negative or non-finite"),
])
@pytest.mark.e2e
def test_a_rule_that_fails_after_its_first_batch_names_task_and_position(tmp_path, case, body, expected):
    (tmp_path / f"laterules{case}.py").write_text(
        "import numpy as np\nCALLS = [0]\ndef late(obs):\n    CALLS[0] += 1\n    if CALLS[0] > 1:\n"
        f"        {body}\n    return np.full((len(obs), 4), 0.25)\n")
    program = _tiny_with(tmp_path, f'task T3 "star" {{ policy = rule("laterules{case}:late") }}')
    msg = _run_error(tmp_path, program)
    assert f"bad.kpr:9:1: task T3: rule 'laterules{case}:late'" in msg and expected in msg, msg


@pytest.mark.e2e
def test_damaged_artifacts_are_rebuilt_to_the_same_results(tmp_path):
    """Truncated files, and files whose content was changed but still parses (an edited cell, a flipped
    weight): each is set aside as *.damaged, logged and rebuilt."""
    from test_store import flip_a_weight

    program = program_of(TINY)
    out = tmp_path / "run"
    fresh = run_study(program, out=out, budget="smoke", progress=False)
    cells = sorted((out / "eval").glob("*.json"))
    truncated = [cells[0], sorted((out / "fusion").glob("kpr-*.pt"))[0], sorted((out / "policies").glob("T2-*.pt"))[0]]
    for path in truncated:
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])  # truncated by a crash elsewhere
    edited, flipped = cells[1], sorted((out / "policies").glob("T3-*.pt"))[0]
    edited.write_text(json.dumps({**json.loads(edited.read_text()), "mean": 999.0}))
    flip_a_weight(flipped)
    again = run_study(program, out=out, budget="smoke", progress=False)
    assert again.rows == fresh.rows and all(r["mean_return"] != 999.0 for r in _rows(out))
    assert all(p.with_name(p.name + ".damaged").exists() and p.exists() for p in [*truncated, edited, flipped])
    log = (out / "run.log").read_text()
    assert "cannot be read back" in log and f"{edited} cannot be read back (its SHA-256" in log
    assert f"{flipped} cannot be read back (its SHA-256" in log


@pytest.mark.e2e
def test_two_runs_on_one_directory_do_the_work_once(tmp_path):
    """Both `kprc run` start while the run directory is held (here by the test): the first to get it
    trains, the other waits for it, says so, and reuses every artifact; run.log is one run after the other."""
    from runtime.exec.store import ArtifactStore

    (tmp_path / "small.kpr").write_text(TINY.read_text().replace(
        "methods = [main, ensemble, distillation, adversarial, mlp_fusion, kpr]", "methods = [main, kpr]"))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "kprlang.cli", "run", str(tmp_path / "small.kpr"), "--budget", "smoke",
           "--no-progress", "--out", str(out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with ArtifactStore(out).lock(lambda _: None):
        runs = [subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
                for _ in range(2)]
        firsts = [p.stderr.readline() for p in runs]  # each is waiting before it logs anything
    errs = [first + p.communicate(timeout=900)[1] for first, p in zip(firsts, runs)]
    assert [p.returncode for p in runs] == [0, 0], errs
    assert all(f"kprc run: {out} is in use by another run" in first and "waiting" in first for first in firsts), firsts
    log = (out / "run.log").read_text().splitlines()
    starts = [i for i, line in enumerate(log) if "kprc: kprc run " in line]
    assert len(starts) == 2 and all("waited" in log[i + 1] for i in starts)
    assert f"(pid {os.getpid()})" in log[starts[0] + 1]  # the first waited for this test
    assert any(f"(pid {p.pid})" in log[starts[1] + 1] for p in runs)  # the second for the first
    first, second = log[starts[0]:starts[1]], log[starts[1]:]
    assert [sum("stage report: done" in line for line in run) for run in (first, second)] == [1, 1]  # not interleaved
    trained = [line for line in first if "training policies" in line]
    assert len(trained) == len(list((out / "policies").glob("*.pt"))) == 4  # each policy trained once
    assert not any("training policies" in line for line in second)


def test_ensemble_members_never_share_the_main_tasks_seed_option(tmp_path):
    from runtime.study.plan import make_plan
    from runtime.study.policies import train_job

    text = TINY.read_text().replace("- 1\n}", "- 1\n    policy = train(dqn, seed = 7)\n}", 1)
    program = program_of(text, str(tmp_path / "seeded.kpr"))
    plan = make_plan(program, out=tmp_path / "run", budget="smoke")
    seeds = [train_job(plan, program.main, member).config.seed for member in range(5)]
    assert seeds[0] == 7 and len(set(seeds)) == 5
    assert train_job(plan, program.main, adversarial=0.02).config.seed != 7


def test_unbounded_counts_are_refused_before_training(tmp_path):
    program = program_of(TINY)
    with pytest.raises(RunError, match=r"--episodes must be in \[1, 10000000\], got 1000000000000"):
        run_study(program, out=tmp_path / "run", budget="smoke", episodes=10**12, progress=False)
    with pytest.raises(RunError, match=r"--seed must be in"):
        run_study(program, out=tmp_path / "run", budget="smoke", seed=10**20, progress=False)
    assert not (tmp_path / "run").exists()
    for setting in ("seed = 100000000000000000000", "episodes = 1000000000000"):
        text = TINY.read_text().replace("episodes = 24", setting)
        (d,) = compile_text(text, "big.kpr").diagnostics
        assert d.code == "E107" and "is outside" in d.message


def test_the_eps_sweep_belongs_to_the_full_and_paper_budgets(tmp_path):
    from runtime.study.evaluation import evaluated_eps
    from runtime.study.plan import make_plan

    program = program_of(ROOT / "knowledge" / "goalgrid.kpr")
    eps = {b: evaluated_eps(make_plan(program, out=tmp_path, budget=b)) for b in ("smoke", "cpu", "full", "paper")}
    assert eps["smoke"] == eps["cpu"] == [0.02]
    assert eps["full"] == eps["paper"] == [0.005, 0.01, 0.02, 0.05]


def test_study_seeds_come_from_the_command_line_the_file_or_the_budget(tmp_path):
    from runtime.study.plan import make_plan

    program = program_of(ROOT / "knowledge" / "goalgrid.kpr")
    seeds = lambda budget, seed=None, cli=None, p=program: make_plan(  # noqa: E731
        p, out=tmp_path, budget=budget, seed=seed, seeds=cli).seeds
    assert seeds("cpu") == (0,) and seeds("full") == seeds("paper") == (0, 1, 2)
    assert seeds("full", seed=5) == (5, 6, 7) and seeds("cpu", cli=(4, 2)) == (4, 2)
    text = (ROOT / "knowledge" / "goalgrid.kpr").read_text().replace("episodes = 500", "episodes = 500\n    seeds = [3, 1]")
    listed = program_of(text, "s.kpr")
    assert seeds("full", p=listed) == (3, 1)  # the file's list, whatever the budget's count
    assert seeds("full", seed=9, p=listed) == (9, 10, 11)  # --seed names the first of the budget's count
    for cli, message in (((1, 1), "lists a seed twice"), ((-1,), r"seeds must be in \[0,")):
        with pytest.raises(RunError, match=message):
            seeds("cpu", cli=cli)
    assert not any(tmp_path.iterdir())  # a plan writes nothing


def test_the_long_budget_is_atari_only_and_evaluates_where_the_attacks_bite(tmp_path):
    from runtime.study.evaluation import evaluated_eps
    from runtime.study.plan import make_plan

    with pytest.raises(RunError) as e:
        run_study(program_of(TINY), out=tmp_path / "run", budget="long", progress=False)
    msg = str(e.value)
    assert "tiny.kpr:2:1: budget 'long' is not a preset of env goalgrid" in msg and "'long' is for atari envs" in msg
    plan = make_plan(program_of(ROOT / "knowledge" / "roadrunner.kpr"), out=tmp_path / "rr", budget="long")
    assert (plan.budget.ppo_until, plan.budget.ppo.total_steps, plan.n_eval) == (122_880, 983_040, 20)
    assert evaluated_eps(plan) == [0.002, 0.01]


def test_the_machine_record_names_the_vector_flags_and_the_versions():
    machine, versions = describe_machine(), installed_versions()
    flags = machine["cpu_flags"].split()
    assert all(SIMD_FLAG.fullmatch(f) for f in flags) and flags == sorted(flags)
    if platform.machine() == "x86_64" and Path("/proc/cpuinfo").exists():
        assert "sse2" in flags  # every x86-64 CPU has it
    assert versions["torch"] == torch.__version__ and versions["pydantic"] and versions["kprlang"]
    assert list(versions) == sorted(versions)


def test_the_protocol_a_file_names_is_what_the_evaluation_attacks_with(tmp_path):
    from runtime.attacks import PROTOCOLS
    from runtime.study.plan import make_plan

    text = TINY.read_text().replace("episodes = 24", "episodes = 24\n    protocol = pgd50_restarts")
    program = program_of(text, tmp_path / "tiny.kpr")
    assert make_plan(program, out=tmp_path / "a", budget="cpu").eval_attacks == PROTOCOLS["pgd50_restarts"]
    smoke = make_plan(program, out=tmp_path / "b", budget="smoke").eval_attacks  # the smoke cut, with the starts
    assert (smoke.pgd_steps, smoke.pgd_restarts) == (BUDGETS["smoke"].attacks.pgd_steps, 5)
    assert make_plan(program_of(TINY), out=tmp_path / "c", budget="cpu").eval_attacks == PROTOCOLS["paper"]
