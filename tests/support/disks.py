"""Small file systems the storage tests make themselves: a tmpfs of a given
size, mounted where this process may mount (root on Linux, as in CI)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest


def can_mount() -> bool:
    return os.geteuid() == 0 and "tmpfs" in Path("/proc/filesystems").read_text()


class SmallDisk:
    """A tmpfs of ``kib`` KiB at ``path``: ``remount("ro")``, ``remount("size=4m")``."""

    def __init__(self, path: Path, kib: int):
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(path)],
                       check=True, capture_output=True)

    def remount(self, options: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{options}", str(self.path)], check=True,
                       capture_output=True)

    def make_read_only(self, folder: Path) -> None:
        """``folder`` (inside the disk) read-only from now on, as a read-only
        remount makes it while files are open: every new write is refused
        (EROFS); writes to files already open go on."""
        subprocess.run(["mount", "--bind", str(folder), str(folder)], check=True,
                       capture_output=True)
        subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)], check=True,
                       capture_output=True)
        self.read_only = folder

    def make_writable(self) -> None:
        subprocess.run(["umount", str(self.read_only)], check=True, capture_output=True)

    def unmount(self) -> None:
        if getattr(self, "read_only", None) is not None:
            subprocess.run(["umount", "-l", str(self.read_only)], capture_output=True)
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    """``small_disk(kib) -> SmallDisk`` (unmounted after the test); skips where
    no tmpfs can be mounted."""
    if not can_mount():
        pytest.skip("mounting a tmpfs needs root on Linux")
    disks = []

    def make(kib):
        try:
            disks.append(SmallDisk(tmp_path / f"disk{len(disks)}", kib))
        except subprocess.CalledProcessError as e:  # a container without mounts
            pytest.skip(f"cannot mount a tmpfs here: {e.stderr}")
        return disks[-1]

    yield make
    for d in disks:
        d.unmount()
