"""Neighbourhood losses (L_nor, L_tan, depth-normal baseline) and provisional-update modulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from stars_gs_ns.geometry.gaussians import gaussian_normals
from stars_gs_ns.neighbourhood.losses import (
    depth_normal_consistency_loss,
    depth_normals,
    graph_losses,
)
from stars_gs_ns.neighbourhood.modulation import (
    ModulatedStep,
    modulation_weights,
    neighbour_mean_normals,
    provisional_normals,
)


def knn_edges(points: torch.Tensor, k: int) -> torch.Tensor:
    """Symmetric kNN graph as unique (i < j) pairs [E, 2]; a test helper independent of graph.py."""
    pts = points.detach().cpu().numpy()
    _, idx = cKDTree(pts).query(pts, k=k + 1)
    i = np.repeat(np.arange(len(pts)), k)
    j = idx[:, 1:].reshape(-1)
    pairs = np.unique(np.sort(np.stack([i, j], axis=1), axis=1), axis=0)
    return torch.from_numpy(pairs).long()


def noisy_plane(n: int, side: float, sigma: float, tilt: float, seed: int, dtype=torch.float64):
    """n points uniform on [0, side]^2 at z ~ N(0, sigma), normals ~ +-z tilted by ~tilt rad, random signs."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=dtype) * side
    z = torch.randn(n, 1, generator=g, dtype=dtype) * sigma
    normals = torch.cat([torch.randn(n, 2, generator=g, dtype=dtype) * tilt, torch.ones(n, 1, dtype=dtype)], 1)
    signs = torch.where(torch.rand(n, 1, generator=g) < 0.5, -1.0, 1.0).to(dtype)
    return torch.cat([xy, z], 1), torch.nn.functional.normalize(normals, dim=-1) * signs


# ----------------------------------------------------------------------------- graph losses
def _l_nor(normals, edges):
    """L_nor of the reference form alone (the means do not enter it)."""
    return graph_losses(torch.zeros_like(normals), normals, edges, 1.0)[0]


def _l_tan(means, normals, edges, length_scale=None):
    return graph_losses(means, normals, edges, length_scale)[1]



def test_graph_losses_zero_on_coplanar_with_flipped_normals():
    means, _ = noisy_plane(300, 1.0, 0.0, 0.0, seed=0)
    signs = torch.where(torch.arange(300) % 3 == 0, -1.0, 1.0).double()[:, None]
    normals = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(300, 3) * signs
    edges = knn_edges(means, 8)
    assert (normals[edges[:, 0], 2] * normals[edges[:, 1], 2] < 0).any()  # flipped pairs exist
    assert _l_nor(normals, edges).item() <= 1e-10
    assert _l_tan(means, normals, edges).item() <= 1e-10

    # Same configuration from quaternions: a 180 deg turn about x flips the shortest axis to -z.
    quats = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).repeat(300, 1)
    quats[::2] = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    scales = torch.tensor([0.0, -0.5, -4.0], dtype=torch.float64).repeat(300, 1)
    n_q = gaussian_normals(quats, scales)
    assert _l_nor(n_q, edges).item() <= 1e-10
    assert _l_tan(means, n_q, edges).item() <= 1e-10

    lifted = means.clone()
    lifted[7, 2] = 0.05  # one Gaussian out of the plane
    assert _l_tan(lifted, normals, edges).item() > 1e-6
    tilted = normals.clone()
    tilted[7] = torch.tensor([math.sin(0.2), 0.0, math.cos(0.2)], dtype=torch.float64)
    assert _l_nor(tilted, edges).item() > 1e-6
    assert _l_tan(means, tilted, edges).item() > 1e-6


def test_graph_losses_gradcheck():
    g = torch.Generator().manual_seed(1)
    means = torch.randn(7, 3, generator=g, dtype=torch.float64, requires_grad=True)
    normals = torch.randn(7, 3, generator=g, dtype=torch.float64, requires_grad=True)
    edges = torch.tensor([[0, 1], [0, 2], [1, 2], [1, 3], [2, 4], [3, 5], [4, 6], [5, 6]])
    assert torch.autograd.gradcheck(lambda n: _l_nor(n, edges), (normals,))
    assert torch.autograd.gradcheck(lambda m, n: _l_tan(m, n, edges, length_scale=0.7), (means, normals))
    # Default (median) scale is detached from the means; in the normals it is exact.
    assert torch.autograd.gradcheck(lambda n: _l_tan(means.detach(), n, edges), (normals,))


