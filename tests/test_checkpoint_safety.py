"""Checkpoints are data, never code: a crafted checkpoint cannot run anything, and a resumed solver
continues with exactly the state it stopped with (the learning rate included)."""

import pickle

import pytest
import torch

from cloudfit.errors import CloudfitInputError
from cloudfit.fit.checkpoint import load_checkpoint, save_checkpoint


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):  # what a crafted pickle does: call something on load
        return (open, (self.marker, "w"))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_crafted_checkpoint_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "checkpoint.pt"
    with open(path, "wb") as f:
        pickle.dump({"version": 1, "fingerprint": "x", "evil": _Payload(str(marker))}, f)
    with pytest.raises(CloudfitInputError, match="unreadable or unsafe checkpoint"):
        load_checkpoint(path, "x")
    assert not marker.exists()


def test_crafted_checkpoint_through_torch_save(tmp_path):
    marker = tmp_path / "pwned2"
    path = tmp_path / "checkpoint.pt"
    torch.save({"version": 1, "fingerprint": "x", "evil": _Payload(str(marker))}, path)
    with pytest.raises(CloudfitInputError, match="unsafe"):
        load_checkpoint(path, "x")
    assert not marker.exists()


def test_checkpoint_round_trip_plain_types(tmp_path):
    data = dict(fingerprint="abc", stage=1, iteration=3, u=torch.arange(4.0, dtype=torch.float64),
                history=[dict(loss=0.5, stage=0)], info=dict(a=[1, 2.5, None, "s"]), blob=torch.zeros(3, dtype=torch.uint8))
    save_checkpoint(tmp_path / "c.pt", data)
    back = load_checkpoint(tmp_path / "c.pt", "abc")
    assert back["history"] == data["history"] and back["info"] == data["info"]
    assert torch.equal(back["u"], data["u"])
    with pytest.raises(CloudfitInputError, match="another fit"):
        load_checkpoint(tmp_path / "c.pt", "other")


class _Quadratic:
    def loss(self, u):
        return ((u - 3.0) ** 2).sum()


class _Opts:
    lr = 0.1
    lr_decay = 0.5


def test_adam_resume_keeps_the_learning_rate(tmp_path):
    from cloudfit.fit.torch_solvers import AdamSolver

    ref = AdamSolver(_Quadratic(), torch.zeros(3, dtype=torch.float64), _Opts(), 20)
    for _ in range(4):
        ref.step()
    save_checkpoint(tmp_path / "c.pt", dict(fingerprint="f", solver=ref.state_dict()))
    state = load_checkpoint(tmp_path / "c.pt", "f")["solver"]  # through the file, as a resume does
    resumed = AdamSolver(_Quadratic(), torch.zeros(3, dtype=torch.float64), _Opts(), 20)
    resumed.load_state_dict(state)
    assert resumed.opt.param_groups[0]["lr"] == pytest.approx(ref.opt.param_groups[0]["lr"], rel=1e-15)
    for _ in range(6):
        ref.step()
        resumed.step()
    assert torch.equal(resumed.u.detach(), ref.u.detach())
