"""The torch build an NVIDIA driver runs (make install and the server image choose it), and the one line
cofact-serve --device cuda gives where CUDA is unusable. No GPU here: drivers are given or faked."""

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cofact_server import cuda_build

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "server" / "cofact_server" / "cuda_build.py"


@pytest.mark.parametrize(("driver", "index"), [
    (None, None),  # a CPU machine: the package index's torch, as before
    ("580.65.06", None), ("590.1", None),  # CUDA 13's drivers: the package index's build
    ("575.57.08", "cu128"), ("570.26", "cu128"),
    ("570.25", "cu126"), ("550.54.15", "cu126"), ("535.183.01", "cu126"), ("525.60.13", "cu126"),
    ("525.60.12", None), ("470.256.02", None),  # too old for any CUDA 12 build
])
def test_each_driver_gets_a_build_it_runs(driver, index):
    build = cuda_build.build_for_driver(driver)
    assert build.index == (None if index is None else f"https://download.pytorch.org/whl/{index}")
    if index:
        assert build.pip_args() == [f"torch=={cuda_build.TORCH_VERSION}+{index}",
                                    f"torchvision=={cuda_build.TORCHVISION_VERSION}+{index}", "--index-url",
                                    build.index]
    else:
        assert build.pip_args() == []
    if driver and cuda_build.parse_driver(driver) < cuda_build.DRIVER_FOR_CU126:
        assert build.cuda is None and "update the driver" in build.note


def test_the_pinned_versions_are_the_installed_ones():
    """The CUDA 12 build is the same torch and torchvision as the package index's build installed here."""
    assert importlib.metadata.version("torch").split("+")[0] == cuda_build.TORCH_VERSION
    assert importlib.metadata.version("torchvision").split("+")[0] == cuda_build.TORCHVISION_VERSION


def _run_script(tmp_path, smi_output: str | None, *args: str) -> subprocess.CompletedProcess:
    """The script as make install runs it (a plain file, the system Python), with a fake nvidia-smi or none."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    if smi_output is not None:
        smi = bin_dir / "nvidia-smi"
        smi.write_text(f"#!/bin/sh\necho '{smi_output}'\n")
        smi.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-S", str(SCRIPT), *args], capture_output=True, text=True, env=env,
                          timeout=60)


def test_the_script_reads_the_driver_from_nvidia_smi(tmp_path):
    done = _run_script(tmp_path, "550.54.15")
    assert done.returncode == 0
    assert done.stdout.split() == cuda_build.build_for_driver("550.54.15").pip_args()
    assert "550.54.15" in done.stderr and done.stderr.count("\n") == 1


def test_without_a_driver_the_install_stays_as_it_was(tmp_path):
    if Path("/proc/driver/nvidia/version").exists():
        pytest.skip("this machine has an NVIDIA driver")
    done = _run_script(tmp_path, None)
    assert done.returncode == 0 and done.stdout.strip() == ""  # no extra install on a CPU machine
    assert "no NVIDIA driver" in done.stderr


def test_a_bad_driver_argument_is_one_line_and_exit_2(tmp_path):
    done = _run_script(tmp_path, None, "--driver", "five-fifty")
    assert done.returncode == 2 and done.stdout == "" and done.stderr.count("\n") == 1


def test_make_install_installs_the_drivers_torch_before_the_project():
    """The recipe asks the script first (the driver given as make install would read it), and installs what it says
    before the project, so the project's install finds torch satisfied."""
    plan = subprocess.run(["make", "-n", "-B", "install", "CUDA_DRIVER=550.54.15"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60).stdout
    lines = plan.splitlines()
    ask = next(i for i, line in enumerate(lines) if "cuda_build.py --driver 550.54.15" in line)
    project = next(i for i, line in enumerate(lines) if '-e ".[server' in line)
    assert ask < project
    default = subprocess.run(["make", "-n", "-B", "install"], cwd=ROOT, capture_output=True, text=True,
                             timeout=60).stdout
    (asked,) = [line for line in default.splitlines() if "cuda_build.py" in line]
    assert "--driver" not in asked  # without CUDA_DRIVER the script reads this machine's driver


def test_cuda_on_a_machine_without_it_is_one_line_naming_why_and_exit_2(capsys):
    if torch.cuda.is_available():
        pytest.skip("CUDA is usable here")
    from cofact_server.serving import cli

    with pytest.raises(SystemExit) as done:
        cli.main(["--device", "cuda", "--port", "0", "--grpc-port", "-1"])
    err = capsys.readouterr().err
    assert done.value.code == 2 and len(err.strip().splitlines()) == 1, err
    assert "NVIDIA driver not found" in err  # the driver version, none here
    assert f"built for CUDA {torch.version.cuda}" in err  # torch's CUDA version
    assert "CUDA says: Found no NVIDIA driver on your system" in err  # CUDA's own initialisation message
    assert err.strip().endswith("install an NVIDIA driver, or use --device cpu")


@pytest.mark.parametrize(("driver", "torch_cuda", "advice"), [
    ("550.54.15", "13.0", "pip install torch==2.11.0+cu126 torchvision==0.26.0+cu126 --index-url"),
    ("575.51", "13.0", "pip install torch==2.11.0+cu128"),
    ("550.54.15", "12.8", "check the GPU and the driver"),  # a CUDA 12 build runs on any CUDA 12 driver
    ("470.1", "13.0", "update the driver"),
    (None, "13.0", "install an NVIDIA driver"),
])
def test_the_advice_follows_the_driver_and_the_installed_build(driver, torch_cuda, advice):
    assert advice in cuda_build.what_to_do(driver, torch_cuda)


def test_the_kernel_modules_version_is_read_without_nvidia_smi():
    closed = "NVRM version: NVIDIA UNIX x86_64 Kernel Module  550.54.15  Tue Mar  5 22:23:56 UTC 2024\nGCC version: gcc"
    open_modules = "NVRM version: NVIDIA UNIX Open Kernel Module for x86_64  570.86.15  Release Build  (dvs-builder@U16)"
    assert cuda_build.driver_from_proc(closed) == "550.54.15"
    assert cuda_build.driver_from_proc(open_modules) == "570.86.15"
    assert cuda_build.driver_from_proc("no driver here") is None