def test_tangent_gradient_pulls_lifted_gaussian_into_plane():
    means, _ = noisy_plane(200, 1.0, 0.0, 0.0, seed=2)
    normals = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).repeat(200, 1)
    normals[1::2] *= -1
    lifted = 5
    means[lifted, 2] = 0.03
    edges = knn_edges(means, 8)
    means.requires_grad_(True)
    loss = _l_tan(means, normals, edges)
    (grad,) = torch.autograd.grad(loss, means)
    # Normals are +-z, so the only force is along z, and it pushes the lifted Gaussian down.
    assert grad[:, :2].abs().max().item() == 0.0
    assert grad[lifted, 2].item() > 0
    with torch.no_grad():
        stepped = means - 0.1 * 0.03 / grad[lifted, 2] * grad
    assert 0 < stepped[lifted, 2].item() < 0.03
    assert _l_tan(stepped, normals, edges).item() < loss.item()


def test_loss_is_independent_of_edge_count_and_unit():
    # Same density, same noise, 10x the area: 10x the edges, statistically identical geometry.
    small = noisy_plane(1_000, 1.0, 0.005, 0.05, seed=3)
    large = noisy_plane(10_000, math.sqrt(10.0), 0.005, 0.05, seed=4)
    e_small, e_large = knn_edges(small[0], 8), knn_edges(large[0], 8)
    assert len(e_large) > 9 * len(e_small)
    nor = [_l_nor(n, e).item() for (_, n), e in ((small, e_small), (large, e_large))]
    tan = [_l_tan(m, n, e).item() for (m, n), e in ((small, e_small), (large, e_large))]
    assert nor[0] > 0 and tan[0] > 0
    assert abs(nor[1] / nor[0] - 1) < 0.2
    assert abs(tan[1] / tan[0] - 1) < 0.2
    # A sum would have grown with the edges (that is what the mean avoids).
    assert nor[1] * len(e_large) > 8 * nor[0] * len(e_small)
    # Scale-free: the same scene in millimetres instead of metres.
    m, n = small
    assert _l_tan(1000 * m, n, e_small).item() == pytest.approx(tan[0], rel=1e-9)


def test_empty_graph_gives_zero_with_gradient():
    means = torch.randn(4, 3, requires_grad=True)
    normals = torch.randn(4, 3, requires_grad=True)
    edges = torch.zeros(0, 2, dtype=torch.long)
    loss = _l_nor(normals, edges) + _l_tan(means, normals, edges)
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(normals.grad, torch.zeros_like(normals))


# ----------------------------------------------------------------------------- depth-normal baseline


def plane_depth(H: int, W: int, normal: torch.Tensor, offset: float, K: torch.Tensor) -> torch.Tensor:
    """z-depth [H, W, 1] of the plane {X : normal . X = offset} seen by a pinhole camera K at the origin."""
    u = torch.arange(W, dtype=torch.float64) + 0.5
    v = torch.arange(H, dtype=torch.float64) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    rays = torch.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], torch.ones_like(uu)], -1)
    return (offset / (rays @ normal))[..., None]


