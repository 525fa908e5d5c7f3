"""The nco trainer: labels through the runner's job store (resuming after kill -9), and a tiny
training run that writes loadable, resumable checkpoints."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from ckboo.nco.checkpoint import load_nco
from ckboo.training import train_nco
from ckboo.training.nco_labels import generate_labels, read_labels
from ckboo.training.train_nco import Args, train

SCRIPT = ("import sys; from pathlib import Path; from ckboo.training.nco_labels import generate_labels; "
          "generate_labels(Path(sys.argv[1]), 6, stall=5, chunk=1, progress=False)")


def test_label_generation_resumes_after_kill_9(tmp_path):
    ref = generate_labels(tmp_path / "ref", 6, stall=5, chunk=1, progress=False)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(out)], start_new_session=True)
    jobs = out / "jobs"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(jobs.glob("*.json")) if jobs.exists() else []) < 2:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(jobs.glob("*.json")))
    assert 2 <= done_before < 6, "the kill came too late to test a resume"
    again = generate_labels(out, 6, stall=5, chunk=1, progress=False)
    assert again == ref
    assert read_labels(out / "labels.csv") == ref
    # a table copied to a fresh folder resumes without the store: nothing is recomputed
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "labels.csv").write_bytes((out / "labels.csv").read_bytes())
    assert generate_labels(fresh, 6, stall=5, chunk=1, progress=False) == ref
    assert not (fresh / "jobs").exists() or not list((fresh / "jobs").glob("*.json"))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nco")
    generate_labels(out, 4, stall=5, chunk=4, progress=False)
    a = Args(out=str(out), updates=4, eval_every=2, val_size=2, family_val_size=3, label_stall=5,
             dim=8, heads=2, layers=1, ffn=16, pair_hidden=4, window=16, data_workers=0,
             instances_per_update=2, max_examples=32, domain_sample=5)
    return out, a, train(a)


def _copy_labels(src, dst):
    """A new run folder with the tiny run's labels and in-family references (none recomputed)."""
    for name in ("labels.csv", "family_val.csv"):
        (dst / name).write_bytes((src / name).read_bytes())


def test_tiny_training_run_writes_loadable_checkpoints(tiny_run):
    out, a, res = tiny_run
    assert res["updates"] == 4 and len(res["log"]) == 2
    net, meta = load_nco(out / "best.pt")
    assert net.cfg.window == 16 and meta["args"]["updates"] == 4 and "domain" in meta
    assert {"val_gap_pct", "family_val_gap_pct"} <= set(meta["log"][0])


def test_a_run_in_two_sittings_is_the_run_in_one(tiny_run, tmp_path, monkeypatch):
    out, a, _ = tiny_run
    for d in ("one", "two"):
        (tmp_path / d).mkdir()
        _copy_labels(out, tmp_path / d)
    one = train(Args(**{**a.__dict__, "out": str(tmp_path / "one"), "updates": 6}))
    train(Args(**{**a.__dict__, "out": str(tmp_path / "two"), "updates": 6, "stop_after": 3}))

    def rebuilt(*args, **kwargs):
        raise AssertionError("the resumed run rebuilt its training domain instead of reading it")

    monkeypatch.setattr(train_nco, "training_domain", rebuilt)
    two = train(Args(**{**a.__dict__, "out": str(tmp_path / "two"), "updates": 6, "resume": True}))
    assert two["updates"] == 6
    for k, v in one["net"].state_dict().items():
        assert torch.equal(v, two["net"].state_dict()[k]), k
    assert load_nco(tmp_path / "two" / "last.pt")[1]["domain"] == \
        load_nco(tmp_path / "one" / "last.pt")[1]["domain"]


def test_the_light_decoder_trains_too(tiny_run, tmp_path):
    out, a, _ = tiny_run
    _copy_labels(out, tmp_path)
    res = train(Args(**{**a.__dict__, "out": str(tmp_path), "decoder": "light"}))
    net, _ = load_nco(tmp_path / "best.pt")
    assert res["updates"] == 4 and net.cfg.decoder == "light"


def test_a_run_can_start_from_a_checkpoint_with_more_layers(tiny_run, tmp_path):
    out, a, _ = tiny_run
    _copy_labels(out, tmp_path)
    res = train(Args(**{**a.__dict__, "out": str(tmp_path), "layers": 2, "updates": 2,
                        "init_from": str(out / "last.pt")}))
    assert res["updates"] == 2 and load_nco(tmp_path / "last.pt")[0].cfg.layers == 2
    with pytest.raises(SystemExit, match="init-from.*must match"):
        train(Args(**{**a.__dict__, "out": str(tmp_path), "dim": 12,
                      "init_from": str(out / "last.pt")}))
