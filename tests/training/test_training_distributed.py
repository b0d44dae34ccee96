"""The check that data-parallel processes hold the same parameters, in a real two-process gloo
group on the loopback: it passes after a DDP step and names the divergence where one process's
weights were changed behind DDP's back."""

from __future__ import annotations

import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.nn.parallel import DistributedDataParallel

from perceptcore.training.loop import Distributed


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, port: int, results) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        torch.manual_seed(rank)  # different starts: DDP broadcasts rank 0's
        net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 1))
        model = DistributedDataParallel(net)
        optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
        x = torch.randn(8, 3)  # each rank its own batch
        model(x).square().mean().backward()
        optimizer.step()
        ranks = Distributed(rank, 2, rank)
        outcome = []
        ranks.check_agree(net)
        outcome.append("agree after a step")
        if rank == 1:
            with torch.no_grad():
                net[0].weight[0, 0] += 1e-6
        try:
            ranks.check_agree(net)
            outcome.append("agree after a change")
        except RuntimeError as err:
            outcome.append(str(err))
        results.put((rank, outcome))
    finally:
        dist.destroy_process_group()


def test_parameters_agree_after_a_ddp_step_and_a_divergence_is_caught():
    context = mp.get_context("spawn")
    results = context.SimpleQueue()
    mp.start_processes(_rank, args=(free_port(), results), nprocs=2, join=True, start_method="spawn")
    outcomes = dict(results.get() for _ in range(2))
    for rank in (0, 1):
        first, second = outcomes[rank]
        assert first == "agree after a step"
        assert "models differ in 1 of 21 values after training" in second, second
