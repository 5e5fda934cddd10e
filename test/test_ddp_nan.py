"""DDP (gloo, 2 CPU processes): a non-finite batch on one rank makes both ranks skip that update — the
NaN counter of each rises by one, the weights stay those before the step and identical across ranks —
and the step after it trains again on both."""
from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

pytestmark = pytest.mark.timeout(120)

# rank NAN_RANK's loss at each poisoned step: NaN through the graph (NaN gradients, which DDP's gradient
# all-reduce spreads to every rank), or a NaN added as a constant (finite gradients: only the rank's own
# finite check sees it, so the ranks agree only through the all-reduced decision)
NAN_RANK, POISON, STEPS = 1, {2: "graph", 3: "constant"}, 5
H, W = 48, 64


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _homography_dataset(root: Path, n: int = 4) -> Path:
    from icdc_ros.correspondence.dataset import write_frame, write_pair
    from icdc_ros.features.dataset import identity_matches

    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
    for k in range(n):
        name = f"A/cam0/{k}"
        img = rng.integers(0, 256, (H // 4, W // 4, 3), dtype=np.uint8).repeat(4, 0).repeat(4, 1)
        write_frame(root, name, img, K, np.eye(4))
        write_pair(root, name, name, identity_matches(H, W, 4), intra=True, source="homography")
    return root


def _weights(trainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in trainer.net.state_dict().items()}


def _rank(rank: int, world: int, port: int, data: str, out: str) -> None:
    """One DDP rank: STEPS train steps; at the POISON steps rank NAN_RANK's loss is NaN."""
    import os

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from icdc_ros.features.dataset import CorrespondenceDataset
    from icdc_ros.features.train import TrainConfig, Trainer

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    cfg = TrainConfig(extractor="silk", silk_width=0.25, crop=32, batch=1, steps=STEPS, held_out_fraction=0.0,
                      device="cpu", precision="fp32")
    tr = Trainer(cfg, Path(out) / "ckpt", CorrespondenceDataset([data]))
    forward = tr._forward_loss

    def poisoned(model, pairs, gen):
        loss, parts = forward(model, pairs, gen)
        how = POISON.get(tr.step) if rank == NAN_RANK else None
        if how == "graph":
            loss = loss * float("nan")
        elif how == "constant":
            loss = loss + torch.tensor(float("nan"))
        return loss, parts

    tr._forward_loss = poisoned
    record = {"params": [n for n, _ in tr.net.named_parameters()], "weights": [_weights(tr)],
              "nan": [tr.counters["batches_non_finite"]], "result": []}
    for step in range(1, STEPS + 1):
        res = tr.train_step(tr.sample_batch(step))
        record["weights"].append(_weights(tr))
        record["nan"].append(tr.counters["batches_non_finite"])
        record["result"].append(res is not None)
    torch.save(record, Path(out) / f"rank{rank}.pt")
    dist.destroy_process_group()


def test_nan_on_one_rank_skips_the_step_on_both(tmp_path):
    data = _homography_dataset(tmp_path / "data")
    ctx = mp.spawn(_rank, args=(2, _free_port(), str(data), str(tmp_path)), nprocs=2, join=False)
    deadline = time.monotonic() + 90
    try:
        while not ctx.join(timeout=1):
            assert time.monotonic() < deadline, "DDP ranks did not finish in 90 s"
    finally:
        for p in ctx.processes:
            if p.is_alive():
                p.kill()
    recs = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]
    for rec in recs:
        # the counter rises by one at each poisoned step, on the clean rank too
        assert rec["nan"] == [sum(p <= s for p in POISON) for s in range(STEPS + 1)]
        assert rec["result"] == [s not in POISON for s in range(1, STEPS + 1)]
        for s in range(1, STEPS + 1):
            before, after = rec["weights"][s - 1], rec["weights"][s]  # parameters and BN buffers
            changed = [k for k in before if not torch.equal(before[k], after[k])]
            if s in POISON:
                assert changed == [], s  # the update was skipped
            else:
                assert changed, s  # a clean step trains
    # the ranks' parameters agree after every step (BN running statistics are each rank's own until a
    # checkpoint broadcasts rank 0's)
    for w0, w1 in zip(recs[0]["weights"], recs[1]["weights"]):
        assert [k for k in recs[0]["params"] if not torch.equal(w0[k], w1[k])] == []
