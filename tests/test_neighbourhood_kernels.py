"""The graph's Triton kernels (`neighbourhood.kernels`) against their torch references.

The kernels themselves run in Triton's CPU interpreter, in a subprocess: TRITON_INTERPRET must be set
before Triton compiles a kernel, and in this process the model's CPU training must keep using the
torch references (the interpreter runs ~20 us per edge).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import pytest
import torch
import torch.nn.functional as F

from stars_gs_ns.neighbourhood import kernels, losses

pytest.importorskip("triton")

_INTERPRETED = r"""
import json, torch, torch.nn.functional as F
from stars_gs_ns.neighbourhood import kernels, losses
from stars_gs_ns.neighbourhood.accel import KernelEdgeLosses, edge_losses_and_grads
from stars_gs_ns.neighbourhood.modulation import ModulatedStep

assert kernels.usable(torch.device("cpu"))
g = torch.Generator().manual_seed(0)
N = 300
means = torch.randn(N, 3, generator=g)
normals = F.normalize(torch.randn(N, 3, generator=g), dim=-1)
e = torch.randint(0, N - 20, (1500, 2), generator=g)  # the last 20 nodes have no edges
e = e[e[:, 0] != e[:, 1]]
adj = kernels.adjacency(e, N)
scale = torch.tensor(0.7)
out = {"edges": len(e), "block": kernels._BLOCK}
ref = losses.graph_losses_and_grads(means, normals, e, scale)
ref_sums = kernels.neighbour_sums_torch(normals, e)
for block in (kernels._BLOCK, 32):
    kernels._BLOCK = block
    got = kernels.graph_losses_and_grads(means, normals, adj, scale)
    out[f"losses_{block}"] = [float((a - b).abs().max()) for a, b in zip(got, ref)]
    out["scale_of_grads"] = [float(r.abs().max()) for r in ref[2:]]
    sums = kernels.neighbour_sums(normals, adj)
    out[f"sums_{block}"] = float((sums - ref_sums).abs().max())
    out[f"isolated_{block}"] = float(sums[-20:].abs().max())
kernels._BLOCK = out["block"]

quats = torch.randn(N, 4, generator=g)
scales = torch.randn(N, 3, generator=g)
a = KernelEdgeLosses()(means, quats, scales, adj, scale)
b = edge_losses_and_grads(means, quats, scales, e, scale)
out["model_losses"] = [float((x - y).abs().max()) for x, y in zip(a, b)]

results = []
for triton in (False, True):
    params = [torch.nn.Parameter(t.clone()) for t in (means, scales, quats)]
    opts = {n: torch.optim.Adam([p], lr=0.05) for n, p in zip(("means", "scales", "quats"), params)}
    for p in params:
        p.grad = torch.randn(p.shape, generator=torch.Generator().manual_seed(5))
    w = ModulatedStep(fused=triton).step(opts, adj if triton else e)
    results.append([w] + [p.detach() for p in params])