def test_depth_normal_consistency_on_plane():
    H, W = 24, 32
    K = torch.tensor([[40.0, 0, 16.0], [0, 40.0, 12.0], [0, 0, 1]], dtype=torch.float64)
    normal = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64), dim=0)
    depth = plane_depth(H, W, normal, -3.0, K)  # the plane faces the camera, ~3 units away
    assert (depth > 0).all()
    true = normal.expand(H, W, 3).clone()
    assert depth_normal_consistency_loss(depth, true, K).item() < 1e-10
    assert depth_normal_consistency_loss(depth, -true, K).item() < 1e-10  # sign-invariant
    assert torch.allclose(depth_normals(depth, K), normal.expand(H - 2, W - 2, 3), atol=1e-9)

    wrong = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(H, W, 3)
    assert depth_normal_consistency_loss(depth, wrong, K).item() > 0.5

    # Alpha masks out the wrong half; gradients reach the depth.
    mixed = true.clone()
    mixed[:, W // 2 :] = wrong[:, W // 2 :]
    alpha = torch.ones(H, W, 1, dtype=torch.float64)
    alpha[:, W // 2 - 1 :] = 0.0
    d = depth.clone().requires_grad_(True)
    loss = depth_normal_consistency_loss(d, mixed, K, alpha)
    assert loss.item() < 1e-10
    depth_normal_consistency_loss(d, wrong, K).backward()
    assert d.grad.abs().sum().item() > 0


# ----------------------------------------------------------------------------- modulation


def test_neighbour_mean_normals_and_weights():
    normals = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [0, 0.1, 1.0], [1.0, 0, 0]])
    edges = torch.tensor([[0, 1], [0, 2], [1, 2]])  # node 3 is isolated
    n_bar = neighbour_mean_normals(normals, edges)
    # Node 1 (-z) sees +z neighbours flipped to -z; node 3 keeps its own normal.
    assert n_bar[1, 2].item() < -0.99 and torch.allclose(n_bar[3], normals[3])
    assert torch.allclose(n_bar.norm(dim=-1), torch.ones(4))
    w = modulation_weights(normals, n_bar)
    assert torch.allclose(w[3], torch.tensor(1.0)) and (w <= 1).all() and (w >= math.exp(-math.sqrt(2)) - 1e-6).all()
    # Opposite sign is the same plane; a 90 deg turn is the strongest damping.
    z = torch.tensor([[0, 0, 1.0]])
    assert modulation_weights(-z, z).item() == 1.0
    assert modulation_weights(torch.tensor([[1.0, 0, 0]]), z).item() == pytest.approx(math.exp(-math.sqrt(2)))


def _scene(dtype=torch.float64):
    """Four flat Gaussians with normal +z around two test Gaussians: A (normal +z) and B (tilted 60 deg).

    Returns params name -> [N, ...] and the graph: A and B both connect to all four neighbours.
    """
    n = 6
    means = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0], [0.5, 0.5, 0.0]], dtype=dtype)
    scales = torch.tensor([0.0, -0.3, -4.0], dtype=dtype).repeat(n, 1)
    quats = torch.tensor([1.0, 0, 0, 0], dtype=dtype).repeat(n, 1)
    half = math.radians(60) / 2
    quats[5] = torch.tensor([math.cos(half), math.sin(half), 0, 0], dtype=dtype)  # turn about x
    opacities = torch.zeros(n, 1, dtype=dtype)
    edges = torch.tensor([[i, j] for j in (4, 5) for i in range(4)])
    return {"means": means, "scales": scales, "quats": quats, "opacities": opacities}, edges


def _optimizers(params):
    """splatfacto layout: one Adam per group, each holding one tensor (nerfstudio's eps=1e-15)."""
    lrs = {"means": 1e-2, "scales": 5e-3, "quats": 1e-3, "opacities": 5e-2}
    tensors = {k: torch.nn.Parameter(v.clone()) for k, v in params.items()}
    return tensors, {k: torch.optim.Adam([t], lr=lrs[k], eps=1e-15) for k, t in tensors.items()}


def _set_grads(tensors, grads, row_scale=None):
    for k, t in tensors.items():
        g = grads[k].clone()
        if row_scale is not None and k in ("means", "scales", "quats"):
            g = g * row_scale.to(g.dtype).view(-1, *([1] * (g.dim() - 1)))
        t.grad = g


