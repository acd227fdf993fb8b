"""Install what the vcan VM needs, only where it is missing: qemu + kmod, Debian's kernel, virtme-ng.

The host kernel has no SocketCAN, so the VM boots Debian's own kernel (``linux-image-amd64``'s current
version), whose modules carry ``vcan``. Its package is unpacked (not installed: no bootloader hooks) and its
modules and image copied to ``/lib/modules/V`` and ``/boot/vmlinuz-V``, where virtme-run looks for them.
virtme-ng goes into a tools virtual environment of its own, outside the repository, so the project's
``.venv`` keeps exactly the project's dependencies. Needs root (apt-get, /lib/modules, /boot).
"""
from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CACHE_DIR = Path(os.environ.get("BELTARM_HIL_CACHE",
                                Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "beltarm-hil"))
TOOLS_VENV = CACHE_DIR / "venv"
# busybox-static: virtme-run builds its initramfs with a static busybox (Debian's kernel has virtio and 9p
# as modules, so it needs one).
HOST_PACKAGES = ("qemu-system-x86", "kmod", "busybox-static")


class ProvisionError(RuntimeError):
    """A setup step failed; the message says which and what it printed."""


def _run(cmd: list[str], what: str, cwd: str | Path | None = None) -> str:
    proc = subprocess.run(cmd, cwd=cwd, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        tail = "\n".join(proc.stdout.strip().splitlines()[-15:])
        raise ProvisionError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n{tail}")
    return proc.stdout


def _which(name: str) -> str | None:
    # kmod's tools live in /sbin, which a non-login PATH may lack.
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin:/usr/bin:/bin")


def _dpkg_installed(package: str) -> bool:
    proc = subprocess.run(["dpkg-query", "-W", "-f=${db:Status-Abbrev}", package], text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    return proc.returncode == 0 and proc.stdout.startswith("ii")


def _log(message: str) -> None:
    print(f"hil-vcan: {message}", flush=True)


_apt_updated = False


def _apt_update() -> None:
    global _apt_updated
    if not _apt_updated:
        _run(["apt-get", "update", "-q"], "apt-get update")
        _apt_updated = True


def ensure_host_packages() -> None:
    """apt-get install qemu-system-x86, kmod and busybox-static where dpkg does not list them installed."""
    missing = [pkg for pkg in HOST_PACKAGES if not _dpkg_installed(pkg)]
    if not missing:
        return
    if os.geteuid() != 0:
        raise ProvisionError(f"need root to install {', '.join(missing)} (apt-get); run as root or install them")
    _log(f"installing {', '.join(missing)} (apt-get)")
    _apt_update()
    os.environ["DEBIAN_FRONTEND"] = "noninteractive"
    _run(["apt-get", "install", "-y", "-q", "--no-install-recommends", *missing], "apt-get install")


def debian_kernel_version() -> str:
    """The kernel release that Debian's ``linux-image-amd64`` currently points at, e.g. ``6.1.0-58-amd64``."""
    out = _run(["apt-cache", "depends", "linux-image-amd64"], "apt-cache depends linux-image-amd64")
    for line in out.splitlines():
        line = line.strip()
        if line.startswith("Depends: linux-image-"):
            return line.removeprefix("Depends: linux-image-")
    raise ProvisionError(f"apt-cache depends linux-image-amd64 named no kernel package:\n{out}")


def installed_kernel() -> str | None:
    """A Debian kernel already in place (image in /boot, modules with vcan), newest first; None if none."""
    for image in sorted(glob.glob("/boot/vmlinuz-*-amd64"), reverse=True):
        version = image.removeprefix("/boot/vmlinuz-")
        if glob.glob(f"/lib/modules/{version}/kernel/drivers/net/can/vcan.ko*") and \
                Path(f"/lib/modules/{version}/modules.dep").exists():
            return version
    return None


def ensure_kernel() -> str:
    """Return the release of a Debian kernel with vcan in /boot + /lib/modules, unpacking one if needed."""
    version = installed_kernel()
    if version:
        return version
    if os.geteuid() != 0:
        raise ProvisionError("need root to put a kernel under /lib/modules and /boot")
    _apt_update()  # stale package lists name a kernel the mirror no longer has
    version = debian_kernel_version()
    _log(f"unpacking Debian kernel {version} (apt-get download)")
    with tempfile.TemporaryDirectory(prefix="hil-kernel-") as tmp:
        _run(["apt-get", "download", "-q", f"linux-image-{version}"], "apt-get download", cwd=tmp)
        debs = glob.glob(f"{tmp}/linux-image-{version}_*.deb")
        if not debs:
            raise ProvisionError(f"apt-get download left no linux-image-{version} package in {tmp}")
        root = Path(tmp) / "root"
        _run(["dpkg", "-x", debs[0], str(root)], "dpkg -x")
        modules = root / "lib" / "modules" / version
        if not modules.is_dir():  # merged-/usr packages put them under usr/lib
            modules = root / "usr" / "lib" / "modules" / version
        if not glob.glob(f"{modules}/kernel/drivers/net/can/vcan.ko*"):
            raise ProvisionError(f"linux-image-{version} carries no vcan module")
        Path("/lib/modules").mkdir(exist_ok=True)
        shutil.rmtree(f"/lib/modules/{version}", ignore_errors=True)
        shutil.copytree(modules, f"/lib/modules/{version}", symlinks=True)
        shutil.copy2(root / "boot" / f"vmlinuz-{version}", f"/boot/vmlinuz-{version}")
    _run([_which("depmod") or "depmod", version], "depmod")
    return version


def ensure_virtme() -> Path:
    """Path of ``virtme-run``; pip-installs virtme-ng into the tools venv when it is not found."""
    found = shutil.which("virtme-run")
    if found:
        return Path(found)
    program = TOOLS_VENV / "bin" / "virtme-run"
    if program.exists():
        return program
    _log(f"installing virtme-ng into {TOOLS_VENV} (pip)")
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    # The base interpreter, not a venv's, so the tools venv stands on its own.
    base = getattr(sys, "_base_executable", sys.executable)
    _run([base, "-m", "venv", str(TOOLS_VENV)], "python -m venv")
    _run([str(TOOLS_VENV / "bin" / "python"), "-m", "pip", "install", "-q", "virtme-ng"], "pip install virtme-ng")
    if not program.exists():
        raise ProvisionError(f"pip installed virtme-ng but {program} is missing")
    return program


def provision() -> tuple[str, Path]:
    """Everything the VM needs; returns (kernel release, virtme-run path)."""
    ensure_host_packages()
    version = ensure_kernel()
    return version, ensure_virtme()


if __name__ == "__main__":
    try:
        kernel, virtme = provision()
    except ProvisionError as exc:
        sys.exit(f"hil-vcan: {exc}")
    print(f"kernel {kernel}, virtme-run {virtme}")
