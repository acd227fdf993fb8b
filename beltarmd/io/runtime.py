"""Private runtime directories: where this user's sockets live (the simulated buses' wires, the daemon's
local zenoh endpoint). A directory is used only if it is this user's own, not a symlink, with no group or
other permissions; one that is missing is created 0700. Another user who pre-creates it (open, or with a
symlink) is refused: that would join our sockets to theirs."""
from __future__ import annotations

import os
import stat
import tempfile


def default_dir(name: str) -> str:
    """``$XDG_RUNTIME_DIR/<name>``, else ``<tmp>/<name>-<uid>``."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    return os.path.join(xdg, name) if xdg else os.path.join(tempfile.gettempdir(), f"{name}-{os.getuid()}")


def private_dir(d: str, what: str, fix: str, create: bool = True) -> str:
    """``d``, checked (and created 0700 when missing and ``create``): PermissionError naming ``what`` and
    the ``fix`` unless it is a directory owned by this user with no group/other access; FileNotFoundError
    when missing and not ``create``."""
    if create:
        parent = os.path.dirname(os.path.abspath(d))
        if not os.path.isdir(parent):
            os.makedirs(parent, mode=0o700, exist_ok=True)
        try:
            os.mkdir(d, 0o700)
        except FileExistsError:
            pass
    st = os.lstat(d)
    if not stat.S_ISDIR(st.st_mode):
        raise PermissionError(f"{what} {d!r} is not a directory (a symlink?): refused; {fix}")
    if st.st_uid != os.geteuid():
        raise PermissionError(f"{what} {d!r} belongs to uid {st.st_uid}, not to this user ({os.geteuid()}): "
                              f"refused; {fix}")
    if st.st_mode & 0o077:
        raise PermissionError(f"{what} {d!r} has mode {stat.S_IMODE(st.st_mode):04o}: group or others could "
                              f"reach its sockets; refused (chmod 700 it)")
    return d