def _grads(params, seed=5, geometric_rows=(4, 5)):
    """Identical random gradient rows for A and B; zero for the neighbours (Adam then leaves them put)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, v in params.items():
        grad = torch.zeros_like(v)
        row = torch.randn(v.shape[1:], generator=g, dtype=v.dtype)
        for r in geometric_rows:
            grad[r] = row
        out[k] = grad
    return out


def test_modulated_adam_scales_update_not_gradient():
    params, edges = _scene()
    grads = _grads(params)
    steps = 3

    plain_t, plain_o = _optimizers(params)
    mod_t, mod_o = _optimizers(params)
    gscaled_t, gscaled_o = _optimizers(params)
    modulator = ModulatedStep()
    w_first = None

    for _ in range(steps):
        before_plain = {k: v.detach().clone() for k, v in plain_t.items()}
        before_mod = {k: v.detach().clone() for k, v in mod_t.items()}
        _set_grads(plain_t, grads)
        for o in plain_o.values():
            o.step()
        _set_grads(mod_t, grads)
        w = modulator.step(mod_o, edges)

        # The weights are those of the provisional normals of an unmodulated step from the same state.
        dq = plain_t["quats"].detach() - before_plain["quats"]
        ds = plain_t["scales"].detach() - before_plain["scales"]
        n_hat = provisional_normals(before_mod["quats"], before_mod["scales"], dq, ds)
        assert torch.allclose(w, modulation_weights(n_hat, neighbour_mean_normals(n_hat, edges)), rtol=1e-6)
        assert w[4].item() > 0.99 and w[5].item() < 0.5  # A agrees, B disagrees

        for k in ("means", "scales", "quats"):
            d_plain = plain_t[k].detach() - before_plain[k]
            d_mod = mod_t[k].detach() - before_mod[k]
            # Identical gradients give A and B identical Adam steps ...
            assert torch.allclose(d_plain[4], d_plain[5], rtol=1e-12, atol=0)
            # ... the committed displacement is that step times w_i, so B / A = w_B / w_A exactly.
            assert torch.allclose(d_mod, w[:, None] * d_plain, rtol=1e-9, atol=1e-18)
            ratio = d_mod[5].norm() / d_mod[4].norm()
            assert ratio.item() == pytest.approx((w[5] / w[4]).item(), rel=1e-9)
            assert ratio.item() < 0.5
        # Non-geometric groups step as usual.
        assert torch.equal(mod_t["opacities"], plain_t["opacities"])

        # Scaling the *gradient* by w instead (held constant, as a per-Gaussian weight): Adam
        # normalizes it away and the step is that of plain Adam, not w times it.
        w_first = w.clone() if w_first is None else w_first
        before_g = {k: v.detach().clone() for k, v in gscaled_t.items()}
        _set_grads(gscaled_t, grads, row_scale=w_first)
        for o in gscaled_o.values():
            o.step()
        for k in ("means", "scales", "quats"):
            d_g = gscaled_t[k].detach() - before_g[k]
            d_plain = plain_t[k].detach() - before_plain[k]
            assert torch.allclose(d_g, d_plain, rtol=1e-9, atol=1e-18)
            assert not torch.allclose(d_g[5], w_first[5] * d_plain[5], rtol=1e-3)

    # Adam's state advanced exactly as without modulation.
    for k in plain_o:
        s_plain = plain_o[k].state[plain_t[k]]
        s_mod = mod_o[k].state[mod_t[k]]
        assert torch.equal(s_plain["step"], s_mod["step"]) and s_mod["step"].item() == steps
        assert torch.equal(s_plain["exp_avg"], s_mod["exp_avg"])
        assert torch.equal(s_plain["exp_avg_sq"], s_mod["exp_avg_sq"])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_disabled_or_unit_weights_are_bit_identical(dtype):
    params, edges = _scene(dtype)
    grads = _grads(params)

    plain_t, plain_o = _optimizers(params)
    off_t, off_o = _optimizers(params)
    nograph_t, nograph_o = _optimizers(params)
    for _ in range(2):
        for t, o in ((plain_t, plain_o), (off_t, off_o), (nograph_t, nograph_o)):
            _set_grads(t, grads)
        for o in plain_o.values():
            o.step()
        assert ModulatedStep(enabled=False).step(off_o, edges) is None
        assert ModulatedStep().step(nograph_o, None) is None
    for k in plain_t:
        assert torch.equal(off_t[k], plain_t[k]) and torch.equal(nograph_t[k], plain_t[k])

    # w == 1 everywhere (flat Gaussians that only translate): the commit must not perturb a bit.
    flat = {k: v.clone() for k, v in params.items()}
    flat["quats"][5] = flat["quats"][0]
    only_means = {k: (v if k == "means" else torch.zeros_like(v)) for k, v in _grads(flat).items()}
    plain_t, plain_o = _optimizers(flat)
    mod_t, mod_o = _optimizers(flat)
    _set_grads(plain_t, only_means)
    _set_grads(mod_t, only_means)
    for o in plain_o.values():
        o.step()
    w = ModulatedStep().step(mod_o, edges)
    assert torch.equal(w, torch.ones_like(w))
    assert not torch.equal(mod_t["means"], flat["means"])
    for k in plain_t:
        assert torch.equal(mod_t[k], plain_t[k])


def _hooked_reference(modulator, optimizers, edges):
    """The modulation as optimizer step hooks ran it before the step called it explicitly: each
    geometric tensor snapshotted just before its own optimizer steps, the commit after the last."""
    snap, handles = {}, []

    def pre(name):
        return lambda opt, args, kwargs: snap.__setitem__(name, opt.param_groups[0]["params"][0].detach().clone())

    def post(name):
        def hook(opt, args, kwargs):
            if len(snap) == 3 and name == modulator.quats:
                modulator.commit(optimizers, dict(snap), edges)
                snap.clear()
        return hook

    for name in modulator.names:
        handles += [optimizers[name].register_step_pre_hook(pre(name)),
                    optimizers[name].register_step_post_hook(post(name))]
    return handles


def test_explicit_step_equals_the_step_hooks_it_replaced_and_commits_once_a_step():
    """`ModulatedStep.step(optimizers, edges, step_fn)` around the optimizers' step gives, bit for
    bit, what the step hooks gave, commits exactly once per step, and leaves no hook behind."""
    params, edges = _scene()
    grads = _grads(params)
    explicit_t, explicit_o = _optimizers(params)
    hooked_t, hooked_o = _optimizers(params)
    reference = ModulatedStep()
    handles = _hooked_reference(reference, hooked_o, edges)
    explicit = ModulatedStep()
    commits = []
    real_commit = explicit.commit
    explicit.commit = lambda *a: commits.append(1) or real_commit(*a)
    for step in range(3):
        _set_grads(explicit_t, grads)
        w = explicit.step(explicit_o, edges, lambda: [o.step() for o in explicit_o.values()])
        _set_grads(hooked_t, grads)
        for o in hooked_o.values():  # how nerfstudio's Optimizers steps them
            o.step()
        assert len(commits) == step + 1 and w is explicit.last_weights and (w < 0.99).any()
        assert torch.equal(explicit.last_weights, reference.last_weights)
    for k in explicit_t:
        assert torch.equal(hooked_t[k], explicit_t[k]), k
    for h in handles:
        h.remove()
    assert all(not o._optimizer_step_pre_hooks and not o._optimizer_step_post_hooks for o in explicit_o.values())


def test_a_geometric_tensor_without_gradient_leaves_the_step_unmodulated():
    """nerfstudio skips an optimizer whose tensor has no gradient; with no provisional update of it
    there is nothing to scale, so the step is the plain one."""
    params, edges = _scene()
    grads = _grads(params)
    plain_t, plain_o = _optimizers(params)
    mod_t, mod_o = _optimizers(params)
    for t in (plain_t, mod_t):
        _set_grads(t, grads)
        t["quats"].grad = None
    for o in plain_o.values():
        o.step()
    assert ModulatedStep().step(mod_o, edges) is None
    for k in plain_t:
        assert torch.equal(mod_t[k], plain_t[k]), k


def test_persistent_snapshot_buffers_train_like_fresh_copies():
    """The fused commit keeps the snapshots in buffers reused across steps (a CUDA graph replays fixed
    addresses): the result must be bit-identical to fresh copies, the buffers must be reused while
    the shape stays, and a new row count must get a new buffer."""
    params, edges = _scene()
    grads = _grads(params)
    fresh_t, fresh_o = _optimizers(params)
    kept_t, kept_o = _optimizers(params)
    fresh, kept = ModulatedStep(), ModulatedStep(fused=True)
    seen = []
    for _ in range(3):
        for t, o, m in ((fresh_t, fresh_o, fresh), (kept_t, kept_o, kept)):
            _set_grads(t, grads)
            m.step(o, edges)
        seen.append({k: v.data_ptr() for k, v in kept._buffers.items()})
    assert seen[0] == seen[2] and set(seen[0]) == {"means", "scales", "quats"}
    for k in fresh_t:
        assert torch.equal(kept_t[k], fresh_t[k])
    # a snapshot of another row count gets a new buffer of that shape
    assert kept._copy("means", torch.zeros(7, 3)).shape == (7, 3) and kept._buffers["means"].shape == (7, 3)


def test_graph_replay_calls_the_function_off_cuda():
    from stars_gs_ns.neighbourhood.accel import GraphReplay

    calls = []
    replay = GraphReplay(lambda x: calls.append(1) or 2 * x)
    x = torch.arange(4.0)
    assert torch.equal(replay(x), 2 * x) and torch.equal(replay(x), 2 * x)
    assert len(calls) == 2 and replay.captures == 0 and not replay.failed


def test_reference_graph_losses_equal_a_loop_over_the_edges():
    """graph_losses against the definitions written edge by edge (median length, sign flip)."""
    g = torch.Generator().manual_seed(3)
    means = torch.randn(60, 3, generator=g, dtype=torch.float64)
    normals = torch.randn(60, 3, generator=g, dtype=torch.float64)
    edges = torch.randint(0, 60, (200, 2), generator=g)
    edges = edges[edges[:, 0] != edges[:, 1]]
    nor, tan, lengths = [], [], []
    for i, j in edges.tolist():
        ni, nj = normals[i] / normals[i].norm(), normals[j] / normals[j].norm()
        s = 1.0 if float(ni @ nj) >= 0 else -1.0
        nor.append(1.0 - abs(float(ni @ nj)))
        tan.append(float((means[j] - means[i]) @ (0.5 * (ni + s * nj))) ** 2)
        lengths.append(float((means[j] - means[i]).norm()))
    median = float(torch.tensor(lengths, dtype=torch.float64).median())
    l_nor, l_tan = graph_losses(means, normals, edges)
    assert float(l_nor) == pytest.approx(np.mean(nor), rel=1e-12)
    assert float(l_tan) == pytest.approx(np.mean(tan) / median**2, rel=1e-10)
    assert float(graph_losses(means, normals, edges, 1.0)[1]) == pytest.approx(np.mean(tan), rel=1e-10)
    empty = graph_losses(means.requires_grad_(), normals, edges[:0])
    assert float(empty[0]) == 0.0 and float(empty[1]) == 0.0 and empty[0].requires_grad

def _edge_loss_inputs():
    """means [80, 3], quats [80, 4] (both requiring grad), log scales [80, 3], kNN edges, length scale."""
    from stars_gs_ns.neighbourhood.losses import median_edge_length

    g = torch.Generator().manual_seed(5)
    means = torch.randn(80, 3, generator=g, requires_grad=True)
    quats = torch.randn(80, 4, generator=g, requires_grad=True)
    log_scales = torch.randn(80, 3, generator=g)
    edges = knn_edges(means, 6)
    return means, quats, log_scales, edges, median_edge_length(means.detach(), edges)


def _autograd_reference(means, quats, log_scales, edges, scale):
    """(L_nor, L_tan, d/d means, d/d quats of L_nor + L_tan) by autograd through the Gaussians' normals."""
    from stars_gs_ns.neighbourhood.losses import graph_losses

    l_nor, l_tan = graph_losses(means, gaussian_normals(quats, log_scales), edges, scale)
    return (l_nor, l_tan) + torch.autograd.grad(l_nor + l_tan, (means, quats))


