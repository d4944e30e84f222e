"""Files on disk: atomic writes and the user folders fourdmesh keeps its data in."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike, mode: str = "w", *, fsync: bool = True) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    On an exception the temporary file is removed and ``path`` keeps its old content,
    so a reader never sees a half-written output.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _output_error(path, exc) from None
    # mkstemp makes the file private (0600); an output file gets the usual umask mode.
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        kwargs = {} if "b" in mode else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            try:
                fh.flush()
                if fsync:
                    os.fsync(fh.fileno())
            except OSError as exc:
                raise _output_error(path, exc) from None
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise _output_error(path, exc) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _output_error(path: Path, exc: OSError):
    from .errors import OutputError

    why = exc.strerror or str(exc)
    if isinstance(exc, (FileExistsError, NotADirectoryError)):
        why = f"{why}: a file stands where a folder of the path should be"
    return OutputError(f"{path}: cannot write it ({why}); choose another place or free it")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str, *, fsync: bool = True) -> None:
    with atomic_writer(path, "w", fsync=fsync) as fh:
        fh.write(text)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> None:
    with atomic_writer(path, "wb", fsync=fsync) as fh:
        fh.write(data)


def _user_dir(env: str, kind: str) -> Path:
    """``$env`` if set, else the platform's folder of that kind (platformdirs: XDG on Linux,
    ~/Library on macOS, %APPDATA% on Windows), so a user finds fourdmesh's files where the
    desktop puts everyone else's."""
    value = os.environ.get(env)
    if value:
        return Path(value)
    import platformdirs

    return Path(getattr(platformdirs, f"user_{kind}_dir")("fourdmesh", appauthor=False))


def config_dir() -> Path:
    """User profiles live in ``$FOURDMESH_CONFIG_DIR`` or the user config folder (``~/.config/fourdmesh``)."""
    return _user_dir("FOURDMESH_CONFIG_DIR", "config")


def data_dir() -> Path:
    """Calibrations live in ``$FOURDMESH_DATA_DIR`` or the user data folder (``~/.local/share/fourdmesh``)."""
    return _user_dir("FOURDMESH_DATA_DIR", "data")


def state_dir() -> Path:
    """Job journals live in ``$FOURDMESH_STATE_DIR`` or the user state folder (``~/.local/state/fourdmesh``)."""
    return _user_dir("FOURDMESH_STATE_DIR", "state")
