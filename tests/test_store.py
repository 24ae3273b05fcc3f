"""The artifact store's keys, damaged-artifact handling (unreadable, or not the bytes published), the run
directory's lock, and progress off a terminal or on one without a size."""

import dataclasses
import json
import logging
import sys
import threading
from contextlib import suppress
from pathlib import Path

import pytest
import torch

from runtime.exec.logs import Progress
from runtime.policy.checkpoint import build_network, checkpoint_bytes, read_checkpoint
from runtime.exec.store import FORMAT_VERSION, ArtifactStore, DamagedArtifactError, canonical, stable_hash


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

    def encode(value):
        return json.dumps(value).encode()

    value = store.get_or_create(art, build, encode, lambda p: json.loads(p.read_text()))
    assert value == {"mean": 2.0} and built == [1]
    assert art.path.with_name(art.path.name + ".damaged").exists() and "cannot be read back" in caplog.text
    assert store.get_or_create(art, build, encode, lambda p: json.loads(p.read_text())) == {"mean": 2.0}
    assert built == [1]  # read back, not rebuilt


def _read_cell(path: Path) -> dict:
    return json.loads(path.read_text())


def test_an_edited_artifact_that_still_parses_is_set_aside(tmp_path, caplog):
    store = ArtifactStore(tmp_path)
    art = store.artifact("eval", "cell", [1], suffix="json")
    art.publish(b'{"mean": 1.5, "stderr": 0.1}')
    assert store.load(art, _read_cell) == {"mean": 1.5, "stderr": 0.1}
    art.path.write_text('{"mean": 999, "stderr": 0.1}')  # edited by hand: valid JSON, wrong content
    assert store.load(art, _read_cell) is None
    damaged = art.path.with_name(art.path.name + ".damaged")
    assert not art.path.exists() and damaged.read_text() == '{"mean": 999, "stderr": 0.1}'
    assert f"{art.path} cannot be read back" in caplog.text and "SHA-256" in caplog.text
    art.publish(b'{"mean": 1.5, "stderr": 0.1}')  # rebuilt: its own digest replaces the old one
    assert store.load(art, _read_cell) == {"mean": 1.5, "stderr": 0.1}


def flip_a_weight(path: Path) -> None:
    """Flip the lowest bit of the first weight of a checkpoint's first tensor, inside the file: the
    archive, its spec and every weight stay valid (the value changes in its last mantissa bit)."""
    first = next(iter(read_checkpoint(path)["state_dict"].values()))
    data = bytearray(path.read_bytes())
    at = bytes(data).find(first.numpy().tobytes())
    assert at > 0
    data[at] ^= 1
    path.write_bytes(bytes(data))
    assert not torch.equal(next(iter(read_checkpoint(path)["state_dict"].values())), first)  # still reads


def test_a_flipped_byte_inside_a_policys_tensors_is_detected(tmp_path, caplog):
    store = ArtifactStore(tmp_path)
    art = store.artifact("policies", "TM", [1])
    spec = {"arch": "mlp", "in_shape": [3, 5, 5], "hidden": [8], "n_actions": 4}
    art.publish(checkpoint_bytes(build_network(spec), spec, {"task": "TM"}))
    assert store.load(art, read_checkpoint)["spec"] == spec
    flip_a_weight(art.path)
    with pytest.raises(DamagedArtifactError, match=f"its SHA-256 .* is not the .* recorded in {art.digest_path.name}"):
        art.verify()
    assert store.load(art, read_checkpoint) is None
    assert art.path.with_name(art.path.name + ".damaged").exists() and "SHA-256" in caplog.text


