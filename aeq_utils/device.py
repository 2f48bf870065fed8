"""Where a run computes: the device, deterministic CUDA kernels, and the names a checkpoint and args.json record
for it."""
import os
import platform

import torch


def choose_device(cuda, deterministic):
    """CUDA when asked for (`--cuda`, the default) and present, else the CPU.

    `deterministic` (`--torch-deterministic`) makes torch choose deterministic CUDA kernels, cuBLAS's included,
    so that a same-seed rerun on one GPU repeats; an op without one warns instead of stopping the run. The CPU's
    kernels used here are deterministic already, so there it changes nothing (and torch's NaN-filling of new
    memory, which the flag also turns on, would only cost time)."""
    device = torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")
    if deterministic and device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # read when cuBLAS starts, which is later
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.utils.deterministic.fill_uninitialized_memory = False
    return device


def device_name(device):
    """"cpu", or "cuda (the GPU's model)": results differ between them in the last bits, so a checkpoint records
    it and a resume on another warns."""
    device = torch.device(device)
    return f"cuda ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else device.type


def cpu_model():
    """The CPU's model name ("AMD EPYC", "Intel(R) Xeon(R) Platinum ..."), or what the platform says of it."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine(device):
    """What computed a run, for args.json's "versions": the same seed gives other numbers on another device, CPU
    or kernel set (AVX2 / AVX512 / DEFAULT), or with another torch thread count."""
    computed = {"device": device_name(device), "cpu": cpu_model(),
                "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():  # present, whether or not the run uses it
        computed["gpu"] = torch.cuda.get_device_name()
    return computed