def _detached(means, quats, log_scales, edges, scale):
    return means.detach(), quats.detach(), log_scales, edges, scale


def test_graph_losses_and_grads_match_autograd():
    """The analytic gradients (with respect to the normals, then through the quaternion) against
    autograd, in float64 so that only real differences show."""
    from stars_gs_ns.neighbourhood.losses import graph_losses, graph_losses_and_grads

    g = torch.Generator().manual_seed(11)
    means = torch.randn(60, 3, generator=g, dtype=torch.float64, requires_grad=True)
    normals = F.normalize(torch.randn(60, 3, generator=g, dtype=torch.float64), dim=-1).requires_grad_()
    edges = knn_edges(means.detach(), 5)
    scale = torch.tensor(0.8, dtype=torch.float64)
    l_nor, l_tan = graph_losses(means, normals, edges, scale)
    g_means, g_normals = torch.autograd.grad(l_nor + l_tan, (means, normals))
    a_nor, a_tan, a_means, a_normals = graph_losses_and_grads(means.detach(), normals.detach(), edges, scale)
    assert torch.allclose(a_nor, l_nor) and torch.allclose(a_tan, l_tan)
    assert torch.allclose(a_means, g_means, atol=1e-12) and g_means.abs().sum() > 0
    # graph_losses renormalizes, so autograd's gradient is the tangential part of the analytic one
    n = normals.detach()
    tangential = a_normals - n * (a_normals * n).sum(-1, keepdim=True)
    assert torch.allclose(tangential, g_normals, atol=1e-12) and g_normals.abs().sum() > 0