def test_an_artifact_from_before_digests_is_accepted_and_its_digest_recorded(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="kprc")
    store = ArtifactStore(tmp_path)
    art = store.artifact("eval", "cell", [2], suffix="json")
    art.path.parent.mkdir(parents=True)
    art.path.write_text('{"mean": 3.0}')  # written by a kprc run that recorded no digests
    assert not art.verify()  # nothing recorded: nothing to compare
    assert store.load(art, _read_cell) == {"mean": 3.0}
    assert art.verify() and "no digest" in caplog.text  # recorded on that first load
    art.path.write_text('{"mean": 4.0}')
    assert store.load(art, _read_cell) is None


def test_a_run_directory_is_held_by_one_run_at_a_time(tmp_path):
    store = ArtifactStore(tmp_path / "run")
    said: list[str] = []
    blocked = threading.Event()
    order: list[str] = []

    def waiting(sentence: str) -> None:
        said.append(sentence)
        blocked.set()

    with store.lock(waiting) as waited:
        assert waited is None and said == []

        def second() -> None:
            with store.lock(waiting) as waited:
                order.append(f"second, {waited}")

        thread = threading.Thread(target=second)
        thread.start()
        assert blocked.wait(timeout=60) and "is in use by another run" in said[0] and "waiting for it" in said[0]
        order.append("first done")  # the second is waiting for the lock meanwhile
    thread.join()
    assert order[0] == "first done" and order[1].startswith("second, waited") and len(said) == 1


def test_progress_off_a_terminal_is_one_line_per_job(capsys):
    with Progress(2, "training policies", enabled=True) as progress:
        progress.update("TM")
        progress.update("T1")
    assert capsys.readouterr().err.splitlines() == ["training policies 1/2: TM", "training policies 2/2: T1"]
    with Progress(2, "quiet", enabled=False) as progress:
        progress.update("TM")
    assert capsys.readouterr().err == ""


@pytest.mark.skipif(sys.platform == "win32", reason="a pseudo-terminal")
@pytest.mark.parametrize(("rows", "columns", "bar"), [(0, 0, False), (0, 60, False), (24, 60, True)])
def test_progress_on_a_terminal_without_a_size_is_one_line_per_job(rows, columns, bar):
    import fcntl
    import os
    import pty
    import struct
    import subprocess
    import termios

    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
    code = ("from runtime.exec.logs import Progress\n"
            "with Progress(2, 'training policies', enabled=True) as p:\n    p.update('TM'); p.update('T1')\n")
    done = subprocess.run([sys.executable, "-c", code], stderr=follower, stdout=subprocess.DEVNULL,
                          timeout=60, check=False)
    os.close(follower)
    out = b""
    with suppress(OSError):  # the follower is closed: reading past the end raises EIO on Linux
        while chunk := os.read(leader, 4096):
            out += chunk
    os.close(leader)
    text = out.decode()
    assert done.returncode == 0
    if bar:
        assert "\r" in text and "2/2" in text and "training policies 1/2: TM" not in text
    else:
        assert text.splitlines() == ["training policies 1/2: TM", "training policies 2/2: T1"]


def test_progress_shows_on_the_console_only_inside_a_run_that_asks(capsys):
    from runtime.exec.logs import console_progress

    with Progress(1, "quiet by default", enabled=None) as progress:
        progress.update("TM")
    with console_progress(True):
        with Progress(1, "inside a run", enabled=None) as progress:
            progress.update("TM")
    assert capsys.readouterr().err.splitlines() == ["inside a run 1/1: TM"]


def test_an_atomic_write_that_fails_midway_leaves_the_old_file_and_no_temporary(tmp_path):
    """`kprlang.files.write_atomic` (a resume file's writer, streaming torch.save): the old bytes stay
    until the new ones are whole; a writer that fails after writing part leaves no temporary file."""
    from kprlang.files import write_atomic

    path = tmp_path / "state.pt"
    write_atomic(path, lambda f: f.write(b"old"))

    def half(f):
        f.write(b"new, half of it")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        write_atomic(path, half)
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["state.pt"]
    write_atomic(path, lambda f: f.write(b"new"))
    assert path.read_bytes() == b"new"