out["commit"] = [float((x - y).abs().max()) for x, y in zip(*results)]
out["weights_spread"] = float(results[0][0].max() - results[0][0].min())
print(json.dumps(out))
"""


def test_triton_kernels_match_torch_in_the_interpreter():
    """Both edge passes over the adjacency, with 128 and 32 nodes per program (several blocks, a
    ragged tail), equal the torch references on the edge list to float rounding; nodes without
    edges get zero sums; the model's two uses (losses from quaternions, the modulation's commit)
    match their torch forms."""
    env = dict(os.environ, TRITON_INTERPRET="1")
    run = subprocess.run([sys.executable, "-c", _INTERPRETED], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert 300 > 2 * out["block"] and 300 % out["block"] != 0
    for block in (out["block"], 32):
        l_nor, l_tan, g_means, g_normals = out[f"losses_{block}"]
        assert l_nor < 1e-6 and l_tan < 1e-5
        assert g_means < 1e-5 * out["scale_of_grads"][0] + 1e-9 and g_normals < 1e-5 * out["scale_of_grads"][1] + 1e-9
        assert out[f"sums_{block}"] < 1e-5 and out[f"isolated_{block}"] == 0.0
    assert max(out["model_losses"]) < 1e-5
    assert out["weights_spread"] > 0.1  # the commit really modulated
    assert max(out["commit"]) < 1e-5


def test_adjacency_is_the_csr_of_both_directions_and_round_trips():
    """Against a brute-force neighbour list; independent of the edges' order and orientation."""
    g = torch.Generator().manual_seed(2)
    n = 40
    e = torch.randint(0, n - 5, (120, 2), generator=g)
    e = torch.unique(torch.sort(e[e[:, 0] != e[:, 1]], dim=1).values, dim=0)
    adj = kernels.adjacency(e, n)
    assert adj.dtype == torch.int32 and adj.shape == (n + 1 + 2 * len(e),)
    offsets, nbrs = adj[: n + 1].tolist(), adj[n + 1:].tolist()
    for i in range(n):
        want = sorted([int(b) for a, b in e.tolist() if a == i] + [int(a) for a, b in e.tolist() if b == i])
        assert nbrs[offsets[i]:offsets[i + 1]] == want, i
    shuffled = e[torch.randperm(len(e), generator=g)]
    flipped = torch.where(torch.rand(len(e), 1, generator=g) < 0.5, shuffled, shuffled.flip(1))
    assert torch.equal(kernels.adjacency(flipped, n), adj)
    assert torch.equal(kernels.edges_of(adj, n), e)


def test_off_cuda_without_the_interpreter_the_torch_references_run_unchanged(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    assert not kernels.usable(torch.device("cpu"))
    g = torch.Generator().manual_seed(1)
    means, normals = torch.randn(50, 3, generator=g), F.normalize(torch.randn(50, 3, generator=g), dim=-1)
    e = torch.tensor([[0, 1], [1, 2], [3, 4], [2, 7]])
    got = kernels.graph_losses_and_grads(means, normals, e, torch.tensor(1.3))
    ref = losses.graph_losses_and_grads(means, normals, e, torch.tensor(1.3))
    assert all(torch.equal(a, b) for a, b in zip(got, ref))
    assert torch.equal(kernels.neighbour_sums(normals, e), kernels.neighbour_sums_torch(normals, e))
    adj = kernels.adjacency(e, 50)  # kernels unusable: the reference runs on the edges it holds
    ref = losses.graph_losses_and_grads(means, normals, kernels.edges_of(adj, 50), torch.tensor(1.3))
    got = kernels.graph_losses_and_grads(means, normals, adj, torch.tensor(1.3))
    assert all(torch.equal(a, b) for a, b in zip(got, ref))


def test_a_kernel_that_fails_to_build_warns_once_and_falls_back(monkeypatch):
    class Broken:
        def __getitem__(self, grid):
            raise RuntimeError("no kernel for this GPU")

    monkeypatch.setenv("TRITON_INTERPRET", "1")  # makes CPU tensors take the kernel path
    monkeypatch.setattr(kernels, "_failed", False)
    monkeypatch.setattr(kernels, "_graph_loss_kernel", Broken())
    means, normals = torch.randn(6, 3), F.normalize(torch.randn(6, 3), dim=-1)
    e = torch.tensor([[0, 1], [1, 2], [3, 5]])
    adj = kernels.adjacency(e, 6)
    ref = losses.graph_losses_and_grads(means, normals, e, torch.tensor(1.0))
    with pytest.warns(RuntimeWarning, match="accel eager"):
        got = kernels.graph_losses_and_grads(means, normals, adj, torch.tensor(1.0))
    assert all(torch.equal(a, b) for a, b in zip(got, ref))
    assert not kernels.usable(torch.device("cpu"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        kernels.graph_losses_and_grads(means, normals, adj, torch.tensor(1.0))  # no second warning
