"""Tests for the shared policy layer (wamlab.models.common) and Policy.device."""

import torch
from torch import nn

from wamlab.models.common import current_frame, obs_history, task_list
from wamlab.policy import Policy, PolicyConfig


def test_current_frame_is_the_last_frame_of_a_history_or_the_frame_itself():
    window = torch.arange(12.0).view(2, 3, 2)  # [B, T, S]
    assert torch.equal(current_frame(window, 1), window[:, -1])
    assert torch.equal(current_frame(window[:, 0], 1), window[:, 0])
    assert torch.equal(current_frame(window, 1), obs_history(window, 1, 1)[:, -1])
    images = torch.rand(2, 4, 3, 8, 8)
    assert torch.equal(current_frame(images, 3), images[:, -1])


def test_task_list_repeats_one_instruction_and_keeps_a_list():
    assert task_list("pick", 3) == ["pick"] * 3
    assert task_list(("a", "b"), 2) == ["a", "b"]


class _Bare(Policy):
    def __init__(self, with_buffer: bool = False) -> None:
        super().__init__(PolicyConfig())
        if with_buffer:
            self.register_buffer("stats", torch.zeros(2, device="meta"))


def test_policy_device_is_its_first_parameter_or_buffer_else_the_cpu():
    assert _Bare().device == torch.device("cpu")
    assert _Bare(with_buffer=True).device.type == "meta"
    policy = _Bare()
    policy.head = nn.Linear(2, 2, device="meta")
    assert policy.device.type == "meta"
