"""The DPI-Net-style particle model: relations, invariances, gradients and training."""

import pytest
import torch

from nfd_taichi.grid import Grid
from nfd_taichi.models import DPIConfig, DPIModel, load_model


def _model(dtype=torch.float32, **config) -> DPIModel:
    torch.manual_seed(0)
    return DPIModel(Grid(), DPIConfig(**config)).to(dtype).eval()


def test_objects_out_of_reach_stay_exactly_and_shapes_hold():
    m = _model()
    # one object touching the blade at (0.5, 0), one 10 cm away from everything
    objects = torch.tensor([[[0.51, 0.0], [0.5, 0.15]]])
    x_t, x_t1 = torch.tensor([[0.5, 0.0, 0.0]]), torch.tensor([[0.515, 0.0, 0.0]])
    out = m.step_particles(objects, x_t, x_t1)
    assert out.shape == (1, 2, 2)
    assert torch.equal(out[0, 1], objects[0, 1])
    assert not torch.equal(out[0, 0], objects[0, 0])
    poses = torch.stack([x_t, x_t1, x_t1 + torch.tensor([[0.015, 0.0, 0.0]])], 1)
    assert m.rollout_particles(objects, poses).shape == (1, 2, 2, 2)
    with pytest.raises(ValueError, match="objects must be"):
        m.step_particles(objects[0], x_t, x_t1)
    with pytest.raises(ValueError, match="poses_t"):
        m.step_particles(objects, x_t[:, :2], x_t1)


def test_prediction_is_translation_invariant_and_batched_equals_looped():
    m = _model(torch.float64)
    g = torch.Generator().manual_seed(1)
    objects = torch.tensor([0.5, 0.0], dtype=torch.float64) + 0.03 * torch.randn(
        3, 20, 2, generator=g, dtype=torch.float64
    )
    x_t = torch.tensor([[0.46, 0.0, 0.3]] * 3, dtype=torch.float64)
    x_t1 = x_t + torch.tensor([0.02, 0.005, 0.05], dtype=torch.float64)
    out = m.step_particles(objects, x_t, x_t1)
    shift = torch.tensor([0.07, -0.04], dtype=torch.float64)
    pad = torch.cat([shift, torch.zeros(1, dtype=torch.float64)])
    moved = m.step_particles(objects + shift, x_t + pad, x_t1 + pad)
    assert torch.allclose(moved - shift, out, atol=1e-12)
    looped = torch.cat([m.step_particles(objects[i : i + 1], x_t[i : i + 1], x_t1[i : i + 1])
                        for i in range(3)])  # fmt: skip
    assert torch.allclose(looped, out, atol=1e-12)


def _dense_reference(m: DPIModel, objects, x_t, x_t1):
    """DPI's step written over every (receiver, sender) pair at once, each message the MLP
    of the concatenated [relation, receiver, sender], the pairs beyond the radius masked."""
    c = m.config
    b, k = objects.shape[:2]
    blade = m.blade_particles(x_t)
    motion = (m.blade_particles(x_t1) - blade) / c.scale
    n = k + blade.shape[1]
    pos = torch.cat([objects, blade], 1)
    kind = torch.zeros(b, n, 2, dtype=objects.dtype)
    kind[:, :k, 0], kind[:, k:, 1] = 1.0, 1.0
    senders = torch.cat([kind, torch.cat([torch.zeros_like(objects), motion], 1)], -1)
    offset = (pos[:, None] - objects[:, :, None]) / c.radius  # [B, K, N, 2]
    dist2 = (offset**2).sum(-1, keepdim=True)
    near = (dist2 < 1.0) & ~torch.eye(k, n, dtype=torch.bool)[None, :, :, None]
    dist = torch.sqrt(dist2.clamp_min(1e-12))
    rel = m.edge_encoder(torch.cat([offset, dist, senders[:, None].expand(b, k, n, 4)], -1))
    h = m.node_encoder(senders)
    for _ in range(c.steps):
        pair = torch.cat([rel, h[:, :k, None].expand(b, k, n, -1),
                          h[:, None].expand(b, k, n, -1)], -1)  # fmt: skip
        total = (m.message(pair) * near).sum(2)
        obj = h[:, :k] + m.update(torch.cat([h[:, :k], total], -1))
        h = torch.cat([obj, h[:, k:]], 1)
    touched = near.any(2).to(objects.dtype)
    return objects + m.decoder(h[:, :k]) * c.scale * touched


def test_the_sparse_relations_match_a_dense_reference():
    m = _model(torch.float64)
    g = torch.Generator().manual_seed(3)
    objects = torch.tensor([0.5, 0.0], dtype=torch.float64) + 0.03 * torch.randn(
        2, 25, 2, generator=g, dtype=torch.float64
    )
    x_t = torch.tensor([[0.47, 0.0, 0.2], [0.5, -0.03, 1.4]], dtype=torch.float64)
    x_t1 = x_t + torch.tensor([0.015, 0.004, 0.03], dtype=torch.float64)
    out = m.step_particles(objects, x_t, x_t1)
    assert not torch.equal(out, objects)
    assert torch.allclose(out, _dense_reference(m, objects, x_t, x_t1), atol=1e-12)


def test_gradients_wrt_the_pusher_poses_match_finite_differences():
    m = _model(torch.float64, hidden=8, steps=2)
    objects = torch.tensor([[[0.512, 0.004], [0.52, -0.012], [0.531, 0.0]]], dtype=torch.float64)
    poses = torch.tensor([[[0.5, 0.0, 0.1], [0.51, 0.002, 0.12], [0.52, 0.003, 0.1]]],
                         dtype=torch.float64, requires_grad=True)  # fmt: skip
    assert torch.autograd.gradcheck(lambda p: m.rollout_particles(objects, p), (poses,))
    # the objects' own positions too (the rollout feeds them back)
    o = objects.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: m.rollout_particles(q, poses.detach()), (o,))


