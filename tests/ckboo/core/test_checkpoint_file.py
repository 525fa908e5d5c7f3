"""Checkpoints cannot run code: a pickle that executes a command on load is refused before the
command runs, the shipped network survived its conversion bit for bit, old files say how to
convert."""

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import solvers  # noqa: F401
from ckboo.core.checkpoint_file import (
    CheckpointError,
    convert_legacy,
    load_checkpoint_file,
    save_checkpoint_file,
)
from ckboo.core.instance import load_instance
from ckboo.core.paths import INSTANCES_DIR
from ckboo.rl.checkpoint import load_checkpoint, save_checkpoint
from ckboo.rl.env import stack_instances
from ckboo.rl.model import ModelConfig, QNetwork
from ckboo.rl.policy import decoding_env
from ckboo.runner.sweep import SweepError, parse_sweep
from solvers.dqn import DEFAULT_CHECKPOINT

DATA = Path(__file__).resolve().parents[2] / "data"


class _Payload:
    """Unpickling this runs a shell command that creates the file ``marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_files(tmp_path: Path) -> dict[str, Path]:
    marker = tmp_path / "pwned"
    zipped = tmp_path / "evil.pt"  # torch.save's zip with the payload inside its pickle
    torch.save({"format": "ckboo-checkpoint/1", "kind": "dqn", "config": "{}", "meta": "{}",
                "tensors": {}, "x": _Payload(marker)}, zipped)
    raw = tmp_path / "evil-raw.pt"  # a bare pickle (protocol 2: torch's legacy format)
    raw.write_bytes(pickle.dumps({"format": "ckboo-dqn/2", "x": _Payload(marker)}, protocol=2))
    raw4 = tmp_path / "evil-raw4.pt"  # protocol 4 opcodes, which the safe unpickler does not take
    raw4.write_bytes(pickle.dumps({"format": "ckboo-dqn/2", "x": _Payload(marker)}, protocol=4))
    return {"zipped": zipped, "raw": raw, "raw4": raw4, "marker": marker}


def test_the_payload_really_runs_when_unpickled(tmp_path):
    files = _evil_files(tmp_path)  # the test's premise: without the guard the command runs
    pickle.loads(files["raw"].read_bytes())
    assert files["marker"].exists()


@pytest.mark.parametrize("which", ["zipped", "raw"])
def test_malicious_checkpoint_is_refused_and_its_command_does_not_run(tmp_path, which):
    files = _evil_files(tmp_path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(files[which])
    assert str(files[which]) in str(err.value)
    assert "would run code" in str(err.value) and "convert-checkpoint" in str(err.value)
    assert not files["marker"].exists()
    with pytest.raises(CheckpointError, match="evil-raw4.pt: not a readable checkpoint"):
        load_checkpoint(files["raw4"])
    assert not files["marker"].exists()


def test_sweep_naming_a_malicious_checkpoint_is_refused_without_running_it(tmp_path):
    files = _evil_files(tmp_path)
    data = {"instances": ["instances/validation"],
            "solvers": [{"name": "dqn", "params": {"checkpoint": str(files["zipped"])}}]}
    with pytest.raises(SweepError, match="evil.pt"):
        parse_sweep(data, "sweep.toml")
    assert not files["marker"].exists()


def test_compare_with_a_malicious_checkpoint_exits_cleanly_and_runs_nothing(tmp_path):
    files = _evil_files(tmp_path)
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(f'instances = ["{INSTANCES_DIR / "validation" / "val-000.json"}"]\n'
                   f'[[solvers]]\nname = "dqn"\nparams = {{ checkpoint = "{files["zipped"]}" }}\n')
    proc = subprocess.run([sys.executable, "-m", "ckboo", "compare", "--config", str(cfg),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode != 0
    assert "evil.pt" in proc.stderr and "Traceback" not in proc.stderr
    assert not files["marker"].exists()


def test_round_trip_keeps_every_tensor_and_value(tmp_path):
    net = QNetwork(ModelConfig(dim=16, heads=2, layers=1, ffn=32))
    p = save_checkpoint(tmp_path / "c.pt", net, val_mean=1.5, log=[{"a": 0.1}], domain={"n": (1, 2)})
    back, meta = load_checkpoint(p)
    assert meta["val_mean"] == 1.5 and meta["log"] == [{"a": 0.1}] and meta["domain"] == {"n": [1, 2]}
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k])


def test_clear_errors(tmp_path):
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt: not a readable checkpoint"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"format": "other/0"}, tmp_path / "fmt.pt")
    with pytest.raises(CheckpointError, match="fmt.pt: field 'format'"):
        load_checkpoint(tmp_path / "fmt.pt")
    save_checkpoint_file(tmp_path / "nco.pt", "nco", {"dim": 8}, {"w": torch.zeros(2)})
    with pytest.raises(CheckpointError, match="field 'kind': expected 'dqn'"):
        load_checkpoint(tmp_path / "nco.pt")
    assert load_checkpoint_file(tmp_path / "nco.pt", "nco").config == {"dim": 8}
    with pytest.raises(CheckpointError, match="is not a tensor"):
        save_checkpoint_file(tmp_path / "x.pt", "nco", {}, {"w": [1.0]})


def test_legacy_file_is_refused_with_the_conversion_command_and_converts_exactly(tmp_path):
    cfg = ModelConfig(dim=16, heads=2, layers=1, ffn=32)
    net = QNetwork(cfg)
    old = tmp_path / "old.pt"
    torch.save({"format": "ckboo-dqn/2", "model_config": cfg.as_dict(), "state_dict": net.state_dict(),
                "val_mean": 2.0}, old)
    with pytest.raises(CheckpointError, match="old pickled format.*convert-checkpoint"):
        load_checkpoint(old)
    back, meta = load_checkpoint(convert_legacy(old, tmp_path / "new.pt"))
    assert meta["val_mean"] == 2.0 and meta["converted_from"] == "ckboo-dqn/2"
    for k, v in net.state_dict().items():
        assert torch.equal(v, back.state_dict()[k])


def test_shipped_network_gives_the_q_values_it_gave_before_conversion():
    """The values were recorded on one CPU; another vector width (AVX2 against AVX-512) sums
    in another order, so they agree to float32 rounding, and every greedy decision exactly."""
    ref = json.loads((DATA / "dqn_shipped_q.json").read_text())["q"]
    net, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    with torch.inference_mode():
        for name, steps in ref.items():
            env = decoding_env(net, stack_instances([load_instance(INSTANCES_DIR / "validation" / name)]))
            static = net.static_inputs(env.d)
            for want in steps:
                q = net(env.state(), static)
                want_t = torch.tensor(want, dtype=q.dtype)
                torch.testing.assert_close(q[0], want_t, rtol=1e-5, atol=1e-5)
                assert int(q[0].argmax()) == int(want_t.argmax())
                env.step(q.argmax(dim=1))
