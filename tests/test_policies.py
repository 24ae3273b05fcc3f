"""Network specs and checkpoints: round trip with weights_only, clear errors naming the file."""

import pytest
import torch

from runtime.policy.checkpoint import CheckpointError, build_network, load_checkpoint, save_checkpoint

SPECS = [
    {"arch": "mlp", "in_shape": [13, 7, 7], "hidden": [16], "n_actions": 4},
    {"arch": "grid_cnn", "in_shape": [13, 7, 7], "channels": [4, 4], "hidden": [8], "n_actions": 4},
    {"arch": "nature_cnn", "in_shape": [4, 84, 84], "n_actions": 6},
]


@pytest.mark.parametrize("spec", SPECS, ids=[s["arch"] for s in SPECS])
def test_round_trip(tmp_path, spec):
    net = build_network(spec)
    x = torch.rand(2, *spec["in_shape"])
    save_checkpoint(tmp_path / "p.pt", net, spec, {"task": "T1"})
    loaded, spec2, meta = load_checkpoint(tmp_path / "p.pt")
    assert spec2 == spec and meta == {"task": "T1"}
    assert torch.equal(loaded(x), net(x)) and loaded(x).shape == (2, spec["n_actions"])


def test_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="missing.pt does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="junk.pt cannot be read"):
        load_checkpoint(tmp_path / "junk.pt")
    spec = SPECS[0]
    torch.save({"spec": {**spec, "hidden": [32]}, "state_dict": build_network(spec).state_dict()}, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="bad.pt does not fit its network spec"):
        load_checkpoint(tmp_path / "bad.pt")


def test_pickled_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"spec": SPECS[0], "state_dict": {}, "meta": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="evil.pt holds more than tensors and plain data") as e:
        load_checkpoint(tmp_path / "evil.pt")
    assert "weights_only=False" not in str(e.value)  # torch's advice to load code is never passed on