def test_the_checkpointed_rollout_gives_the_unrolled_graphs_values_and_gradients_exactly():
    m = _model(hidden=8, steps=2)
    g = torch.Generator().manual_seed(5)
    objects = torch.tensor([0.5, 0.0]) + 0.02 * torch.randn(4, 12, 2, generator=g)
    start = torch.tensor([[0.47, 0.0, 0.0]]) + 0.01 * torch.randn(4, 1, 3, generator=g)
    steps = torch.linspace(0, 1, 6)[:, None] * torch.tensor([0.06, 0.01, 0.2])
    poses = (start + steps).requires_grad_(True)
    out = m.rollout_particles(objects, poses)
    (out**2).sum().backward()
    grad_poses, grad_weights = poses.grad.clone(), m.decoder[0].weight.grad.clone()
    poses.grad, m.decoder[0].weight.grad = None, None
    o, unrolled = objects, []  # every step's graph kept, as without checkpoints
    for t in range(poses.shape[1] - 1):
        o = m.step_particles(o, poses[:, t], poses[:, t + 1])
        unrolled.append(o)
    ref = torch.stack(unrolled, 1)
    (ref**2).sum().backward()
    assert not torch.equal(out, objects[:, None].expand_as(out))  # the blade moved them
    assert torch.equal(out, ref) and torch.equal(poses.grad, grad_poses)
    assert torch.equal(m.decoder[0].weight.grad, grad_weights)
    with torch.no_grad():
        assert torch.equal(m.rollout_particles(objects, poses), ref)


def test_a_batch_is_overfit_and_the_checkpoint_round_trips(tmp_path):
    from nfd_taichi.training.data import Transitions

    m = _model()
    g = torch.Generator().manual_seed(2)
    n = 8
    o_t = torch.tensor([0.5, 0.0]) + 0.02 * torch.randn(n, 10, 2, generator=g)
    x_t = torch.tensor([[0.47, 0.0, 0.0]]).repeat(n, 1)
    x_t1 = x_t + torch.tensor([0.03, 0.0, 0.0])
    o_t1 = o_t + torch.where(o_t[..., :1] < 0.5, 0.01, 0.0) * torch.tensor([1.0, 0.0])
    data = Transitions(torch.zeros(n, 1, 1), torch.zeros(n, 1, 1), x_t, x_t1, None, None, None,
                       o_t=o_t, o_t1=o_t1)  # fmt: skip
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    idx = torch.arange(n)
    first = float(m.transition_loss(data, idx))
    for _ in range(150):
        loss = m.transition_loss(data, idx)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(m.transition_loss(data, idx)) < 0.1 * first
    m.training_info = {"stride": 2}
    m.save(tmp_path / "dpi.pt")
    loaded = load_model(tmp_path / "dpi.pt")
    assert isinstance(loaded, DPIModel) and loaded.label == "DPI 64x3 r3cm stride2"
    assert torch.equal(
        loaded.step_particles(o_t, x_t, x_t1), m.eval().step_particles(o_t, x_t, x_t1)
    )


def test_flops_grow_with_the_relations_of_a_bigger_pile():
    m = _model()
    assert m.flops_per_prediction(200) > 3 * m.flops_per_prediction(50) > 0


def test_the_search_plans_through_the_particle_model_on_the_true_objects(model):
    """rs and opt through a DPI model plan whole-field uncorrected rollouts (its closed loop
    in the pybullet scene: ``test_protocol.py``); a field without object poses is refused;
    the DPI's rollouts are rendered on the observed objects."""
    import numpy as np

    from nfd_taichi.models.dpi import DPIFieldModel
    from nfd_taichi.planning import Task, config_for_model
    from nfd_taichi.policies import ModelPlanner, Observation

    dpi = _model(hidden=8, steps=1)
    dpi.training_info = dict(model.training_info)  # the shipped model's 3 cm steps
    for p in dpi.parameters():
        p.requires_grad_(False)
    for planner in ("rs", "opt"):
        cfg = config_for_model(dpi, planner=planner, samples=8, refine=4, iters=2)
        assert cfg.crop is None and not cfg.drift_correction
    field = np.zeros(dpi.grid.shape, dtype=np.float32)
    task = Task("gather", dpi.grid, [{"center": (0.55, 0.0), "half_size": (0.03, 0.03)}])
    cfg = config_for_model(dpi, planner="rs", samples=4, refine=2)
    with pytest.raises(ValueError, match="true object poses"):
        ModelPlanner(dpi).plan(Observation(field), task, cfg)
    # the field model predicts the observed objects, rendered as the camera renders them
    poses = np.array([[0.45, 0.0, 0.0], [0.5, 0.05, 0.3]])  # farther apart than the radius
    fm = DPIFieldModel(dpi).observe(field, poses, 0.007, "cubes")
    push = torch.tensor([[[0.3, 0.0, 0.0], [0.31, 0.0, 0.0]]])  # far from both: nothing moves
    out = fm.rollout(torch.from_numpy(field)[None], push)
    assert torch.allclose(out[0, 0], fm.render_objects(torch.from_numpy(poses[None, :, :2]),
                                                       torch.from_numpy(poses[None, :, 2]))[0].float())  # fmt: skip
