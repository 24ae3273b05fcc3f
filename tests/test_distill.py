"""Policy distillation: the student learns the teacher's argmax from its softened Q-values."""

import torch

from runtime.learn.distill import DistillConfig, distill
from runtime.policy.checkpoint import build_network

SPEC = {"arch": "mlp", "in_shape": [3, 4, 4], "hidden": [32], "n_actions": 4}


def test_student_matches_teacher_and_is_deterministic():
    torch.manual_seed(0)
    teacher = build_network(SPEC).eval()
    obs = torch.rand(512, 3, 4, 4)
    config = DistillConfig(epochs=40, batch_size=64, lr=3e-3, seed=1)
    student, info = distill(teacher, SPEC, obs, config)
    assert info["accuracy"] > 0.9, info
    again, _ = distill(teacher, SPEC, obs, config)
    assert all(torch.equal(a, b) for a, b in zip(student.state_dict().values(), again.state_dict().values()))
    with torch.no_grad():
        fresh = torch.rand(256, 3, 4, 4)
        assert (student(fresh).argmax(1) == teacher(fresh).argmax(1)).float().mean() > 0.75