def test_gaussian_normals_vjp_matches_autograd():
    from stars_gs_ns.geometry.gaussians import gaussian_normals_vjp

    g = torch.Generator().manual_seed(12)
    quats = (3 * torch.randn(50, 4, generator=g, dtype=torch.float64)).requires_grad_()  # unnormalized
    scales = torch.randn(50, 3, generator=g, dtype=torch.float64)
    upstream = torch.randn(50, 3, generator=g, dtype=torch.float64)
    (want,) = torch.autograd.grad((gaussian_normals(quats, scales) * upstream).sum(), quats)
    got = gaussian_normals_vjp(quats.detach(), scales, upstream)
    assert torch.allclose(got, want, atol=1e-12) and want.abs().sum() > 0


def test_compiled_edge_losses_are_the_losses_of_the_gaussians_normals():
    from stars_gs_ns.neighbourhood.accel import CompiledOnCuda, edge_losses_and_grads

    inputs = _edge_loss_inputs()
    # log scales in, as the model stores them: only their order picks the normal axis
    ref = _autograd_reference(*inputs)
    compiled = CompiledOnCuda(edge_losses_and_grads, devices=("cpu",))  # compile on CPU, as on CUDA in training
    got = compiled(*_detached(*inputs))
    assert compiled._compiled is not None and not compiled.failed
    for a, b in zip(got, ref):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6) and b.abs().sum() > 0


