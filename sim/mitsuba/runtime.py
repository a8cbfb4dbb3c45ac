"""Loading Mitsuba 3 (the optional extra): libLLVM 19 found for Dr.Jit, the variant chosen, or one typed error."""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
from pathlib import Path
from types import ModuleType

# Dr.Jit 1.5.0's CPU back end needs libLLVM 19; LLVM 15 aborts in its code generation (DEPENDENCIES.md section 7).
LLVM_PACKAGE = "libllvm19"
LLVM_SONAME = "libLLVM.so.19.1"
LLVM_ENV = "DRJIT_LIBLLVM_PATH"
# Where Debian/Ubuntu and common prefixes put it when `dpkg -L` cannot tell.
KNOWN_LLVM_PATHS = (
    f"/usr/lib/x86_64-linux-gnu/{LLVM_SONAME}", f"/usr/lib/aarch64-linux-gnu/{LLVM_SONAME}",
    f"/usr/lib/llvm-19/lib/{LLVM_SONAME}", f"/usr/lib64/{LLVM_SONAME}", f"/usr/local/lib/{LLVM_SONAME}",
)
CPU_VARIANT, GPU_VARIANT = "llvm_ad_rgb", "cuda_ad_rgb"
INSTALL_HINT = f'python -m pip install "refscan[mitsuba]" and apt-get install {LLVM_PACKAGE}'


class MitsubaUnavailable(RuntimeError):
    """Mitsuba 3 cannot be used here; the message names what is missing and how to install it."""


def find_libllvm() -> str | None:
    """Path of libLLVM 19: the one DRJIT_LIBLLVM_PATH names, else dpkg's file list of libllvm19, else known paths."""
    if os.environ.get(LLVM_ENV):
        return os.environ[LLVM_ENV]
    if shutil.which("dpkg"):
        listed = subprocess.run(["dpkg", "-L", LLVM_PACKAGE], capture_output=True, text=True, check=False).stdout
        for line in listed.splitlines():
            if line.strip().endswith(LLVM_SONAME) and Path(line.strip()).exists():
                return line.strip()
    return next((p for p in KNOWN_LLVM_PATHS if Path(p).exists()), None)


def has_gpu() -> bool:
    """True where an NVIDIA driver is present (nvidia-smi lists a GPU)."""
    if not shutil.which("nvidia-smi"):
        return False
    out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, check=False)
    return out.returncode == 0 and "GPU" in out.stdout


def load_mitsuba(variant: str | None = None) -> ModuleType:
    """The mitsuba module with its variant set (cuda_ad_rgb where a GPU exists, else llvm_ad_rgb), or
    MitsubaUnavailable naming the missing package and the install command."""
    if importlib.util.find_spec("mitsuba") is None or importlib.util.find_spec("drjit") is None:
        raise MitsubaUnavailable(f"the Mitsuba renderer needs the packages mitsuba and drjit: {INSTALL_HINT}")
    chosen = variant or (GPU_VARIANT if has_gpu() else CPU_VARIANT)
    if chosen.startswith("llvm"):
        llvm = find_libllvm()
        if llvm is None:
            raise MitsubaUnavailable(f"the Mitsuba renderer needs {LLVM_SONAME} (package {LLVM_PACKAGE}): "
                                     f"{INSTALL_HINT}, or set {LLVM_ENV}")
        os.environ.setdefault(LLVM_ENV, llvm)
    mi = importlib.import_module("mitsuba")
    try:
        mi.set_variant(chosen)
    except (ImportError, AttributeError, RuntimeError) as e:
        raise MitsubaUnavailable(f"Mitsuba variant {chosen} cannot start ({' '.join(str(e).split())}): "
                                 f"{INSTALL_HINT}") from None
    return mi
