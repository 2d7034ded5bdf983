"""Which torch build this machine's NVIDIA driver can run, and why CUDA is unusable when it is.

torch 2.11.0 from the package index is the CUDA 13.0 build, which needs driver 580 or newer; on older drivers
`torch.cuda.is_available()` is simply False. PyTorch's own index carries CUDA 12.x builds of the same version.
Standard library only at import (`make install` runs this file with the system Python before any venv exists):

    python server/cofact_server/cuda_build.py            # pip arguments for torch, or nothing (keep the default)
    python server/cofact_server/cuda_build.py --driver 550.54.15
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

# The versions lerobot 0.6.1's range (torch < 2.12) resolves to; a CUDA 12 build is named by its local version
# (2.11.0+cu126), so an installed 2.11.0 of another build is replaced, not taken as satisfying it.
TORCH_VERSION, TORCHVISION_VERSION = "2.11.0", "0.26.0"
PYTORCH_INDEX = "https://download.pytorch.org/whl"
DRIVER_FOR_CUDA13 = (580, 0)  # the package index's build (cu130)
DRIVER_FOR_CU128 = (570, 26)  # CUDA 12.8's own minimum
# CUDA 12's minor-version compatibility: any CUDA 12.x build runs on 525.60.13 or newer (wheels carry SASS for the
# GPUs they support, so no PTX JIT is needed).
DRIVER_FOR_CU126 = (525, 60, 13)


@dataclass(frozen=True)
class TorchBuild:
    """What to install for one driver: `index` None keeps the package index's default build."""

    driver: str | None
    cuda: str | None  # the CUDA version of the build to install (None: none runs on this driver)
    index: str | None
    note: str

    def pip_args(self) -> list[str]:
        if self.index is None:
            return []
        tag = self.index.rsplit("/", 1)[1]
        return [f"torch=={TORCH_VERSION}+{tag}", f"torchvision=={TORCHVISION_VERSION}+{tag}", "--index-url",
                self.index]


def parse_driver(text: str) -> tuple[int, ...]:
    """'550.54.15' -> (550, 54, 15); ValueError for anything else."""
    if not re.fullmatch(r"\d+(\.\d+){0,2}", text.strip()):
        raise ValueError(f"not an NVIDIA driver version: {text!r}")
    return tuple(int(x) for x in text.strip().split("."))


def build_for_driver(driver: str | None) -> TorchBuild:
    """The torch build a driver runs (None: no NVIDIA driver, the default build as on any CPU machine)."""
    if driver is None:
        return TorchBuild(None, None, None, "no NVIDIA driver: the package index's torch (it runs on the CPU)")
    version = parse_driver(driver)
    if version >= DRIVER_FOR_CUDA13:
        return TorchBuild(driver, "13.0", None, f"NVIDIA driver {driver}: the package index's torch (CUDA 13.0)")
    if version >= DRIVER_FOR_CU128:
        return TorchBuild(driver, "12.8", f"{PYTORCH_INDEX}/cu128", f"NVIDIA driver {driver} (below 580, CUDA 13's "
                          f"minimum): torch {TORCH_VERSION}'s CUDA 12.8 build")
    if version >= DRIVER_FOR_CU126:
        return TorchBuild(driver, "12.6", f"{PYTORCH_INDEX}/cu126", f"NVIDIA driver {driver} (below 570): torch "
                          f"{TORCH_VERSION}'s CUDA 12.6 build (CUDA 12's minor-version compatibility)")
    oldest = ".".join(map(str, DRIVER_FOR_CU126))
    return TorchBuild(driver, None, None, f"NVIDIA driver {driver} is older than {oldest}, the oldest any CUDA 12 "
                      f"build of torch {TORCH_VERSION} runs on: update the driver (580 or newer for the default "
                      "build); until then torch runs on the CPU only")


def nvidia_driver() -> str | None:
    """The driver version nvidia-smi reports (the first GPU's), else the kernel module's; None without either."""
    if shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=30)
            lines = out.stdout.split()
            if out.returncode == 0 and lines:
                return lines[0]
        except (OSError, subprocess.SubprocessError):
            pass
    proc = Path("/proc/driver/nvidia/version")
    return driver_from_proc(proc.read_text()) if proc.is_file() else None


def driver_from_proc(text: str) -> str | None:
    """The version in /proc/driver/nvidia/version ("... Kernel Module  550.54.15 ..." or, for the open modules,
    "... Open Kernel Module for x86_64  570.86.15 ...")."""
    match = re.search(r"Kernel Module\s+(?:for \S+\s+)?(\d+\.\d+(?:\.\d+)?)", text)
    return match.group(1) if match else None


def cuda_unusable_reason() -> str | None:
    """Why CUDA cannot run here, in one line (driver version, torch's CUDA version, CUDA's own initialisation
    message and what to do); None when it can."""
    import torch

    if torch.cuda.is_available():
        return None
    try:
        torch.cuda.init()
        message = "torch.cuda.is_available() is False"
    except Exception as exc:  # noqa: BLE001  (the message is what is reported)
        message = " ".join(str(exc).split())
    driver, built_for = nvidia_driver(), torch.version.cuda
    torch_side = (f"torch {torch.__version__}, built for CUDA {built_for}" if built_for else
                  f"torch {torch.__version__}, a CPU-only build")
    return (f"no CUDA GPU is available here (NVIDIA driver {driver or 'not found'}; {torch_side}; CUDA says: "
            f"{message}): {what_to_do(driver, built_for)}")


def what_to_do(driver: str | None, torch_cuda: str | None) -> str:
    """The advice for a machine whose CUDA is unusable, from its driver and the installed torch's CUDA version."""
    if driver is None:
        return "install an NVIDIA driver, or use --device cpu"
    try:
        build = build_for_driver(driver)
    except ValueError:
        return "check the driver with nvidia-smi, or use --device cpu"
    if build.cuda is None:
        return build.note
    if torch_cuda is None or torch_cuda.split(".")[0] != build.cuda.split(".")[0]:  # CUDA 12 builds run alike
        args = " ".join(build.pip_args()) or f"torch=={TORCH_VERSION}"
        return f"install the torch build this driver runs: pip install {args} (make install does)"
    return "check the GPU and the driver with nvidia-smi, or use --device cpu"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--driver", help="NVIDIA driver version to choose for (default: this machine's)")
    args = parser.parse_args(argv)
    try:
        build = build_for_driver(args.driver if args.driver else nvidia_driver())
    except ValueError as exc:
        print(f"cuda_build: --driver: {exc}", file=sys.stderr)
        return 2
    print(f"torch: {build.note}", file=sys.stderr)
    print(" ".join(build.pip_args()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