def test_compiled_on_cuda_calls_the_eager_function_off_cuda():
    from stars_gs_ns.neighbourhood.accel import CompiledOnCuda, edge_losses_and_grads

    inputs = _detached(*_edge_loss_inputs())
    wrapped = CompiledOnCuda(edge_losses_and_grads)
    for a, b in zip(wrapped(*inputs), edge_losses_and_grads(*inputs)):
        assert torch.equal(a, b)
    assert wrapped._compiled is None  # nothing is compiled off CUDA


def test_compiled_on_cuda_falls_back_when_compilation_fails(monkeypatch):
    """Inductor compiles at the first call: an error there warns once and the eager result is returned."""
    import warnings

    from stars_gs_ns.neighbourhood import accel as compiled_mod

    def fake_compile(fn, dynamic=True):
        def broken(*args):
            raise RuntimeError("inductor: no working C++ compiler")
        return broken

    monkeypatch.setattr(compiled_mod.torch, "compile", fake_compile)
    inputs = _detached(*_edge_loss_inputs())
    wrapped = compiled_mod.CompiledOnCuda(compiled_mod.edge_losses_and_grads, devices=("cpu",))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = wrapped(*inputs)
        again = wrapped(*inputs)
    ref = compiled_mod.edge_losses_and_grads(*inputs)
    assert wrapped.failed and sum("no working C++ compiler" in str(w.message) for w in caught) == 1
    for a, b, c in zip(got, again, ref):
        assert torch.equal(a, c) and torch.equal(b, c)
