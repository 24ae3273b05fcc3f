"""`kprc run --executor ray`: the gridworld study on a local Ray cluster gives the local executor's rows, a
job whose worker is killed is retried, a job's own error is not, and the flags are checked."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from conftest import ROOT, TINY, program_of
from kprlang.cli import build_parser
from kprlang.cli import main as kprc
from runtime.study import run_study

pytestmark = pytest.mark.xdist_group("ray")  # one worker starts the module's cluster

HERE = [str(ROOT / "tests")]  # where a Ray worker imports this module's job functions from


@pytest.fixture(scope="module")
def cluster():
    """The executor on one local two-CPU Ray cluster for the module (starting one costs a few seconds)."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'kprlang[ray]')")
    from runtime.exec.ray_cluster import RayCluster

    ray.init(num_cpus=2, include_dashboard=False)
    yield RayCluster()
    ray.shutdown()


def _die_once(marker: str) -> int:
    """A job that kills its own worker process the first time it runs, and returns its pid the next."""
    path = Path(marker)
    if not path.exists():
        path.write_text(str(os.getpid()))
        os._exit(1)
    return os.getpid()


def _count_and_fail(marker: str) -> None:
    """A job that raises, counting its attempts in ``marker``."""
    path = Path(marker)
    path.write_text(str(int(path.read_text() or 0) + 1) if path.exists() else "1")
    raise ValueError(f"job {path.name} failed")


@pytest.mark.e2e
def test_a_smoke_study_on_ray_gives_the_local_executors_rows(cluster, tmp_path):
    """tests/data/tiny.kpr with a sampled level (two draws), methods that train, distil, adversarially
    train and fit: every job a Ray task, the same rows as the local pool (compared as results.json has
    them: a NaN normalized return is null there), a log line per job."""
    text = TINY.read_text().replace("rules one = two[r1]", "rules one = sample(two, formulas = 1, tasks = 2, draws = 2, seed = 0)")
    assert "sample(" in text
    program = program_of(text, tmp_path / "tiny.kpr")
    run_study(program, out=tmp_path / "local", budget="smoke", progress=False)
    run_study(program, out=tmp_path / "ray", budget="smoke", progress=False, executor=cluster)
    assert json.loads((tmp_path / "ray" / "results.json").read_text())["rows"] == \
        json.loads((tmp_path / "local" / "results.json").read_text())["rows"]
    log = (tmp_path / "ray" / "run.log").read_text()
    made = sorted(p.name for folder in ("policies", "eval") for p in (tmp_path / "ray" / folder).iterdir()
                  if p.suffix != ".sha256")  # an artifact's digest is written with it, by the same job
    assert made and all(f"job {name} ran on " in log for name in made)
    assert "ran on" not in (tmp_path / "local" / "run.log").read_text()


@pytest.mark.e2e
def test_a_job_whose_worker_is_killed_is_retried_and_the_batch_completes(cluster, tmp_path):
    jobs = [str(tmp_path / name) for name in ("a", "b", "c")]
    done: dict[str, int] = {}
    cluster.run(_die_once, jobs, 2, done.__setitem__, import_paths=HERE)
    assert sorted(done) == jobs
    for job in jobs:  # the retry ran in another process than the one that died
        assert done[job] != int(Path(job).read_text())


def test_a_jobs_own_error_reaches_the_caller_and_is_not_retried(cluster, tmp_path):
    marker = tmp_path / "attempts"
    with pytest.raises(ValueError, match="job attempts failed"):
        cluster.run(_count_and_fail, [str(marker)], 1, lambda job, result: None, import_paths=HERE)
    assert marker.read_text() == "1"


def test_executor_flags_parse_and_a_ray_address_needs_the_ray_executor(tmp_path, capsys):
    args = build_parser(plugins=True).parse_args(["run", "x.kpr", "--executor", "ray", "--ray-address", "auto"])
    assert (args.executor, args.ray_address) == ("ray", "auto")
    assert build_parser(plugins=True).parse_args(["run", "x.kpr"]).executor == "local"
    with pytest.raises(SystemExit) as exit_:
        build_parser(plugins=True).parse_args(["run", "x.kpr", "--executor", "dask"])
    assert exit_.value.code == 2
    capsys.readouterr()
    assert kprc(["run", str(ROOT / "tests" / "data" / "tiny.kpr"), "--ray-address", "auto"]) == 2
    assert capsys.readouterr().err == "kprc run: --ray-address names a Ray cluster; it needs --executor ray\n"
    assert not (tmp_path / "runs").exists()
