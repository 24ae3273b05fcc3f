"""The artifact store's keys and damaged-artifact handling, and progress off a terminal."""

import dataclasses
import json
from pathlib import Path

import pytest

from kprlang.files import write_text_atomic
from runtime.logs import Progress
from runtime.store import FORMAT_VERSION, ArtifactStore, canonical, stable_hash


@dataclasses.dataclass(frozen=True)
class Config:
    steps: int = 10
    widths: tuple[int, ...] = (64, 32)


def test_keys_are_plain_data_and_refuse_reprs():
    assert canonical(Config()) == {"__dataclass__": "Config", "steps": 10, "widths": [64, 32]}
    assert canonical({"p": Path("a/b"), "x": float("nan")}) == {"p": "a/b", "x": "nan"}
    assert stable_hash(Config()) != stable_hash(Config(steps=11))
    with pytest.raises(TypeError, match="cannot use a object in an artifact key"):
        stable_hash([object()])  # a repr (with its memory address) never enters a key


def test_a_key_covers_format_kind_name_and_inputs(tmp_path):
    store = ArtifactStore(tmp_path)
    a = store.artifact("fusion", "kpr-high", [Config()])
    assert a.path == tmp_path / "fusion" / f"kpr-high-{a.key}.pt" and FORMAT_VERSION >= 2
    others = [store.artifact("eval", "kpr-high", [Config()]), store.artifact("fusion", "kpr-low", [Config()]),
              store.artifact("fusion", "kpr-high", [Config(widths=(64, 64))])]
    assert len({a.key, *(o.key for o in others)}) == 4


def test_a_damaged_artifact_is_set_aside_and_rebuilt(tmp_path, caplog):
    store = ArtifactStore(tmp_path)
    art = store.artifact("eval", "cell", [1], suffix="json")
    art.path.parent.mkdir(parents=True)
    art.path.write_text('{"mean": 1.0, "std')  # truncated by a crash of another tool
    built = []

    def build():
        built.append(1)
        return {"mean": 2.0}

    def write(path, value):
        write_text_atomic(path, json.dumps(value))

    value = store.get_or_create(art, build, write, lambda p: json.loads(p.read_text()))
    assert value == {"mean": 2.0} and built == [1]
    assert art.path.with_name(art.path.name + ".damaged").exists() and "cannot be read back" in caplog.text
    assert store.get_or_create(art, build, write, lambda p: json.loads(p.read_text())) == {"mean": 2.0}
    assert built == [1]  # read back, not rebuilt


def test_progress_off_a_terminal_is_one_line_per_job(capsys):
    with Progress(2, "training policies", enabled=True) as progress:
        progress.update("TM")
        progress.update("T1")
    assert capsys.readouterr().err.splitlines() == ["training policies 1/2: TM", "training policies 2/2: T1"]
    with Progress(2, "quiet", enabled=False) as progress:
        progress.update("TM")
    assert capsys.readouterr().err == ""
