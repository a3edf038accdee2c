"""The proprioception remedy (``PolicyConfig.state_dropout`` / ``state_noise``).

A flow head fed the robot's state can fit the demos by copying it (the state echoes the
previous action) and ignore its cameras. The remedy drops or blurs the state during
training; these tests pin what it does and that a trained policy then reads its images.
"""

import pytest
import torch

from wamlab import keys
from wamlab.policy import augment_state, make_policy
from wamlab.train import TrainConfig, train


def _batch(b=64, t=None, s=5):
    shape = (b, s) if t is None else (b, t, s)
    return {keys.OBS_STATE: torch.randn(shape, generator=torch.Generator().manual_seed(3)) + 5.0,
            keys.ACTION: torch.zeros(b, 4, 2), keys.TASK: "x"}


def test_augment_state_off_is_identity():
    batch = _batch()
    assert augment_state(batch, dropout=0.0, noise=0.0) is batch


@pytest.mark.parametrize("history", [None, 3])
def test_augment_state_matches_reference(history):
    batch = _batch(t=history)
    got = augment_state(batch, dropout=0.4, noise=0.25, generator=torch.Generator().manual_seed(7))
    # reference: the same draws, one sample at a time
    g = torch.Generator().manual_seed(7)
    state = batch[keys.OBS_STATE]
    u = torch.rand(state.shape[0], generator=g)
    eps = torch.randn(state.shape, generator=g)
    want = torch.stack([(state[i] if u[i] >= 0.4 else torch.zeros_like(state[i])) for i in range(len(u))])
    want = want + 0.25 * eps
    assert torch.equal(got[keys.OBS_STATE], want)
    assert got[keys.ACTION] is batch[keys.ACTION] and got[keys.TASK] == "x"
    assert batch[keys.OBS_STATE] is state  # the input batch is not modified


def test_augment_state_dropout_rate():
    state = torch.ones(20000, 3)
    out = augment_state({keys.OBS_STATE: state}, dropout=0.3, noise=0.0,
                        generator=torch.Generator().manual_seed(0))[keys.OBS_STATE]
    rows = out.sum(dim=1)
    assert set(rows.unique().tolist()) == {0.0, 3.0}  # whole samples are dropped
    assert abs(float((rows == 0).float().mean()) - 0.3) < 0.015


def test_a_state_without_a_batch_dimension_reaches_the_input_check():
    from wamlab.errors import PolicyInputError

    batch = {**_batch(), keys.OBS_STATE: torch.tensor(1.5)}
    assert augment_state(batch, dropout=0.5, noise=0.1) is batch
    policy = make_policy("bc", state_dim=5, action_dim=2, chunk_size=4, n_action_steps=4, cameras=(),
                         state_dropout=0.5, device="cpu").train()
    with pytest.raises(PolicyInputError, match=keys.OBS_STATE):
        policy(batch)


def test_hook_runs_in_training_forward_only():
    policy = make_policy("bc", state_dim=5, action_dim=2, chunk_size=4, n_action_steps=4, cameras=(),
                         state_dropout=1.0, device="cpu")
    seen = []
    policy.register_forward_pre_hook(lambda m, args: seen.append(args[0][keys.OBS_STATE].clone()))
    batch = _batch()
    policy.train()
    policy(batch)
    assert torch.equal(seen[-1], torch.zeros_like(batch[keys.OBS_STATE]))  # dropout 1: all zero
    policy.eval()
    policy(batch)
    assert torch.equal(seen[-1], batch[keys.OBS_STATE])  # eval forward: untouched


class _CopycatData(torch.utils.data.Dataset):
    """A binary scene: the image is reddish (c = 0) or bluish (c = 1) and the chunk is
    all -1 or all +1. The state is the chunk's value itself (the 'previous action'), so a
    head can fit the data from the state alone and never look at the image."""

    def __init__(self, n=256, image=16, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.c = torch.randint(0, 2, (n,), generator=g)
        self.images = torch.rand(n, 3, image, image, generator=g) * 0.2
        self.images[self.c == 0, 0] += 0.8
        self.images[self.c == 1, 2] += 0.8
        self.value = self.c.float() * 2 - 1

    def __len__(self):
        return len(self.c)

    def __getitem__(self, i):
        v = self.value[i]
        return {keys.OBS_STATE: v.repeat(4), keys.image_key("head"): self.images[i],
                keys.ACTION: v.repeat(8, 2), keys.pad_key(keys.ACTION): torch.zeros(8, dtype=torch.bool),
                keys.TASK: "push"}


def test_trained_flow_head_reads_its_images_with_the_state_masked():
    """With the remedy, a tiny trained flow DiT's chunk still follows the image when its
    state is masked (zeros): the images carry the decision, not only the state."""
    torch.manual_seed(0)
    data = _CopycatData()
    policy = make_policy("flow_dit", state_dim=4, action_dim=2, chunk_size=8, n_action_steps=8,
                         image_size=16, vision_width=8, dim=32, n_layers=2, n_heads=2,
                         state_dropout=0.5, device="cpu")
    train(policy, data, TrainConfig(steps=150, batch_size=32, lr=1e-3, progress=False, seed=0))
    policy.eval()
    red = data.images[data.c == 0][:8]
    blue = data.images[data.c == 1][:8]
    noise = torch.randn(8, 8, 2, generator=torch.Generator().manual_seed(1))
    masked = torch.zeros(8, 4)
    out_red = policy.predict_action_chunk({keys.OBS_STATE: masked, keys.image_key("head"): red}, noise=noise)
    out_blue = policy.predict_action_chunk({keys.OBS_STATE: masked, keys.image_key("head"): blue}, noise=noise)
    assert float(out_red.mean()) < -0.5 and float(out_blue.mean()) > 0.5
