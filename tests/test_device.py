"""``device=``: training and evaluation put the learner on a device and check it is all there.

On a machine without CUDA the same code path runs with ``device=cpu`` (and ``auto``, which
resolves to it); the CUDA cases run where torch sees a GPU and are skipped elsewhere.
"""

from __future__ import annotations

import pytest
import torch
from torchrl_maf_recipes import train as train_recipe

from torchrl_maf.algorithms import DDPGLagrangian
from torchrl_maf.bench.train import main as bench_train
from torchrl_maf.cli import main as cli
from torchrl_maf.policies import check_on_device, load_policy, resolve_device
from torchrl_maf.policies.device import DeviceError
from torchrl_maf.training import read_progress

TINY = ["schedule.iterations=2", "schedule.n_envs=2", "env.preset=paper-n4", "eval.runs=3"]
TINY += ["eval.final_runs=3", "progress_bar=false", "figures=false", "logger.backend=none"]
TINY += ["network.num_cells=16", "schedule.batch_size=8", "schedule.updates_per_batch=2"]
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.mark.parametrize(
    "spec, expected",
    [("cpu", "cpu"), ("auto", "cuda" if torch.cuda.is_available() else "cpu")],
)
def test_device_values_resolve(spec, expected):
    assert resolve_device(spec).type == expected


@pytest.mark.parametrize("spec", ["gpu", "cuda:", "cuda:x", "", None, 0, "CPU"])
def test_a_bad_device_is_one_line_naming_it_and_what_is_allowed(spec):
    with pytest.raises(ValueError) as err:
        resolve_device(spec)
    msg = str(err.value)
    assert f"device={spec!r}" in msg and "cpu, cuda, cuda:N or auto" in msg
    assert len(msg.splitlines()) == 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_gpu_is_refused_before_any_work(tmp_path, capsys):
    run = tmp_path / "run"
    assert cli(["train", "device=cuda", f"run_dir={run}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "device='cuda' is invalid" in err and "no CUDA device" in err
    assert len(err.splitlines()) == 1 and not run.exists()
    assert cli(["evaluate", "--methods", "policy:iddpg_maf", "--device", "cuda:1"]) == 2
    assert "--device='cuda:1' is invalid" in capsys.readouterr().err


def test_collecting_workers_with_a_device_are_refused(tmp_path, capsys, monkeypatch):
    # as if a GPU were there: the check is about the combination, not the machine
    monkeypatch.setattr(
        "torchrl_maf.training.checks.resolve_device", lambda spec: torch.device("cuda")
    )
    assert cli(["train", "device=cuda", "collector.workers=2", f"run_dir={tmp_path}/r"]) == 2
    err = capsys.readouterr().err
    assert "collector.workers=2" in err and "use collector.workers=1 or device=cpu" in err


def test_the_check_names_a_tensor_left_on_another_device():
    net = torch.nn.Linear(2, 1)
    net.register_buffer("stray", torch.zeros(1, device="meta"))
    with pytest.raises(DeviceError, match=r"device=cpu left 1 tensor\(s\) elsewhere: "
                       r"actor\.stray on meta"):  # fmt: skip
        check_on_device({"actor": net}, "cpu", what="a run")


def test_training_checks_every_part_is_on_its_device(tmp_path, monkeypatch):
    """The recipe checks networks, filter, noise, loss (multiplier included) and the replay
    buffer's storage after the first batch, and the run's tensors are all on the device."""
    seen = []
    real = train_recipe.check_on_device

    def spy(parts, device, *, what):
        seen.append((dict(parts), device))
        return real(parts, device, what=what)

    monkeypatch.setattr(train_recipe, "check_on_device", spy)
    run = tmp_path / "run"
    assert cli(["train", *TINY, "device=auto", f"run_dir={run}"]) == 0
    ((parts, device),) = seen
    assert device == resolve_device("auto")
    assert {"exploration_policy", "loss", "replay buffer"} <= set(parts)
    assert parts["replay buffer"] is not None and parts["replay buffer"].device == device
    lag = parts["loss"].lagrange  # iddpg_maf has a cost critic: its multiplier was moved too
    assert lag.value.device.type == device.type
    # what the run wrote loads on the CPU whatever the device was
    policy = load_policy(run / "policy.pt", device="cpu")
    assert all(p.device.type == "cpu" for p in policy.parameters())
    assert [r["iteration"] for r in read_progress(run)] == [1.0, 2.0]


def test_a_stray_tensor_ends_the_run_with_one_line(tmp_path, monkeypatch, capsys):
    real = DDPGLagrangian.device_parts

    def with_stray(self):
        return real(self) | {"stray": torch.zeros(1, device="meta")}

    monkeypatch.setattr(DDPGLagrangian, "device_parts", with_stray)
    assert cli(["train", *TINY, f"run_dir={tmp_path}/run"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("torchrl-maf train: ") and "stray on meta" in err[-1]


def test_a_run_resumes_on_another_device_value(tmp_path):
    run = tmp_path / "run"
    assert cli(["train", *TINY, "stop_after=1", f"run_dir={run}"]) == 0
    assert cli(["train", f"resume={run}", "device=auto"]) == 0  # how it runs, not what
    assert [r["iteration"] for r in read_progress(run)] == [1.0, 2.0]


def test_evaluate_and_bench_take_a_device(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["evaluate", "--methods", "policy:iddpg_maf,straight", "--presets", "paper-n4"]
    assert cli([*argv, "--runs", "2", "--device", "auto", "--out", str(out)]) == 0
    assert len(list(out.glob("*.json"))) == 2
    argv = ["--preset", "paper-n4", "--n-envs", "2", "--batch-size", "8", "--updates", "2"]
    assert bench_train([*argv, "--repeats", "1", "--device", "cpu,auto"]) == 0
    lines = capsys.readouterr().out.splitlines()
    heads = [ln for ln in lines if ln.startswith("bench train:")]
    assert len(heads) == 2 and all(", device " in h for h in heads)
    assert sum("updates/s" in ln for ln in lines) == 2


@CUDA
def test_cuda_training_writes_files_that_load_and_resume_on_the_cpu(tmp_path):
    run = tmp_path / "run"
    assert cli(["train", *TINY, "device=cuda", "stop_after=1", f"run_dir={run}"]) == 0
    assert cli(["train", f"resume={run}", "device=cpu"]) == 0
    policy = load_policy(run / "policy.pt")
    assert all(p.device.type == "cpu" for p in policy.parameters())
